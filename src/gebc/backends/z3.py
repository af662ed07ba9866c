"""z3 backend: decide a gebc query exactly with z3's nonlinear real arithmetic (nlsat).

The standard-dialect script of :func:`gebc.backends.smtlib.export_smt` (negated query, set
enclosing the region, exact constants) is parsed into z3. unsat -> Verified; sat -> the model
is turned into a float state and re-checked with gebc's rigorous evaluator (Refuted only when
the violation is proven there); unknown / timeout -> Inconclusive.
"""

from __future__ import annotations

import math
import time
from fractions import Fraction

import numpy as np

from ..conditions import Conditions
from ..prover import PAPER_CHART, Region, Status, compile_condition
from . import BackendResult, proven_witness
from .smtlib import smt_query

NAME = "z3"


def _import_z3():
    try:
        import z3  # noqa: PLC0415
    except ImportError as err:  # z3-solver is an extra
        from ..optional import missing

        raise missing("z3", "backend") from err
    return z3


def _value(z3, model, name: str) -> float:
    """A model value as a float (rationals exactly rounded, algebraic numbers via a close rational)."""
    v = model.eval(z3.Real(name), model_completion=True)
    if z3.is_rational_value(v):
        return float(Fraction(v.numerator_as_long(), v.denominator_as_long()))
    if z3.is_algebraic_value(v):
        r = v.approx(40)
        return float(Fraction(r.numerator_as_long(), r.denominator_as_long()))
    return float(v.as_decimal(40).rstrip("?"))  # pragma: no cover - other numerals


def model_state(z3, model, region: Region) -> tuple[float, np.ndarray, np.ndarray]:
    """(theta, xi, Omega) of a model of the standard-dialect script, clamped into ``region``.

    The exported set encloses the region (bounds rounded outward), so a model may sit a hair
    outside it; theta and |Omega| are clamped back (the witness is re-checked anyway).
    """
    c, s = _value(z3, model, "cos_theta"), _value(z3, model, "sin_theta")
    theta = min(max(math.atan2(s, c), region.theta_lo), region.theta_hi)
    xi = np.array([_value(z3, model, f"xi{i}") for i in (1, 2, 3)])
    if not np.linalg.norm(xi) > 0:
        xi = np.array([0.0, 0.0, 1.0])
    omega = np.array([_value(z3, model, f"w{i}") for i in (1, 2, 3)])
    r = float(np.linalg.norm(omega))
    if r > region.omega_hi:
        omega *= region.omega_hi / r
    elif r < region.omega_lo:
        omega = omega * (region.omega_lo / r) if r > 0 else np.array([0.0, 0.0, region.omega_lo])
    return theta, xi, omega


def decide_z3(conditions: Conditions, region: Region, *, condition: str = "y2", timeout: float = 10.0) -> BackendResult:
    """Decide ``condition >= 0`` on ``region`` with z3 (exact arithmetic).

    Raises :class:`~gebc.errors.InputError` (from the exporter) when the condition is not
    polynomial in (cos theta, sin theta, xi, Omega), e.g. for the Euler-angle PD.
    ``timeout`` (seconds) is z3's own limit; when reached the result is Inconclusive.
    """
    z3 = _import_z3()
    start = time.perf_counter()
    query = smt_query(conditions, region, condition=condition, dialect="smtlib")
    solver = z3.SolverFor("QF_NRA")
    solver.set("timeout", max(1, int(round(timeout * 1000))))
    solver.add(z3.parse_smt2_string(query.text))
    solve_start = time.perf_counter()
    answer = solver.check()
    solve_seconds = time.perf_counter() - solve_start
    raw = {"answer": str(answer), "solve_seconds": solve_seconds, "variables": [v.name for v in query.variables]}

    def result(status: Status, message: str, witness=None) -> BackendResult:
        return BackendResult(status, NAME, time.perf_counter() - start, message, witness, raw)

    if answer == z3.unsat:
        return result(Status.VERIFIED, f"unsat: every state satisfies {condition} >= 0")
    if answer == z3.unknown:
        return result(Status.INCONCLUSIVE, f"z3 returned unknown ({solver.reason_unknown()}) after {solve_seconds:.3f} s")
    model = solver.model()
    theta, xi, omega = model_state(z3, model, region)
    raw["model"] = {"theta": theta, "xi": xi.tolist(), "omega": omega.tolist()}
    witness = proven_witness(compile_condition(conditions, condition, chart=PAPER_CHART), theta, xi, omega)
    if witness is None:
        return result(Status.INCONCLUSIVE, "sat, but the model's state is not a proven counterexample in floating point")
    return result(Status.REFUTED, "sat: z3 model re-checked rigorously", witness)
