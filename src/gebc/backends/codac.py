"""codac 2 (C++ interval constraint programming) as an independent decision procedure.

The condition is rebuilt from the SAME symbolic definition (:meth:`Conditions.expressions`)
over the 6-D chart (theta, polar, azimuth, r, polar_w, azimuth_w) with
``xi = u(polar, azimuth)``, ``Omega = r u(polar_w, azimuth_w)``,
``u(p, a) = (sin p cos a, sin p sin a, cos p)``, and translated into codac's expression API.
A contractor-based paver, ``codac.CtcInverse(f, [-oo, 0])`` (the states where the condition
may be <= 0) applied box by box with bisection, runs over the region box (angles out to the
real +-pi): when every box contracts to empty no state violates the condition (Verified).
A box's midpoint where codac's own evaluation of f is < 0 ends the search; that point (or the
midpoints of the smallest boxes left) are re-checked with gebc's rigorous evaluator
(:func:`~gebc.backends.proven_witness`); when none is proven, a local minimisation inside the
region starts from them (:func:`~gebc.backends.search_witness`) and its end points are checked
the same way. Refuted only when a state is proven there.

codac's C++ calls cannot be interrupted from Python, so the paver runs in a worker process
('fork') that is terminated at the wall-clock ``timeout`` (Inconclusive).

codac is imported ONLY in that worker: importing it switches the process's floating-point
rounding mode to upward (its interval library does so at load time), which would silently
change every float result of the importing process (numpy, gebc's own evaluators, hypothesis).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time
from typing import Any

import numpy as np
import sympy as sp

from .. import optional
from ..conditions import Conditions
from ..prover import PAPER_CHART, Region, Status, compile_condition
from . import BackendResult, proven_witness, search_witness, stop_worker

_VARS = sp.symbols("theta polar azimuth r polar_w azimuth_w", real=True)


def _unit(p: sp.Expr, a: sp.Expr) -> sp.Matrix:
    return sp.Matrix([sp.sin(p) * sp.cos(a), sp.sin(p) * sp.sin(a), sp.cos(p)])


def chart_expression(conditions: Conditions, condition: str = "y2") -> sp.Expr:
    """The condition over (theta, polar, azimuth, r, polar_w, azimuth_w)."""
    t, p, a, r, pw, aw = _VARS
    return conditions.expressions(t, _unit(p, a), r * _unit(pw, aw), r**2)[condition]


def _state(x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    t, p, a, r, pw, aw = (float(v) for v in x)
    xi = np.array([math.sin(p) * math.cos(a), math.sin(p) * math.sin(a), math.cos(p)])
    w = r * np.array([math.sin(pw) * math.cos(aw), math.sin(pw) * math.sin(aw), math.cos(pw)])
    return t, xi, w


class _Translator:
    """SymPy tree -> codac ScalarExpr over a VectorVar of the chart variables (rigorous constants)."""

    def __init__(self, codac: Any, variables: tuple[sp.Symbol, ...]):
        self.c = codac
        self.x = codac.VectorVar(len(variables))
        self.index = {v: i for i, v in enumerate(variables)}
        self.cache: dict[sp.Basic, Any] = {}
        self.functions = {sp.sin: codac.sin, sp.cos: codac.cos, sp.tan: codac.tan, sp.asin: codac.asin, sp.acos: codac.acos,
                          sp.atan: codac.atan, sp.Abs: codac.abs, sp.exp: codac.exp, sp.log: codac.log}

    def const(self, v: int) -> Any:
        f = float(v)
        if math.isfinite(f) and int(f) == v:
            return self.c.Interval(f)
        return self.c.Interval(self.c.prev_float(f), self.c.next_float(f))

    def __call__(self, e: sp.Basic) -> Any:
        if e in self.cache:
            return self.cache[e]
        c = self.c
        if e in self.index:
            out = self.x[self.index[e]]
        elif e.is_Integer:
            out = self.const(int(e))
        elif e.is_Rational:
            out = self.const(int(e.p)) / self.const(int(e.q))
        elif e is sp.pi:
            out = c.Interval(math.pi, c.next_float(math.pi))  # float(pi) < pi
        elif e.is_Float:
            sign, man, exp, _ = e._mpf_
            out = self.const((-1) ** sign * int(man)) * c.Interval(2.0 ** int(exp))
        elif isinstance(e, (sp.Add, sp.Mul)):
            args = [self(a) for a in e.args]
            out = args[0]
            for a in args[1:]:
                out = out + a if isinstance(e, sp.Add) else out * a
        elif isinstance(e, sp.Pow):
            base, n = e.args
            if n.is_Integer:
                out = self._power(self(base), abs(int(n)))
                if int(n) < 0:
                    out = c.Interval(1.0) / out
            elif n == sp.Rational(1, 2):
                out = c.sqrt(self(base))
            elif n == sp.Rational(-1, 2):
                out = c.Interval(1.0) / c.sqrt(self(base))
            else:
                raise ValueError(f"codac backend: unsupported power {e}")
        elif isinstance(e, sp.atan2):
            out = c.atan2(self(e.args[0]), self(e.args[1]))
        elif e.func in self.functions:
            out = self.functions[e.func](self(e.args[0]))
        else:
            raise ValueError(f"codac backend: unsupported operation {e.func}")
        self.cache[e] = out
        return out

    def _power(self, b: Any, n: int) -> Any:
        if n == 0:
            return self.c.Interval(1.0)
        if n == 1:
            return b
        half = self._power(b, n // 2)
        sq = self.c.sqr(half)  # even powers via sqr: tight on boxes straddling 0
        return sq * b if n % 2 else sq


def _region_box(region: Region) -> list[list[float]]:
    pi_up = math.nextafter(math.pi, math.inf)  # the real pi is in [float(pi), next_float(pi)]
    return [[region.theta_lo, region.theta_hi], [0.0, pi_up], [-pi_up, pi_up],
            [region.omega_lo, region.omega_hi], [0.0, pi_up], [-pi_up, pi_up]]


def _worker(expression: sp.Expr, box: list[list[float]], eps: float, keep: int, conn: Any) -> None:
    """Pave in the child; send (kind, payload) back: ('verified', n), ('point', (x, n)) or
    ('boxes', (lo, hi, n)) with the ``keep`` smallest undecided boxes."""
    try:
        import codac

        tr = _Translator(codac, _VARS)
        f = codac.AnalyticFunction([tr.x], tr(expression))
        ctc = codac.CtcInverse(f, codac.Interval(-codac.oo, 0.0))
        stack = [codac.IntervalVector(box)]
        small: list[tuple[float, list[float], list[float]]] = []
        n = 0
        while stack:
            b = stack.pop()
            n += 1
            ctc.contract(b)
            if b.is_empty():
                continue
            lo = [b[i].lb() for i in range(6)]
            hi = [b[i].ub() for i in range(6)]
            mid = [min(max(0.5 * (l + h), l), h) for l, h in zip(lo, hi)]
            if f.eval(codac.IntervalVector([[m, m] for m in mid])).ub() < 0:
                conn.send(("point", (mid, n)))
                return
            widths = [h - l for l, h in zip(lo, hi)]
            k = int(np.argmax(widths))
            if widths[k] <= eps:
                small.append((max(widths), lo, hi))
                continue
            left, right = b.bisect(k)
            stack.append(right)
            stack.append(left)
        if not small:
            conn.send(("verified", n))
        else:
            small.sort(key=lambda s: s[0])
            conn.send(("boxes", ([s[1] for s in small[:keep]], [s[2] for s in small[:keep]], len(small), n)))
    except BaseException as exc:  # report, never hang the parent
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def available() -> bool:
    """Whether codac can be imported (checked without importing it: see the module docstring)."""
    return optional.available("codac")


def decide_codac(conditions: Conditions, region: Region, *, condition: str = "y2", timeout: float = 30.0, eps: float = 1e-6, keep: int = 20) -> BackendResult:
    """Decide ``condition >= 0`` on ``region`` with codac's contractor paver.

    ``eps``: boxes whose widest side is below this are not bisected further (left undecided,
    and their midpoints tried as witnesses). ``timeout``: wall-clock seconds before the worker
    process is terminated (Inconclusive). Refuted only with a witness proven by gebc's
    rigorous evaluator. Raises :class:`~gebc.optional.MissingDependency` without codac.
    """
    if not available():
        raise optional.missing("codac", "backend")
    start = time.perf_counter()
    expression = chart_expression(conditions, condition)
    box = _region_box(region)
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_worker, args=(expression, box, eps, keep, child), daemon=True)
    proc.start()
    child.close()
    try:
        if parent.poll(max(0.0, timeout - (time.perf_counter() - start))):
            kind, payload = parent.recv()
        else:
            kind, payload = "timeout", None
    except EOFError:
        kind, payload = "error", f"worker exited with code {proc.exitcode}"
    finally:
        stop_worker(proc, parent)

    def result(status: Status, msg: str, witness=None, raw=None) -> BackendResult:
        return BackendResult(status, "codac", time.perf_counter() - start, msg, witness, raw or {})

    if kind == "timeout":
        return result(Status.INCONCLUSIVE, f"time limit of {timeout} s reached")
    if kind == "error":
        return result(Status.INCONCLUSIVE, f"codac failed: {payload}")
    if kind == "verified":
        return result(Status.VERIFIED, f"every box contracted to empty ({payload} boxes)", raw={"boxes": payload})
    compiled = compile_condition(conditions, condition, chart=PAPER_CHART)
    if kind == "point":
        points, n = [payload[0]], payload[1]
        raw = {"boxes": n, "point": payload[0]}
        message = f"codac found a point with {condition} < 0 after {n} boxes"
    else:
        lo, hi, count, n = payload
        points = [[0.5 * (a + b) for a, b in zip(l, h)] for l, h in zip(lo, hi)]
        raw = {"boxes": n, "undecided": count, "lo": lo, "hi": hi}
        message = f"{count} boxes narrower than eps={eps} possibly violate {condition} >= 0"
    states = []
    for x in points:
        x = list(x)
        if region.omega_lo < region.omega_hi:  # keep |Omega| inside the shell despite rounding
            x[3] = min(max(x[3], region.omega_lo * (1 + 1e-12)), region.omega_hi * (1 - 1e-12))
        theta, xi, omega = _state(np.asarray(x))
        theta = min(max(theta, region.theta_lo), region.theta_hi)
        states.append((theta, xi, omega))
        w = proven_witness(compiled, theta, xi, omega)
        if w is not None and region.omega_lo <= w.omega_norm <= region.omega_hi:
            return result(Status.REFUTED, message + "; witness proven by gebc's evaluator", w, raw)
    # the boxes point at where a counterexample may be: search from them inside the region
    w = search_witness(compiled, region, states)
    if w is not None:
        return result(Status.REFUTED, message + "; a counterexample found by local search from them, proven by gebc's evaluator", w, raw)
    return result(Status.INCONCLUSIVE, message + "; no candidate point proven negative, none found by local search", raw=raw)
