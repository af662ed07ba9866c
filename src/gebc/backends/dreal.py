"""dReal backend (optional): delta-complete decision of a gebc query, any condition.

dReal 4 (PyPI ``dreal``, needs the system IBEX library) is not a dependency of gebc. Its
``CheckSatisfiability`` does not release the GIL and its objects do not pickle, so every query
runs in its own worker process that builds the formula itself (from the SymPy condition, the
same one :func:`gebc.backends.smtlib.export_smt` prints in the dReal dialect) and is killed at
a hard wall-clock timeout.

Answers: unsat -> Verified. A delta-sat box is NOT a counterexample: its midpoint is re-checked
with gebc's rigorous evaluator; when that fails, a local minimisation of the condition inside the
region starts from the box (:func:`~gebc.backends.search_witness`) and its end point is
re-checked the same way. Refuted only when a state is proven there, else Inconclusive.
dReal builds its constants as doubles, so the negated query is asserted with a small positive
``margin`` (``condition < margin``): unsat then still proves ``condition >= 0`` although each
constant may be off by half an ulp.
"""

from __future__ import annotations

import importlib.util
import math
import multiprocessing as mp
import time

import numpy as np
import sympy as sp

from ..conditions import OMEGA, STATE_SYMBOLS, THETA, XI, Conditions
from ..errors import InputError
from ..prover import PAPER_CHART, Region, Status, compile_condition
from . import BackendResult, proven_witness, search_witness, stop_worker
from .smtlib import _state_expression

NAME = "dreal"


def dreal_available() -> bool:
    """Whether the ``dreal`` Python package can be imported (it needs the IBEX library)."""
    if importlib.util.find_spec("dreal") is None:
        return False
    try:
        import dreal  # noqa: F401, PLC0415
    except Exception:  # ImportError, or OSError from a missing libibex
        return False
    return True


def _require_dreal() -> None:
    if not dreal_available():
        from ..optional import missing

        raise missing("dreal", "backend")


# worker side (runs in the child process) -----------------------------------------------------
def _to_dreal(expr: sp.Expr, env: dict, dreal):
    """A dReal Expression for a SymPy expression (constants as doubles)."""
    cache: dict = {}

    def conv(e):
        if e in cache:
            return cache[e]
        if e.is_Symbol:
            out = env[e.name]
        elif e.is_Number:
            out = float(e)
        elif isinstance(e, sp.Add):
            out = conv(e.args[0])
            for a in e.args[1:]:
                out = out + conv(a)
        elif isinstance(e, sp.Mul):
            out = conv(e.args[0])
            for a in e.args[1:]:
                out = out * conv(a)
        elif isinstance(e, sp.Pow):
            base, exponent = e.args
            if exponent == sp.Rational(1, 2):
                out = dreal.sqrt(conv(base))
            elif exponent.is_Integer and exponent > 0:
                out = conv(base) ** int(exponent)
            elif exponent.is_Integer:
                out = 1.0 / (conv(base) ** int(-exponent))
            else:
                out = conv(base) ** float(exponent)
        elif isinstance(e, sp.Abs):
            out = (getattr(dreal, "abs", None) or abs)(conv(e.args[0]))
        else:
            name = {sp.sin: "sin", sp.cos: "cos", sp.tan: "tan", sp.asin: "asin", sp.acos: "acos", sp.atan: "atan",
                    sp.atan2: "atan2", sp.sinh: "sinh", sp.cosh: "cosh", sp.tanh: "tanh", sp.exp: "exp", sp.log: "log"}.get(type(e))
            if name is None:
                raise ValueError(f"no dReal form for {type(e).__name__}")
            out = getattr(dreal, name)(*[conv(a) for a in e.args])
        cache[e] = out
        return out

    return conv(expr)


def _worker(conn, expr: sp.Expr, bounds: dict, delta: float, margin: float) -> None:
    """Build and check the negated query in this process; send ('unsat'|'sat', box) or ('error', text)."""
    try:
        import dreal  # noqa: PLC0415

        env = {s.name: dreal.Variable(s.name) for s in STATE_SYMBOLS}
        th = env[THETA.name]
        xs = [env[x.name] for x in XI]
        ws = [env[w.name] for w in OMEGA]
        va, vb = bounds["omega"]
        parts = [bounds["theta"][0] <= th, th <= bounds["theta"][1]]
        parts += [c for x in xs for c in (-1.0 <= x, x <= 1.0)]
        parts += [c for w in ws for c in (-vb <= w, w <= vb)]
        parts.append(xs[0] * xs[0] + xs[1] * xs[1] + xs[2] * xs[2] == 1.0)
        wsq = ws[0] * ws[0] + ws[1] * ws[1] + ws[2] * ws[2]
        parts.append(wsq <= vb * vb)
        if va > 0:
            parts.append(va * va <= wsq)
        parts.append(_to_dreal(expr, env, dreal) < margin)
        box = dreal.CheckSatisfiability(dreal.And(*parts), delta)
        if box is None:
            conn.send(("unsat", None))
        else:
            conn.send(("sat", {name: (box[var].lb(), box[var].ub()) for name, var in env.items()}))
    except BaseException as err:  # report everything: the parent decides
        conn.send(("error", f"{type(err).__name__}: {err}"))
    finally:
        conn.close()


def _context():
    methods = mp.get_all_start_methods()
    return mp.get_context("fork" if "fork" in methods else "spawn")


# parent side ---------------------------------------------------------------------------------
def decide_dreal(conditions: Conditions, region: Region, *, condition: str = "y2", delta: float = 1e-3, timeout: float = 60.0,
                 margin: float = 1e-9) -> BackendResult:
    """Decide ``condition >= 0`` on ``region`` with dReal (delta-complete), in a killable worker.

    unsat -> Verified; delta-sat -> Refuted only if the box midpoint, or the end of a local
    search from the box inside the region, is a proven counterexample, else Inconclusive; timeout (``timeout`` s of wall clock, then the worker is terminated) or a
    dReal error -> Inconclusive. Raises :class:`~gebc.errors.InputError` when dReal is missing.
    """
    _require_dreal()
    if not (delta > 0 and math.isfinite(delta)):
        raise InputError("delta", f"must be a finite number > 0, got {delta}")
    start = time.perf_counter()
    expr = _state_expression(conditions, condition)
    bounds = {"theta": (region.theta_lo, region.theta_hi), "omega": (region.omega_lo, region.omega_hi)}
    ctx = _context()
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_worker, args=(child, expr, bounds, float(delta), float(margin)), daemon=True)
    proc.start()
    child.close()
    raw: dict = {"delta": delta, "margin": margin}

    def result(status: Status, message: str, witness=None) -> BackendResult:
        return BackendResult(status, NAME, time.perf_counter() - start, message, witness, raw)

    try:
        if not parent.poll(timeout):
            return result(Status.INCONCLUSIVE, f"dReal timed out after {timeout} s (worker terminated)")
        try:
            answer, payload = parent.recv()
        except EOFError:
            return result(Status.INCONCLUSIVE, f"dReal worker died (exit code {proc.exitcode})")
    finally:
        stop_worker(proc, parent)
    raw["answer"] = answer
    if answer == "error":
        raw["error"] = payload
        return result(Status.INCONCLUSIVE, f"dReal failed: {payload}")
    if answer == "unsat":
        return result(Status.VERIFIED, f"unsat: every state satisfies {condition} >= 0 (margin {margin})")
    raw["box"] = payload
    mid = {k: 0.5 * (lo + hi) for k, (lo, hi) in payload.items()}
    theta = min(max(mid[THETA.name], region.theta_lo), region.theta_hi)
    xi = np.array([mid[x.name] for x in XI])
    if not np.linalg.norm(xi) > 0:
        xi = np.array([0.0, 0.0, 1.0])
    omega = np.array([mid[w.name] for w in OMEGA])
    r = float(np.linalg.norm(omega))
    if r > region.omega_hi or r < region.omega_lo:
        target = min(max(r, region.omega_lo), region.omega_hi)
        omega = omega * (target / r) if r > 0 else np.array([0.0, 0.0, target])
    compiled = compile_condition(conditions, condition, chart=PAPER_CHART)
    witness = proven_witness(compiled, theta, xi, omega)
    if witness is not None:
        return result(Status.REFUTED, "delta-sat box whose midpoint is a proven counterexample", witness)
    # the box points at where a counterexample may be: search from it inside the region
    rng = np.random.default_rng(0)
    starts = [(theta, xi, omega)] + [(rng.uniform(*payload[THETA.name]), np.array([rng.uniform(*payload[x.name]) for x in XI]),
                                      np.array([rng.uniform(*payload[w.name]) for w in OMEGA])) for _ in range(3)]
    witness = search_witness(compiled, region, starts)
    if witness is not None:
        return result(Status.REFUTED, "delta-sat box; a counterexample found by local search from it, proven by gebc's evaluator", witness)
    return result(Status.INCONCLUSIVE, "delta-sat box without a proven witness (none at its midpoint, none found by local search from it)")
