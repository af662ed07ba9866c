"""Envelopes sliced by barrier level, for every barrier family of :mod:`gebc.barriers`.

For a general barrier the envelope is V as a function of the level ``b = B(R)``: slice n is
``{R : b_n <= B(R) <= b_{n-1}}`` (for the paper's barrier these are today's theta slices). Two
ways of covering a slice with boxes, both rigorous:

* **cone charts** (tilt, pointing, keep-out, a cone about ``R_d``): a chart of SO(3) in which
  the level is a function of the first coordinate alone, so a slice is a box, exactly as theta
  is for the paper's cone. Pointing ``v^T R b >= cos(alpha)``: ``R = exp(phi hat(n(gamma)))
  Q0 exp(psi hat(b))`` with ``Q0 b = v`` and ``n(gamma)`` the unit vectors normal to ``v``:
  ``R b = exp(phi hat(n)) v`` lies at angle ``phi`` from ``v`` (any gamma), psi turns about ``b``;
  every attitude is reached. Tilt is ``b = v = e3``; keep-out ``beta`` about ``v`` is keep-in
  ``pi - beta`` about ``-v`` (the same function B); the cone about ``R_d`` is
  ``R = R_d exp(theta hat(xi))``.
* **level filter** (custom ``B(R)``, and every barrier's "where the others hold" when several
  are given): the full chart ``theta in [0, pi]`` x sphere, boxes whose rigorous enclosure of B
  misses the slice (or of another barrier is negative) are dropped, a box that straddles is split
  along the barrier's own smear too, and a counterexample counts only when its point is proven
  inside the slice (its B enclosed in the window, the others' >= 0).

The forward-invariance cap generalises to ``V <= mu1 B / |g(R)|`` (``B' = g . Omega``); over a
slice ``mu1 b_n / max |g|`` with ``max |g|`` enclosed from above by branch and bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from . import gradients, intervals
from .barriers import AttitudeCone, CustomBarrier, GeometricBarrier, KeepOut, Pointing, R_SYMBOLS, Tilt
from .conditions import Conditions, OMEGA, hat
from .errors import InputError
from .evaluators import Program
from .intervals import Interval
from .lazy import sympy as sp
from .prover import PAPER_CHART, BoxBounds, Chart, CompiledCondition, Region, RotationChart, _A, _P, _T, _centres, _direction_pieces, _magnitude, unit_vector

PI_UP = float(np.nextafter(math.pi, np.inf))


def _unit(v: sp.Matrix) -> sp.Matrix:
    return v / sp.sqrt(sum((x**2 for x in v), sp.Integer(0)))


def _rotation_taking(b: sp.Matrix, c: sp.Matrix) -> sp.Matrix:
    """An exact rotation Q with ``Q b = c`` (unit b, c)."""
    axis = b.cross(c)
    sin2 = sp.nsimplify(sp.expand(sum((x**2 for x in axis), sp.Integer(0))))
    cos = sp.nsimplify(sp.expand((b.T * c)[0]))
    if sin2 == 0:
        if cos > 0:
            return sp.eye(3)
        # b = -c: a half turn about any axis normal to b
        helper = sp.Matrix([1, 0, 0]) if abs(float(b[0])) < 0.9 else sp.Matrix([0, 1, 0])
        n = _unit(b.cross(helper))
        return 2 * n * n.T - sp.eye(3)
    n = axis / sp.sqrt(sin2)
    return cos * sp.eye(3) + hat(axis) + (1 - cos) * n * n.T


def _normal_basis(c: sp.Matrix) -> tuple[sp.Matrix, sp.Matrix]:
    """Exact orthonormal p, q normal to unit c (p x q = c)."""
    helper = sp.Matrix([1, 0, 0]) if abs(float(c[0])) < 0.9 else sp.Matrix([0, 1, 0])
    p = _unit(c.cross(helper).applyfunc(sp.nsimplify))
    q = c.cross(p)
    return p, q


def _angle_pieces(pieces_gamma: int = 4, pieces_psi: int = 8) -> list[tuple[float, float, float, float]]:
    g = np.linspace(-math.pi, math.pi, pieces_gamma + 1)
    p = np.linspace(-math.pi, math.pi, pieces_psi + 1)
    g[0], g[-1], p[0], p[-1] = -PI_UP, PI_UP, -PI_UP, PI_UP
    return [(g[i], g[i + 1], p[j], p[j + 1]) for i in range(pieces_gamma) for j in range(pieces_psi)]


class ConeChart(RotationChart):
    """``R = exp(phi hat(n(gamma))) Q0 exp(psi hat(b))``: body axis b at angle phi from c."""

    name = "cone"
    coordinates = ("angle", "gamma", "psi")

    def __init__(self, center: sp.Matrix, axis: sp.Matrix):
        self.center, self.axis = center, axis
        self.p, self.q = _normal_basis(center)
        self.Q0 = _rotation_taking(axis, center)
        self._numeric = [np.array(m.evalf(30).tolist(), dtype=float) for m in (self.p, self.q, self.Q0, axis)]

    def rotation(self, c0, c1, c2, sin, cos) -> list[list]:
        symbolic = isinstance(c0, sp.Basic)
        p, q, Q0, b = (self.p, self.q, self.Q0, self.axis) if symbolic else self._numeric
        p, q, b = [[v[i] if symbolic else v[i, 0] for i in range(3)] for v in (p, q, b)]
        n = [cos(c1) * p[i] + sin(c1) * q[i] for i in range(3)]
        first = _rodrigues_rows(cos(c0), sin(c0), n)
        spin = _rodrigues_rows(cos(c2), sin(c2), b)
        Q = [[Q0[i, j] for j in range(3)] for i in range(3)]
        middle = [[sum(Q[i][k] * spin[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
        return [[sum(first[i][k] * middle[k][j] for k in range(3)) for j in range(3)] for i in range(3)]

    def pieces(self) -> list[tuple[float, float, float, float]]:
        return _angle_pieces()


class ReferenceChart(RotationChart):
    """``R = R_d exp(theta hat(xi))``: the paper's chart about a reference attitude."""

    name = "reference"

    def __init__(self, reference: sp.Matrix):
        self.reference = reference
        self._numeric = np.array(reference.evalf(30).tolist(), dtype=float)

    def rotation(self, c0, c1, c2, sin, cos) -> list[list]:
        Rd = self.reference if isinstance(c0, sp.Basic) else self._numeric
        inner = PAPER_CHART.rotation(c0, c1, c2, sin, cos)
        return [[sum(Rd[i, k] * inner[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


class FullChart(RotationChart):
    """The paper's chart over all of SO(3) (theta up to pi), for the level filter."""

    name = "rodrigues-full"

    def rotation(self, c0, c1, c2, sin, cos) -> list[list]:
        return PAPER_CHART.rotation(c0, c1, c2, sin, cos)


def _rodrigues_rows(c, s, n) -> list[list]:
    K = [[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]]
    return [[c * int(i == j) + s * K[i][j] + (1 - c) * n[i] * n[j] for j in range(3)] for i in range(3)]


def exact_axis(values: Sequence[float]) -> sp.Matrix:
    from .model import exact

    return _unit(sp.Matrix([exact(x) for x in values]))


def cone_of(barrier: GeometricBarrier) -> tuple[sp.Matrix, sp.Matrix, float] | None:
    """(center c, body axis b, half-angle) with ``B`` a decreasing function of the angle between
    ``R b`` and ``c``, for tilt / pointing / keep-out (None otherwise)."""
    if isinstance(barrier, Tilt):
        e3 = sp.Matrix([0, 0, 1])
        return e3, e3, barrier.alpha
    if isinstance(barrier, Pointing):
        eb, ev = barrier._exact
        return ev, eb, barrier.alpha
    if isinstance(barrier, KeepOut):
        eb, ev = barrier._exact
        return -ev, eb, math.pi - barrier.beta
    return None


def chart_for(barrier: GeometricBarrier) -> Chart:
    """The chart whose first coordinate slices ``barrier`` (see the module docstring)."""
    cone = cone_of(barrier)
    if cone is not None:
        return ConeChart(cone[0], cone[1])
    if isinstance(barrier, AttitudeCone):
        from .model import exact

        Rd = sp.eye(3) if barrier.reference is None else sp.Matrix(3, 3, lambda i, j: exact(barrier.reference[i][j]))
        return ReferenceChart(Rd)
    return FullChart()


def uses_filter(barrier: GeometricBarrier, others: Sequence[GeometricBarrier] = ()) -> bool:
    """Whether slices of ``barrier`` need the level filter (a custom B, or other barriers)."""
    return isinstance(barrier, CustomBarrier) or bool(others)


# ---- slices ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LevelSlice:
    """Slice n of a barrier: its coordinate range, increasing away from the safest attitudes
    (:func:`coordinate_label`), and a rigorous enclosure ``[level_lo, level_hi]`` of its B values."""

    index: int
    coordinate_lo: float
    coordinate_hi: float
    level_lo: float
    level_hi: float
    chart_lo: float | None  # the chart's first coordinate (cone charts), None with the filter
    chart_hi: float | None


def level_slices(barrier: GeometricBarrier, slices: int, boundary_margin: float = 1e-9) -> list[LevelSlice]:
    """The N slices from the safest level down to (just above) the boundary B = 0.

    Cone families slice their angle uniformly (like the paper's theta); a custom barrier slices
    its level uniformly from ``level_max``. The outermost edge stays ``boundary_margin`` inside
    the safe set (relative), so that B > 0 is provable on the last slice despite rounding.
    """
    out = []
    cone = cone_of(barrier)
    if cone is not None or isinstance(barrier, AttitudeCone):
        half = cone[2] if cone is not None else math.acos(1.0 - barrier.D)
        edges = [n / slices * half * (1 - boundary_margin) for n in range(slices + 1)]
        for n in range(1, slices + 1):
            a, b = edges[n - 1], edges[n]
            lo, hi = _cone_levels(barrier, half, a, b)
            out.append(LevelSlice(n, a, b, lo, hi, a, b))
        return out
    top = barrier.level_max
    edges = [top * (1 - n / slices) + (top * boundary_margin if n == slices else 0.0) for n in range(slices + 1)]
    for n in range(1, slices + 1):
        out.append(LevelSlice(n, top - edges[n - 1], top - edges[n], edges[n], edges[n - 1], None, None))
    return out


def coordinate_label(barrier: GeometricBarrier) -> tuple[str, bool]:
    """(what the slices' coordinate is, whether it is an angle shown in degrees)."""
    if isinstance(barrier, KeepOut):
        return "angle to -v", True
    if barrier.angle_label is not None:
        return barrier.angle_label, True
    return "level_max - B(R)", False


def _cone_levels(barrier: GeometricBarrier, half: float, a: float, b: float) -> tuple[float, float]:
    """Rigorous [lower, upper] of ``cos(phi) - cos(half)`` (AttitudeCone: ``D - 1 + cos``) on [a, b]."""
    from .model import exact

    if isinstance(barrier, AttitudeCone):
        offset = intervals.const(exact(barrier.D)) - 1.0
    elif isinstance(barrier, KeepOut):  # cos(beta) - v.Rb = cos(beta) + cos(angle from -v)
        offset = intervals.cos(Interval(float(barrier.beta)))
    else:
        offset = -intervals.cos(Interval(float(half)))
    lo = intervals.cos(Interval(b)) + offset
    hi = intervals.cos(Interval(a)) + offset
    return float(lo.lo), float(hi.hi)


# ---- the level filter -----------------------------------------------------------------------------

class Constraints:
    """Rigorous enclosures of barrier values over boxes of a chart's first three coordinates."""

    def __init__(self, chart: Chart, barriers: Sequence[object]):
        R = sp.Matrix(chart.rotation(_T, _P, _A, sp.sin, sp.cos))
        exprs = [sp.sympify(b.expression(R)) for b in barriers]
        self.program = Program(exprs, (_T, _P, _A))
        self.count = len(exprs)

    def over_boxes(self, lo: np.ndarray, hi: np.ndarray) -> tuple[list[Interval], list[np.ndarray]]:
        """Per barrier: its enclosure over each box (natural extension and mean-value form,
        intersected) and its smear (|gradient| x width) per coordinate."""
        lo3, hi3 = lo[:, :3], hi[:, :3]
        mid, offsets = _centres(lo3, hi3)
        with np.errstate(all="ignore"):
            grads = self.program.run(gradients, gradients.Gradient.variables(lo3, hi3))
            centre = self.program.run(intervals, [Interval(mid[:, i]) for i in range(3)])
        encs, smears = [], []
        for g, c in zip(grads, centre):
            if not isinstance(g, gradients.Gradient):
                g = gradients.Gradient(g, Interval(np.zeros((len(lo), 3))))
            m = len(lo)
            value = Interval(np.broadcast_to(g.value.lo, (m,)), np.broadcast_to(g.value.hi, (m,)))
            total = Interval(np.broadcast_to(c.lo, (m,)), np.broadcast_to(c.hi, (m,)))
            grad = Interval(np.broadcast_to(g.grad.lo, (m, 3)), np.broadcast_to(g.grad.hi, (m, 3)))
            for i in range(3):
                total = total + grad[:, i] * offsets[:, i]
            lo_ = np.fmax(value.lo, total.lo)
            hi_ = np.fmin(value.hi, total.hi)
            encs.append(Interval(np.where(np.isnan(lo_), -np.inf, lo_), np.where(np.isnan(hi_), np.inf, hi_)))
            smears.append(_magnitude(grad) * (hi3 - lo3))
        return encs, smears

    def at_points(self, points: np.ndarray) -> list[Interval]:
        with np.errstate(all="ignore"):
            out = self.program.run(intervals, [Interval(points[:, i]) for i in range(3)])
        m = len(points)
        return [Interval(np.broadcast_to(v.lo, (m,)), np.broadcast_to(v.hi, (m,))) for v in out]


class LevelFilter(CompiledCondition):
    """A compiled condition restricted to ``{b_lo <= B_0 <= b_hi, B_i >= 0 (i >= 1)}``.

    Wraps the prover's covering (:class:`~gebc.prover.QuadraticCondition` or
    :class:`~gebc.prover.GenericCondition`) over a chart; see the module docstring. ``window``
    is the own barrier's level window (``None``: no window, e.g. a cone chart that slices it
    exactly, filtered only by the others).
    """

    def __init__(self, inner: CompiledCondition, constraints: Constraints, window: tuple[float, float] | None, theta_range: tuple[float, float] = (0.0, PI_UP)):
        self.inner, self.constraints, self.window, self.theta_range = inner, constraints, window, theta_range
        self.name, self.dim, self.coordinates = inner.name, inner.dim, inner.coordinates
        self.point_program, self.conditions, self.chart = inner.point_program, inner.conditions, inner.chart

    @property
    def expression(self) -> sp.Expr:
        return self.inner.expression

    def with_window(self, window: tuple[float, float] | None, theta_range: tuple[float, float] | None = None) -> "LevelFilter":
        return LevelFilter(self.inner, self.constraints, window, theta_range or self.theta_range)

    def state(self, points):
        return self.inner.state(points)

    def probe_radius(self, probe):
        return self.inner.probe_radius(probe)

    def _classify(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(outside, straddling, constraint smear) per box."""
        encs, smears = self.constraints.over_boxes(lo, hi)
        outside = np.zeros(len(lo), bool)
        straddle = np.zeros(len(lo), bool)
        smear = np.zeros((len(lo), lo.shape[1]))
        for k, (e, s) in enumerate(zip(encs, smears)):
            if k == 0 and self.window is not None:
                a, b = self.window
                out = (e.hi < a) | (e.lo > b)
                part = ~out & ((e.lo < a) | (e.hi > b))
            elif k == 0:
                continue
            else:
                out = e.hi < 0
                part = ~out & (e.lo < 0)
            outside |= out
            straddle |= part
            smear[:, :3] = np.maximum(smear[:, :3], np.where(part[:, None], s, 0.0))
        return outside, straddle, smear

    def inside(self, points: np.ndarray) -> np.ndarray:
        """Rigorously: the chart points lie in the filtered set."""
        ok = np.ones(len(points), bool)
        for k, e in enumerate(self.constraints.at_points(points[:, :3])):
            if k == 0 and self.window is not None:
                ok &= (e.lo >= self.window[0]) & (e.hi <= self.window[1])
            elif k > 0:
                ok &= e.lo >= 0
        return ok

    def initial_boxes(self, region: Region) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.inner.initial_boxes(region)
        if self.window is not None:  # the full chart in theta, cut into pieces
            t = np.linspace(self.theta_range[0], self.theta_range[1], 9)
            t[-1] = self.theta_range[1]
            lo = np.concatenate([np.column_stack([np.full(len(lo), t[k]), lo[:, 1:]]) for k in range(8)])
            hi = np.concatenate([np.column_stack([np.full(len(hi), t[k + 1]), hi[:, 1:]]) for k in range(8)])
        outside, _, _ = self._classify(lo, hi)
        return lo[~outside], hi[~outside]

    def _merge_smear(self, smear: np.ndarray, straddle: np.ndarray, csmear: np.ndarray) -> np.ndarray:
        def normalised(s):
            top = np.max(s, axis=1, keepdims=True)
            return np.where(top > 0, s / np.where(top > 0, top, 1.0), 0.0)

        return np.where(straddle[:, None], normalised(smear) + normalised(csmear), smear)

    def _mask_probes(self, probe: np.ndarray, value: Interval) -> Interval:
        ok = self.inside(probe)
        return Interval(np.where(ok, value.lo, np.inf), np.where(ok, value.hi, np.inf))

    def bound(self, lo: np.ndarray, hi: np.ndarray, region: Region) -> BoxBounds:
        outside, straddle, csmear = self._classify(lo, hi)
        b = self.inner.bound(lo, hi, region)
        lower = np.where(outside, np.inf, b.lower)
        return BoxBounds(lower, self._merge_smear(b.smear, straddle, csmear), b.probe, self._mask_probes(b.probe, b.probe_value), b.mu)

    def first_violation(self, lo: np.ndarray, hi: np.ndarray, v_top: float):
        outside, straddle, csmear = self._classify(lo, hi)
        radius, smear, probe, value = self.inner.first_violation(lo, hi, v_top)
        radius = np.where(outside, np.inf, radius)
        return radius, self._merge_smear(smear, straddle, csmear), probe, self._mask_probes(probe, value)


def filtered(conditions: Conditions, compiled: CompiledCondition, others: Sequence[object]) -> CompiledCondition:
    """``compiled`` restricted to where ``others`` hold, and (custom barrier) sliced by level."""
    barrier = conditions.barrier
    if not uses_filter(barrier, others):
        return compiled
    window = (0.0, math.inf) if isinstance(barrier, CustomBarrier) else None
    return LevelFilter(compiled, Constraints(compiled.chart, [barrier, *others]), window)


# ---- the cap ----------------------------------------------------------------------------------------

def _bisect_widest(lo: np.ndarray, hi: np.ndarray, axis: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Both halves of every box, cut across ``axis`` (default: its widest coordinate)."""
    axis = np.argmax(hi - lo, axis=1) if axis is None else axis
    rows = np.arange(len(lo))
    cut = 0.5 * (lo[rows, axis] + hi[rows, axis])
    a_hi, b_lo = hi.copy(), lo.copy()
    a_hi[rows, axis] = cut
    b_lo[rows, axis] = cut
    return np.concatenate([lo, b_lo]), np.concatenate([a_hi, hi])


def maximum_bound(expression: sp.Expr, lo: np.ndarray, hi: np.ndarray, *, skip=None, inside=None, axis=None, budget: int = 20_000, tolerance: float = 1e-3) -> float:
    """A rigorous upper bound of ``max expression`` over chart boxes (first three coordinates
    ``_T, _P, _A``), by branch and bound until it is within ``tolerance`` (relative) of a value
    seen at a box centre, or the budget is spent. ``skip(lo, hi)``: boxes known to lie outside
    the set (dropped); ``inside(points)``: centres proven in the set (only their values count as
    seen: a centre outside it, in a box that straddles the set's edge, would stop the search
    early at a value the set does not reach -- still an upper bound, but a loose one);
    ``axis(lo, hi)``: the coordinate to bisect per box (default the widest)."""
    from .prover import mean_value

    program = Program([-sp.sympify(expression)], (_T, _P, _A))
    lo, hi = lo[:, :3].copy(), hi[:, :3].copy()
    best, settled, spent = -math.inf, -math.inf, 0
    while len(lo):
        spent += len(lo)
        mid, offsets = _centres(lo, hi)
        with np.errstate(all="ignore"):
            (gr,) = program.run(gradients, gradients.Gradient.variables(lo, hi))
            (cv,) = program.run(intervals, [Interval(mid[:, i]) for i in range(3)])
        if not isinstance(gr, gradients.Gradient):  # a constant
            return -float(np.min(np.asarray(gr.lo)))
        upper = -mean_value(gr, cv, offsets).lower
        seen = -np.broadcast_to(cv.hi, (len(lo),))
        if skip is not None:
            out = skip(lo, hi)
            upper, seen = np.where(out, -np.inf, upper), np.where(out, -np.inf, seen)
        if inside is not None:
            seen = np.where(inside(mid), seen, -np.inf)
        best = max(best, float(np.max(seen, initial=-np.inf)))
        open_ = upper > (best + tolerance * max(abs(best), 1e-12) if math.isfinite(best) else -math.inf)
        settled = max(settled, float(np.max(np.where(open_, -np.inf, upper), initial=-np.inf)))
        if not open_.any():
            return max(settled, best)
        if spent >= budget:
            return max(settled, float(np.max(upper[open_])))
        lo, hi = lo[open_], hi[open_]
        lo, hi = _bisect_widest(lo, hi, None if axis is None else axis(lo, hi))
    return settled


def _skip_outside(compiled: CompiledCondition):
    if isinstance(compiled, LevelFilter):
        return lambda lo, hi: compiled._classify(lo, hi)[0]
    return None


def angle_gradient_bound(barrier: GeometricBarrier, chart: Chart, boxes: tuple[np.ndarray, np.ndarray]) -> float | None:
    """``max |g(R)|`` in closed form for the cone families, whose chart's first coordinate is
    their angle: ``B = c . (R b) + const`` (unit c, b: tilt, pointing, keep-out) has
    ``B' = c . R hat(Omega) b = (b x R^T c) . Omega``, so ``|g| = sin(angle between R b and c)``;
    the cone about ``R_d`` (``D - 1 + cos theta``) has ``|g| = sin theta``. The rigorous upper
    end of sin over the boxes' angle range; None for other barriers or charts."""
    if not ((cone_of(barrier) is not None and isinstance(chart, ConeChart)) or (isinstance(barrier, AttitudeCone) and isinstance(chart, ReferenceChart))):
        return None
    lo, hi = boxes
    if not len(lo):
        return 0.0
    return float(intervals.sin(Interval(float(np.min(lo[:, 0])), float(np.max(hi[:, 0])))).hi)


def gradient_norm_bound(conditions: Conditions, compiled: CompiledCondition, boxes: tuple[np.ndarray, np.ndarray], **kw) -> float:
    """A rigorous upper bound of ``max |g(R)|`` (``B' = g . Omega``) over the chart boxes (those
    outside a :class:`LevelFilter`'s set skipped): the cap's denominator. Closed form for the
    cone families (:func:`angle_gradient_bound`, exact over a slice); branch and bound otherwise,
    and where a level filter (other barriers) leaves part of the slice, which can only lower it."""
    closed = angle_gradient_bound(conditions.barrier, compiled.chart, boxes)
    if closed is not None and not isinstance(compiled, LevelFilter):
        return closed
    _, g_R, _ = conditions.barrier_calculus
    R = sp.Matrix(compiled.chart.rotation(_T, _P, _A, sp.sin, sp.cos))
    g = g_R.subs({R_SYMBOLS[i, j]: R[i, j] for i in range(3) for j in range(3)}, simultaneous=True)
    inside = axis = None
    if isinstance(compiled, LevelFilter):
        inside = compiled.inside

        def axis(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
            """Straddling boxes are cut where the constraints change most (the set's edge), others across their widest side."""
            _, straddle, smear = compiled._classify(lo, hi)
            return np.where(straddle, np.argmax(smear[:, :3], axis=1), np.argmax(hi - lo, axis=1))
    top = maximum_bound(sum((gi**2 for gi in g), sp.Integer(0)), boxes[0], boxes[1], skip=_skip_outside(compiled), inside=inside, axis=axis, **kw)
    if math.isfinite(top):
        searched = float((intervals.sqrt(Interval(max(top, 0.0)))).hi)
    else:  # -inf: no box in the set (nothing to cap); +inf or NaN: no finite bound (cap 0)
        searched = 0.0 if top == -math.inf else math.inf
    return searched if closed is None else min(closed, searched)


def level_upper_bound(barrier: GeometricBarrier, *, budget: int = 40_000, tolerance: float = 1e-4) -> float:
    """A rigorous upper bound of ``max B`` over SO(3) (full chart, branch and bound): where a
    custom barrier's slices start."""
    R = sp.Matrix(FullChart().rotation(_T, _P, _A, sp.sin, sp.cos))
    pieces = _direction_pieces()
    t = np.linspace(0.0, PI_UP, 9)
    lo = np.array([[t[k], p[0], p[2]] for k in range(8) for p in pieces])
    hi = np.array([[t[k + 1], p[1], p[3]] for k in range(8) for p in pieces])
    bound = maximum_bound(barrier.expression(R), lo, hi, budget=budget, tolerance=tolerance)
    if not math.isfinite(bound) or bound <= 0:
        raise InputError(f"barriers.{barrier.label}.expression", f"B <= {bound:.6g} everywhere on SO(3): the safe set B >= 0 has no interior",
                         "check the expression")
    return bound


def discontinuities(conditions: Conditions, compiled: CompiledCondition, boxes: tuple[np.ndarray, np.ndarray], *, budget: int = 20_000) -> bool:
    """Whether the controller's law may be discontinuous somewhere in the boxes' set: an
    ``atan2(y, x)`` of the law whose branch cut ``{y = 0, x <= 0}`` the set may touch (the
    barrier argument needs a locally Lipschitz closed loop). False is proven (rigorous
    enclosures of every ``(y, x)`` miss the cut); True means it could not be excluded."""
    R = sp.Matrix(compiled.chart.rotation(_T, _P, _A, sp.sin, sp.cos))
    law = conditions.controller.symbolic(R, sp.Matrix(OMEGA))
    cuts = sorted({a for u in law for a in sp.preorder_traversal(u) if isinstance(a, sp.atan2)}, key=str)
    if not cuts:
        return False
    program = Program([e for a in cuts for e in a.args], (_T, _P, _A))
    lo, hi = boxes[0][:, :3].copy(), boxes[1][:, :3].copy()
    spent = 0
    while len(lo):
        spent += len(lo)
        with np.errstate(all="ignore"):
            vals = program.run(intervals, [Interval(lo[:, i], hi[:, i]) for i in range(3)])
        vals = [Interval(np.broadcast_to(v.lo, (len(lo),)), np.broadcast_to(v.hi, (len(lo),))) for v in vals]
        touch = np.zeros(len(lo), bool)
        for k in range(len(cuts)):
            touch |= intervals.atan2_cut(vals[2 * k], vals[2 * k + 1])
        if isinstance(compiled, LevelFilter):
            outside, _, _ = compiled._classify(lo, hi)
            touch &= ~outside
        if not touch.any():
            return False
        if spent >= budget:
            return True
        lo, hi = _bisect_widest(lo[touch], hi[touch])
    return False


# ---- one slice of an envelope ---------------------------------------------------------------------

def slice_setup(conditions: Conditions, compiled: CompiledCondition, settings, index: int) -> dict:
    """What :func:`gebc.envelope.decide_slice` needs for slice ``index`` of a barrier family:
    its coordinates, initial covering, rigorous cap ``mu1 b_n / max |g|`` and B >= 0 check, the
    compiled condition restricted to it, and the SliceResult fields it adds (levels, and
    whether the controller's law may be discontinuous in the slice)."""
    barrier = conditions.barrier
    s = level_slices(barrier, settings.slices)[index - 1]
    if isinstance(compiled, LevelFilter) and s.chart_lo is None:
        compiled = compiled.with_window((s.level_lo, s.level_hi))
        region = Region(0.0, 1.0, 0.0, 1.0)  # theta is the filter's own (its theta_range)
    else:
        region = Region(s.chart_lo, s.chart_hi, 0.0, 1.0)
    lo, hi = compiled.initial_boxes(region)
    if not len(lo):  # nothing of SO(3) lies in this slice: nothing to prove, nothing to cap
        return {"coordinate_lo": s.coordinate_lo, "coordinate_hi": s.coordinate_hi, "cap": math.inf, "holds": True, "compiled": compiled, "boxes": (lo, hi),
                "extra": {"level_lo": s.level_lo, "level_hi": s.level_hi, "discontinuous": False}}
    g_max = gradient_norm_bound(conditions, compiled, (lo, hi))
    (mu1,) = Program([barrier.exact_mu1], []).run(intervals, [])
    cap = (mu1 * Interval(max(s.level_lo, 0.0)) / Interval(g_max)).lo if g_max > 0 else math.inf
    cap = max(0.0, float(cap)) if np.isfinite(cap) else math.inf
    jump = discontinuities(conditions, compiled, (lo, hi))
    return {"coordinate_lo": s.coordinate_lo, "coordinate_hi": s.coordinate_hi, "cap": cap, "holds": s.level_lo >= 0, "compiled": compiled, "boxes": (lo, hi),
            "extra": {"level_lo": s.level_lo, "level_hi": s.level_hi, "discontinuous": jump}}


def check_intersection(barriers: Sequence[object], *, budget: int = 200_000) -> None:
    """Refuse an empty intersection of several barriers' safe sets {B_i >= 0}: boxes of the full
    chart are dropped where some B_i is proven negative and split otherwise, until a box centre
    satisfies every B_i > 0 (float: the set has interior, go on) or no box is left (the
    intersection is proven empty: an :class:`InputError`). Undecided within the budget: go on
    (each slice then finds its own covering empty)."""
    chart = FullChart()
    constraints = Constraints(chart, list(barriers))
    pieces = _direction_pieces()
    t = np.linspace(0.0, PI_UP, 9)
    lo = np.array([[t[k], p[0], p[2]] for k in range(8) for p in pieces])
    hi = np.array([[t[k + 1], p[1], p[3]] for k in range(8) for p in pieces])
    spent = 0
    while len(lo) and spent < budget:
        spent += len(lo)
        encs, _ = constraints.over_boxes(lo, hi)
        keep = np.ones(len(lo), bool)
        for e in encs:
            keep &= e.hi >= 0
        mid = 0.5 * (lo + hi)
        inside = np.ones(len(lo), bool)
        for e in constraints.at_points(mid):
            inside &= e.lo > 0
        if (inside & keep).any():
            return
        lo, hi = _bisect_widest(lo[keep], hi[keep])
    if not len(lo):
        names = [getattr(b, "label", "attitude_cone") for b in barriers]
        raise InputError("barriers", f"the safe sets of {names} do not intersect: no attitude satisfies every B >= 0 (proven by interval enclosures)",
                         "relax an angle (alpha, beta) or change an axis or direction")
