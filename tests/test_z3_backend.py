"""z3 backend: false regions Refuted with proven witnesses, true regions never Refuted, and no
contradiction with gebc's own prover."""

import math
import time

import mpmath
import pytest
import sympy as sp

import gebc.backends.z3 as z3_backend
from gebc.backends.z3 import decide_z3
from gebc.conditions import STATE_SYMBOLS, Conditions
from gebc.controllers import Controller, GeometricPD, paper_controller
from gebc.errors import InputError
from gebc.model import AttitudeSystem, Uncertainty
from gebc.prover import Region, Status, prove
from helpers import PAPER_J, paper_barrier

CASES = {
    "geometric-torque": Conditions(AttitudeSystem(PAPER_J, Uncertainty.box(0.3)), GeometricPD(0.005, 0.02, J=PAPER_J), paper_barrier()),
    "custom-polynomial": Conditions(AttitudeSystem(PAPER_J, Uncertainty.ball(0.2)), Controller.from_function(
        lambda R, W: sp.Matrix([-2 * (R[2, 1] - R[1, 2]) - 3 * W[0], -2 * (R[0, 2] - R[2, 0]) - 3 * W[1] + R[0, 1] * W[2], -(R[1, 0] - R[0, 1]) - 3 * W[2]]),
        output="acceleration", name="poly"), paper_barrier()),
}
FALSE_REGION = Region(0.0, 0.05, 0.0, 2.5)  # y2 ~ 4.68 - |Omega|^2 < 0 near theta = 0


def mp_value(cond, w):
    with mpmath.workdps(50):
        xi = [mpmath.mpf(v) for v in w.xi]
        n = mpmath.sqrt(sum(v * v for v in xi))
        f = sp.lambdify(STATE_SYMBOLS, cond.y2, modules="mpmath")
        return f(mpmath.mpf(w.theta), *[v / n for v in xi], *[mpmath.mpf(v) for v in w.omega])


def in_region(w, region):
    return region.theta_lo <= w.theta <= region.theta_hi and region.omega_lo - 1e-12 <= math.hypot(*w.omega) <= region.omega_hi + 1e-12


@pytest.mark.parametrize("name", list(CASES))
def test_known_false_region_is_refuted_quickly(name):
    cond = CASES[name]
    start = time.perf_counter()
    res = decide_z3(cond, FALSE_REGION, timeout=30.0)
    assert time.perf_counter() - start < 30.0
    assert res.status is Status.REFUTED, str(res)
    assert res.backend == "z3" and res.witness is not None
    assert res.witness.value[0] <= res.witness.value[1] < 0
    assert in_region(res.witness, FALSE_REGION)
    assert mp_value(cond, res.witness) < 0


@pytest.mark.parametrize("name", list(CASES))
def test_true_region_is_never_refuted(name):
    cond = CASES[name]
    region = Region(0.0, 0.05, 0.0, 1.0)
    assert prove(cond, region).status is Status.VERIFIED
    res = decide_z3(cond, region, timeout=4.0)
    assert res.status in (Status.VERIFIED, Status.INCONCLUSIVE), str(res)
    if res.status is Status.INCONCLUSIVE:
        assert res.message


@pytest.mark.parametrize("name", list(CASES))
def test_agrees_with_the_prover(name):
    cond = CASES[name]
    expected = {
        Region(0.0, 0.0, 0.0, 1.0): Status.VERIFIED,  # theta = 0 exactly: cos = 1, sin = 0 in the export
        Region(0.0, 0.0, 2.4, 2.5): Status.REFUTED,  # y2 = 4.68 - |Omega|^2 there
        Region(0.1, 0.15, 2.4, 2.5): Status.REFUTED,
        FALSE_REGION: Status.REFUTED,
        Region(0.0, 0.05, 0.0, 1.0): None,  # true, but too hard for z3 in 3 s
    }
    for region, want in expected.items():
        ours = decide_z3(cond, region, timeout=3.0)
        theirs = prove(cond, region, keep_leaves=False, max_boxes=50_000, time_limit=10.0)
        assert {ours.status, theirs.status} != {Status.VERIFIED, Status.REFUTED}, f"{region}: z3 {ours}, prove {theirs}"
        if want is not None:
            assert ours.status is want, f"{region}: {ours}"
        if ours.witness is not None:
            assert in_region(ours.witness, region) and ours.witness.value[1] < 0
            assert mp_value(cond, ours.witness) < 0


def test_unproven_model_is_inconclusive(monkeypatch):
    """A sat model is reported Refuted only when gebc's rigorous evaluator confirms it."""
    monkeypatch.setattr(z3_backend, "proven_witness", lambda *a, **k: None)
    res = decide_z3(CASES["geometric-torque"], FALSE_REGION, timeout=30.0)
    assert res.status is Status.INCONCLUSIVE and "not a proven counterexample" in res.message


def test_timeout_is_inconclusive():
    # a true region of realistic size that z3 does not prove in time (README's backend table:
    # Inconclusive at a 20 s limit): the answer must be Inconclusive, within the limit
    region = Region(0.0, 0.05, 0.0, 1.5)
    assert prove(CASES["geometric-torque"], region).status is Status.VERIFIED
    res = decide_z3(CASES["geometric-torque"], region, timeout=0.5)
    assert res.status is Status.INCONCLUSIVE, str(res)
    assert "unknown" in res.message and res.raw["answer"] == "unknown"
    assert res.seconds < 10.0


def test_non_polynomial_condition_is_rejected():
    cond = Conditions(AttitudeSystem(PAPER_J, Uncertainty.box(0.3)), paper_controller("K1", reading="reordered"), paper_barrier())
    with pytest.raises(InputError, match="dreal"):
        decide_z3(cond, FALSE_REGION)
