"""Batched branch and bound: prove ``condition >= 0`` over a region, or refute it with a proven witness.

Coordinates. A region is theta in [a, b] x unit xi x shell Va <= |Omega| <= Vb. The prover works
on 6-D boxes ``x = (theta, polar_xi, azimuth_xi, r, polar_w, azimuth_w)`` with
``xi = u(polar_xi, azimuth_xi)``, ``Omega = r u(polar_w, azimuth_w)`` and
``u(p, a) = (sin p cos a, sin p sin a, cos p)``: the sphere and the shell are exact, no pruning.

Per batch (thousands of boxes in one numpy step): enclose the condition with the natural
interval extension and the mean-value form (interval gradient by forward-mode AD), keep the
tighter lower bound, drop proven boxes, test box centres rigorously for a counterexample, and
split the rest along the coordinate of largest smear (|gradient| x width).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import Enum
from functools import cached_property
from typing import Callable

import numpy as np
import sympy as sp

from . import gradients, intervals
from .conditions import CONDITION_NAMES, Conditions
from .errors import InputError
from .evaluators import FLOATS, Program
from .intervals import Interval
from .model import finite_number

COORDINATES = ("theta", "polar_xi", "azimuth_xi", "r", "polar_w", "azimuth_w")
_X = sp.symbols("x0:6", real=True)


class Status(str, Enum):
    VERIFIED = "Verified"
    REFUTED = "Refuted"
    INCONCLUSIVE = "Inconclusive"

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class Region:
    """theta in [theta_lo, theta_hi] (within [0, pi)) x unit xi x omega_lo <= |Omega| <= omega_hi."""

    theta_lo: float
    theta_hi: float
    omega_lo: float
    omega_hi: float

    def __post_init__(self) -> None:
        a = finite_number(self.theta_lo, "region.theta[0]")
        b = finite_number(self.theta_hi, "region.theta[1]")
        va = finite_number(self.omega_lo, "region.omega[0]")
        vb = finite_number(self.omega_hi, "region.omega[1]")
        if a < 0 or b >= math.pi:
            raise InputError("region.theta", f"[{a}, {b}] must lie within [0, pi)", "theta is the rotation angle of exponential coordinates, 0 <= theta < pi")
        if a > b:
            raise InputError("region.theta", f"lower bound {a} exceeds upper bound {b}")
        if va < 0:
            raise InputError("region.omega", f"|Omega| bounds must be >= 0, got {va}")
        if va > vb:
            raise InputError("region.omega", f"lower bound {va} exceeds upper bound {vb}")
        for name, v in zip(("theta_lo", "theta_hi", "omega_lo", "omega_hi"), (a, b, va, vb)):
            object.__setattr__(self, name, v)

    def initial_boxes(self, polar_pieces: int = 4, azimuth_pieces: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """A first cover of the region by 6-D boxes (directions pre-split into a few charts)."""
        p = np.linspace(0.0, math.pi, polar_pieces + 1)
        a = np.linspace(-math.pi, math.pi, azimuth_pieces + 1)
        dirs = [(p[i], p[i + 1], a[j], a[j + 1]) for i in range(polar_pieces) for j in range(azimuth_pieces)]
        lo, hi = [], []
        # at r = 0 the direction of Omega is irrelevant
        w_dirs = dirs if self.omega_hi > 0 else [(0.0, math.pi, -math.pi, math.pi)]
        for d1 in dirs:
            for d2 in w_dirs:
                lo.append([self.theta_lo, d1[0], d1[2], self.omega_lo, d2[0], d2[2]])
                hi.append([self.theta_hi, d1[1], d1[3], self.omega_hi, d2[1], d2[3]])
        return np.array(lo), np.array(hi)


def state_from_coordinates(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(theta, xi, Omega) as floats from prover coordinates (..., 6)."""
    x = np.asarray(x, dtype=float)
    xi = np.stack([np.sin(x[..., 1]) * np.cos(x[..., 2]), np.sin(x[..., 1]) * np.sin(x[..., 2]), np.cos(x[..., 1])], -1)
    w = np.stack([np.sin(x[..., 4]) * np.cos(x[..., 5]), np.sin(x[..., 4]) * np.sin(x[..., 5]), np.cos(x[..., 4])], -1)
    return x[..., 0], xi, x[..., 3, None] * w


@dataclass
class BoxBounds:
    """What one batch evaluation tells about each box.

    ``lower``: rigorous lower bound of the condition over the box; ``smear``: (m, 6) estimate of
    each coordinate's contribution to the enclosure width (split the largest); ``probe``: a point
    of each box worth testing as a counterexample and ``probe_value`` its rigorous enclosure.
    """

    lower: np.ndarray
    smear: np.ndarray
    probe: np.ndarray
    probe_value: Interval


class RegionCondition:
    """One condition compiled over prover coordinates: float, interval and gradient evaluators.

    When the condition is a polynomial of degree <= 2 in r = |Omega| (every PD-type law), it also
    compiles the coefficients ``y = A r^2 + Bc r + C`` (functions of the other five coordinates):
    boxes then never split in r, and the first violating radius of a box is bounded directly.
    """

    def __init__(self, conditions: Conditions, name: str = "y2"):
        if name not in CONDITION_NAMES:
            raise InputError("condition", f"unknown condition {name!r}", f"choose one of {CONDITION_NAMES}")
        self.conditions, self.name = conditions, name
        theta, p1, a1, r, p2, a2 = _X
        xi = sp.Matrix([sp.sin(p1) * sp.cos(a1), sp.sin(p1) * sp.sin(a1), sp.cos(p1)])
        w = sp.Matrix([sp.sin(p2) * sp.cos(a2), sp.sin(p2) * sp.sin(a2), sp.cos(p2)])
        self.expression = conditions.expressions(theta, xi, r * w, r**2)[name]
        self.program = Program([self.expression], _X)
        self.coefficients: Program | None = None
        if sp.diff(self.expression, r, 3) == 0:
            C = self.expression.subs(r, 0)
            Bc = sp.diff(self.expression, r).subs(r, 0)
            A = sp.diff(self.expression, r, 2).subs(r, 0) / 2
            self.coefficients = Program([A, Bc, C], _X)

    @property
    def quadratic(self) -> bool:
        return self.coefficients is not None

    def values(self, x: np.ndarray) -> np.ndarray:
        """Float values at points (m, 6) (not rigorous: for search and sampling)."""
        with np.errstate(all="ignore"):
            return np.asarray(self.program.run(FLOATS, [x[:, i] for i in range(6)])[0], dtype=float) * np.ones(len(x))

    def enclose_points(self, x: np.ndarray) -> Interval:
        """Rigorous enclosure of the condition at points (m, 6)."""
        with np.errstate(all="ignore"):
            return self.program.run(intervals, [Interval(x[:, i]) for i in range(6)])[0]

    def _enclose(self, program: Program, lo: np.ndarray, hi: np.ndarray) -> tuple[list["Enclosure"], Interval]:
        """Each output of ``program`` over boxes: natural extension, interval gradient, centre value,
        and the lower/upper bounds of the tighter of the natural and mean-value forms."""
        m = len(lo)
        mid = np.minimum(np.maximum(0.5 * (lo + hi), lo), hi)
        outs = program.run(gradients, gradients.Gradient.variables(lo, hi))
        centres = program.run(intervals, [Interval(mid[:, i]) for i in range(6)])
        offsets = Interval(np.nextafter(lo - mid, -np.inf), np.nextafter(hi - mid, np.inf))
        result = []
        for g, c in zip(outs, centres):
            grad = Interval(np.broadcast_to(g.grad.lo, (m, 6)), np.broadcast_to(g.grad.hi, (m, 6)))
            centre = Interval(np.broadcast_to(c.lo, (m,)), np.broadcast_to(c.hi, (m,)))
            total = centre
            for i in range(6):
                total = total + grad[:, i] * offsets[:, i]
            natural = Interval(np.broadcast_to(g.value.lo, (m,)), np.broadcast_to(g.value.hi, (m,)))
            lower = np.fmax(natural.lo, total.lo)  # fmax ignores a NaN side
            upper = np.fmin(natural.hi, total.hi)
            result.append(Enclosure(np.where(np.isnan(lower), -np.inf, lower), np.where(np.isnan(upper), np.inf, upper), grad, centre))
        return result, offsets

    def bound_boxes(self, lo: np.ndarray, hi: np.ndarray) -> BoxBounds:
        """Rigorous lower bound of the condition over each box (m, 6) and a probe point per box.

        Quadratic conditions: the centre's quadratic is minimized exactly over the box's r range,
        and the mean-value remainder uses the r-dependent interval gradient.
        """
        width = hi - lo
        with np.errstate(all="ignore"):
            probe = np.minimum(np.maximum(0.5 * (lo + hi), lo), hi)
            if self.coefficients is None:
                (f,), _ = self._enclose(self.program, lo, hi)
                lower, smear = f.lower, _magnitude(f.grad) * width
            else:
                (A, Bc, C), offsets = self._enclose(self.coefficients, lo, hi)
                ra, rb = lo[:, 3], hi[:, 3]
                R = Interval(ra, rb)[:, None]
                slope = A.grad * R ** 2 + Bc.grad * R + C.grad  # d y / d x_i over the box, (m, 6)
                remainder = Interval(np.zeros(len(lo)))
                for i in (0, 1, 2, 4, 5):
                    remainder = remainder + slope[:, i] * offsets[:, i]
                centre_min = quadratic_minimum(A.centre.lo, Bc.centre.lo, C.centre.lo, ra, rb)
                mean_value = (Interval(centre_min) + remainder).lo
                separate = quadratic_minimum(A.lower, Bc.lower, C.lower, ra, rb)
                lower = np.fmax(np.where(np.isnan(mean_value), -np.inf, mean_value), separate)
                smear = _magnitude(slope) * width
                dslope = Interval(2.0) * A.grad * R + Bc.grad
                smear[:, 3] = sum(_magnitude(dslope[:, i]) * width[:, i] for i in (0, 1, 2, 4, 5)) * width[:, 3] / 2
                probe[:, 3] = _float_argmin(_mid(A.centre), _mid(Bc.centre), _mid(C.centre), ra, rb)
            return BoxBounds(lower, smear, probe, self.enclose_points(probe))

    def bound_first_violation(self, lo: np.ndarray, hi: np.ndarray, r_top: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, Interval]:
        """For boxes over r in [0, r_top]: a rigorous lower bound of the smallest radius where the
        condition can fail (inf: nowhere below r_top), smear, a probe point just past the centre's
        first root, and the probe's enclosure.

        Quadratic conditions: the first root rho(x) of A r^2 + Bc r + C is bounded by the
        mean-value form of rho itself, with the gradient from the implicit function theorem,
        grad rho = -(grad A rho^2 + grad Bc rho + grad C) / (2 A rho + Bc), valid where that
        denominator is negative over the box (a simple, downward crossing).
        """
        with np.errstate(all="ignore"):
            if self.coefficients is None:
                bounds = self.bound_boxes(lo, hi)
                radius = np.where(bounds.lower >= 0, np.inf, lo[:, 3])
                return radius, bounds.smear, bounds.probe, bounds.probe_value
            (A, Bc, C), offsets = self._enclose(self.coefficients, lo, hi)
            crude_lo = first_positive_root_lower(A.lower, Bc.lower, C.lower)
            crude_hi = first_positive_root_upper(A.upper, Bc.upper, C.upper)
            P = Interval(crude_lo, np.maximum(crude_lo, crude_hi))[:, None]
            A_x, B_x = Interval(A.lower, A.upper)[:, None], Interval(Bc.lower, Bc.upper)[:, None]
            denominator = Interval(2.0) * A_x * P + B_x
            valid = np.isfinite(crude_hi) & (denominator.hi[:, 0] < 0)
            grad_rho = -(A.grad * P ** 2 + Bc.grad * P + C.grad) / denominator  # (m, 6)
            rho_c = root_enclosure(A.centre, Bc.centre, C.centre)
            mv = rho_c
            for i in (0, 1, 2, 4, 5):
                mv = mv + grad_rho[:, i] * offsets[:, i]
            mv_lo = np.where(valid & np.isfinite(mv.lo), mv.lo, -np.inf)
            radius = np.fmax(crude_lo, mv_lo)
            radius = np.where(crude_lo >= r_top, np.inf, radius)
            width = hi - lo
            smear = np.where(valid[:, None], _magnitude(grad_rho), 1e300) * width
            smear[:, 3] = 0.0
            probe = np.minimum(np.maximum(0.5 * (lo + hi), lo), hi)
            root = np.where(np.isfinite(rho_c.hi), rho_c.hi, r_top)
            probe[:, 3] = np.minimum(np.nextafter(root * (1 + 1e-9), np.inf), r_top)
            return radius, smear, probe, self.enclose_points(probe)


@dataclass
class Enclosure:
    """Rigorous bounds of one expression over a batch of boxes."""

    lower: np.ndarray
    upper: np.ndarray
    grad: Interval  # (m, 6)
    centre: Interval  # at the box centres


def _magnitude(x: Interval) -> np.ndarray:
    mag = np.maximum(np.abs(x.lo), np.abs(x.hi))
    return np.where(np.isfinite(mag), mag, 1e300)


def _mid(x: Interval) -> np.ndarray:
    return 0.5 * (x.lo + x.hi)


def root_enclosure(A: Interval, B: Interval, C: Interval) -> Interval:
    """Enclosure of the first positive root 2C / (-B + sqrt(B^2 - 4AC)) for interval coefficients
    (NaN where the formula does not apply)."""
    disc = B ** 2 - Interval(4.0) * A * C
    return (Interval(2.0) * C) / (intervals.sqrt(disc) - B)


def first_positive_root_upper(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Rigorous upper bound of the first r >= 0 where A r^2 + B r + C <= 0 (inf if none)."""
    A_, B_, C_ = Interval(A), Interval(B), Interval(C)
    disc = B_ ** 2 - Interval(4.0) * A_ * C_
    root = root_enclosure(A_, B_, C_)
    with np.errstate(all="ignore"):
        none = ((A >= 0) & (B >= 0)) | ((A > 0) & (disc.lo <= 0)) | ~np.isfinite(root.hi) | (root.hi < 0)
        r = np.where(none, np.inf, root.hi)
    return np.where(C <= 0, 0.0, r)


def _float_argmin(a: np.ndarray, b: np.ndarray, c: np.ndarray, ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """Where the float quadratic a r^2 + b r + c is smallest on [ra, rb]."""
    with np.errstate(all="ignore"):
        vertex = np.where(a > 0, -b / (2 * a), np.nan)
    fa, fb = (a * ra + b) * ra + c, (a * rb + b) * rb + c
    best = np.where(fa <= fb, ra, rb)
    inside = np.isfinite(vertex) & (vertex > ra) & (vertex < rb)
    return np.where(inside, vertex, best)


def quadratic_minimum(A: np.ndarray, B: np.ndarray, C: np.ndarray, ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """Rigorous lower bound of min over r in [ra, rb] (ra >= 0) of A r^2 + B r + C for float A, B, C."""
    A_, B_, C_ = Interval(A), Interval(B), Interval(C)
    at = lambda r: (A_ * Interval(r) + B_) * Interval(r) + C_
    out = np.minimum(at(ra).lo, at(rb).lo)
    with np.errstate(all="ignore"):
        vertex = np.where(A > 0, -B / (2 * A), np.nan)
        near = np.isfinite(vertex) & (vertex >= ra * (1 - 1e-9) - 1e-300) & (vertex <= rb * (1 + 1e-9) + 1e-300)
        vertex_value = (C_ - B_ ** 2 / (Interval(4.0) * A_)).lo
    out = np.where(near, np.minimum(out, vertex_value), out)
    return np.where(np.isnan(out), -np.inf, out)


def first_positive_root_lower(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Rigorous lower bound of the first r >= 0 with A r^2 + B r + C < 0 (float A, B, C).

    0 when C <= 0; inf when the quadratic stays positive on [0, inf). Uses the cancellation-free
    form r = 2C / (-B + sqrt(B^2 - 4AC)).
    """
    A_, B_, C_ = Interval(A), Interval(B), Interval(C)
    disc = B_ ** 2 - Interval(4.0) * A_ * C_
    root = root_enclosure(A_, B_, C_)
    with np.errstate(all="ignore"):
        never = ((A > 0) & ((B >= 0) | (disc.hi < 0))) | ((A == 0) & (B >= 0))
        r = np.where(never, np.inf, root.lo)
        r = np.where(np.isnan(r), 0.0, r)
    return np.where(C > 0, np.maximum(r, 0.0), 0.0)


@dataclass
class Witness:
    """A state where the condition is provably negative: ``value`` encloses its exact value."""

    theta: float
    xi: tuple[float, float, float]
    omega: tuple[float, float, float]
    coordinates: tuple[float, ...]
    value: tuple[float, float]

    @property
    def omega_norm(self) -> float:
        return float(self.coordinates[3])

    def as_dict(self) -> dict:
        return {
            "theta": self.theta,
            "xi": list(self.xi),
            "omega": list(self.omega),
            "omega_norm": self.omega_norm,
            "coordinates": list(self.coordinates),
            "value_enclosure": list(self.value),
        }

    @classmethod
    def from_point(cls, x: np.ndarray, enclosure: tuple[float, float]) -> "Witness":
        theta, xi, w = state_from_coordinates(np.asarray(x, dtype=float))
        return cls(float(theta), tuple(map(float, xi)), tuple(map(float, w)), tuple(map(float, x)), (float(enclosure[0]), float(enclosure[1])))


@dataclass
class Statistics:
    boxes: int = 0
    batches: int = 0
    max_depth: int = 0
    seconds: float = 0.0

    def as_dict(self) -> dict:
        return {"boxes": self.boxes, "batches": self.batches, "max_depth": self.max_depth, "seconds": self.seconds}


@dataclass
class Proof:
    """Outcome of :func:`prove`: status, witness (if Refuted), leaf boxes (certificate), statistics."""

    status: Status
    condition: str
    region: Region
    message: str
    witness: Witness | None = None
    leaves_lo: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)), repr=False)
    leaves_hi: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)), repr=False)
    undecided_lo: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)), repr=False)
    undecided_hi: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)), repr=False)
    statistics: Statistics = field(default_factory=Statistics)

    @property
    def verified(self) -> bool:
        return self.status is Status.VERIFIED

    @property
    def refuted(self) -> bool:
        return self.status is Status.REFUTED

    def __str__(self) -> str:
        s = self.statistics
        text = f"{self.status}: {self.condition} >= 0 on theta in [{self.region.theta_lo}, {self.region.theta_hi}], |Omega| in [{self.region.omega_lo}, {self.region.omega_hi}] ({s.boxes} boxes, depth {s.max_depth}, {s.seconds:.3f} s)"
        if self.witness is not None:
            w = self.witness
            text += f"\n  witness: theta={w.theta:.9g}, xi={[round(v, 9) for v in w.xi]}, Omega={[round(v, 9) for v in w.omega]} (|Omega|={w.omega_norm:.9g}); {self.condition} in [{w.value[0]:.6g}, {w.value[1]:.6g}] < 0"
        if self.status is Status.INCONCLUSIVE:
            text += f"\n  {self.message}"
        return text


def search_counterexample(cond: RegionCondition, starts: np.ndarray, lo: np.ndarray, hi: np.ndarray, iterations: int = 40) -> tuple[np.ndarray, Interval] | None:
    """Local descent (bounded L-BFGS on the float evaluator) from ``starts``; verify rigorously.

    Returns the best point and its enclosure when the enclosure is provably negative.
    """
    from scipy.optimize import minimize

    best = None
    for x0, l, h in zip(starts, lo, hi):
        def f(x: np.ndarray) -> float:
            v = float(cond.values(x[None, :])[0])
            return v if np.isfinite(v) else 1e300

        res = minimize(f, x0, method="L-BFGS-B", bounds=list(zip(l, h)), options={"maxiter": iterations})
        x = np.minimum(np.maximum(res.x, l), h)
        enc = cond.enclose_points(x[None, :])
        if enc.hi[0] < 0 and (best is None or enc.hi[0] < best[1].hi[0]):
            best = (x, enc)
    return best


def prove(
    conditions: Conditions,
    region: Region,
    delta: float = 1e-4,
    *,
    condition: str = "y2",
    max_boxes: int = 3_000_000,
    batch_size: int = 8192,
    time_limit: float | None = None,
    keep_leaves: bool = True,
    compiled: RegionCondition | None = None,
) -> Proof:
    """Decide ``condition >= 0`` for every state of ``region``.

    ``delta``: boxes narrower than this in every coordinate are not split further (they are
    reported as undecided and the result is Inconclusive unless a witness is found).
    """
    delta = finite_number(delta, "delta", positive=True)
    cond = compiled if compiled is not None else RegionCondition(conditions, condition)
    start = time.perf_counter()
    stats = Statistics()
    splittable = np.ones(6, bool)
    lo, hi = region.initial_boxes()
    depth = np.zeros(len(lo), dtype=np.int64)
    stack_lo, stack_hi, stack_depth = [lo], [hi], [depth]
    leaves_lo: list[np.ndarray] = []
    leaves_hi: list[np.ndarray] = []
    undecided_lo: list[np.ndarray] = []
    undecided_hi: list[np.ndarray] = []
    suspects: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []  # (centre, value, lo, hi)

    def finish(status: Status, message: str, witness: Witness | None = None) -> Proof:
        stats.seconds = time.perf_counter() - start
        cat = lambda parts: np.concatenate(parts) if parts else np.zeros((0, 6))
        return Proof(status, cond.name, region, message, witness,
                     cat(leaves_lo) if keep_leaves else np.zeros((0, 6)), cat(leaves_hi) if keep_leaves else np.zeros((0, 6)),
                     cat(undecided_lo), cat(undecided_hi), stats)

    while stack_lo:
        lo, hi, depth = _pop_batch(stack_lo, stack_hi, stack_depth, batch_size)
        stats.batches += 1
        stats.boxes += len(lo)
        stats.max_depth = max(stats.max_depth, int(depth.max(initial=0)))
        bounds = cond.bound_boxes(lo, hi)
        lower, smear, centre = bounds.lower, bounds.smear, bounds.probe_value
        proven = lower >= 0
        if keep_leaves and proven.any():
            leaves_lo.append(lo[proven])
            leaves_hi.append(hi[proven])
        bad = centre.hi < 0
        if bad.any():
            i = int(np.argmin(np.where(bad, centre.hi, np.inf)))
            return finish(Status.REFUTED, "counterexample found at a box probe point", Witness.from_point(bounds.probe[i], (centre.lo[i], centre.hi[i])))
        rest = ~proven
        if not rest.any():
            continue
        probe = bounds.probe[rest]
        lo, hi, depth, smear = lo[rest], hi[rest], depth[rest], smear[rest]
        centre_value = 0.5 * (centre.lo[rest] + centre.hi[rest])
        k = min(4, len(lo))
        idx = np.argpartition(centre_value, k - 1)[:k]
        suspects.append((probe[idx], centre_value[idx], lo[idx], hi[idx]))
        small = np.all((hi - lo <= delta) | ~splittable, axis=1)
        if small.any():
            undecided_lo.append(lo[small])
            undecided_hi.append(hi[small])
            lo, hi, depth, smear = lo[~small], hi[~small], depth[~small], smear[~small]
        if len(lo):
            axis = split_axis(lo, hi, smear, splittable, delta)
            a_lo, a_hi, b_lo, b_hi = split(lo, hi, axis)
            stack_lo.append(np.concatenate([a_lo, b_lo]))
            stack_hi.append(np.concatenate([a_hi, b_hi]))
            stack_depth.append(np.concatenate([depth + 1, depth + 1]))
        over_time = time_limit is not None and time.perf_counter() - start > time_limit
        if stats.boxes >= max_boxes or over_time or (stats.batches % 50 == 0 and suspects):
            found = _local_search(cond, suspects)
            suspects.clear()
            if found is not None:
                return finish(Status.REFUTED, "counterexample found by local search", found)
            if stats.boxes >= max_boxes or over_time:
                for l, h, _ in zip(stack_lo, stack_hi, stack_depth):
                    undecided_lo.append(l)
                    undecided_hi.append(h)
                why = f"box budget of {max_boxes} exhausted" if stats.boxes >= max_boxes else f"time limit of {time_limit} s reached"
                return finish(Status.INCONCLUSIVE, why)
    if undecided_lo:
        found = _local_search(cond, suspects)
        if found is not None:
            return finish(Status.REFUTED, "counterexample found by local search", found)
        n = sum(len(u) for u in undecided_lo)
        return finish(Status.INCONCLUSIVE, f"{n} boxes narrower than delta={delta} could be neither proven nor refuted")
    return finish(Status.VERIFIED, f"every state satisfies {cond.name} >= 0")


def _local_search(cond: RegionCondition, suspects: list) -> Witness | None:
    if not suspects:
        return None
    x = np.concatenate([s[0] for s in suspects])
    v = np.concatenate([s[1] for s in suspects])
    lo = np.concatenate([s[2] for s in suspects])
    hi = np.concatenate([s[3] for s in suspects])
    order = np.argsort(v)[:8]
    found = search_counterexample(cond, x[order], lo[order], hi[order])
    if found is None:
        return None
    point, enc = found
    return Witness.from_point(point, (enc.lo[0], enc.hi[0]))


def split_axis(lo: np.ndarray, hi: np.ndarray, smear: np.ndarray, splittable: np.ndarray, delta: float) -> np.ndarray:
    """The coordinate to bisect per box: largest smear among splittable coordinates wider than delta
    (the widest such coordinate when no smear is informative)."""
    open_ = splittable & (hi - lo > delta)
    score = np.where(open_, smear, -1.0)
    axis = np.argmax(score, axis=1)
    flat = score[np.arange(len(lo)), axis] <= 0
    if flat.any():
        axis[flat] = np.argmax(np.where(open_[flat], hi[flat] - lo[flat], -1.0), axis=1)
    return axis


def split(lo: np.ndarray, hi: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bisect each box along its own ``axis``."""
    rows = np.arange(len(lo))
    mid = 0.5 * (lo[rows, axis] + hi[rows, axis])
    a_hi = hi.copy()
    a_hi[rows, axis] = mid
    b_lo = lo.copy()
    b_lo[rows, axis] = mid
    return lo, a_hi, b_lo, hi


def _pop_batch(stack_lo: list, stack_hi: list, stack_depth: list, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Take up to ``n`` boxes from the top of the stack (depth-first keeps memory bounded)."""
    lo, hi, depth = stack_lo.pop(), stack_hi.pop(), stack_depth.pop()
    if len(lo) > n:
        stack_lo.append(lo[n:])
        stack_hi.append(hi[n:])
        stack_depth.append(depth[n:])
        lo, hi, depth = lo[:n], hi[:n], depth[:n]
    return lo, hi, depth
