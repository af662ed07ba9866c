"""The arb re-checker of certificates (gebc.certificate): honest certificates pass, tampered
ones fail, and the ball arithmetic underneath is sound where arb itself is loose or NaN."""

import copy
import math

import mpmath
import numpy as np
import pytest
import sympy as sp
from flint import arb

from gebc.certificate import ArbProgram, ball, check_certificate, check_cover
from gebc.model import AttitudeSystem, Uncertainty
from gebc.prover import Region, compile_condition, prove
from gebc.results import certificate_dict, load_certificate, save_certificate
from helpers import standard_cases, PAPER_J

SYSTEM = AttitudeSystem(PAPER_J, Uncertainty.box(0.3))
CASES = standard_cases()
_COMPILED: dict = {}
_CERTS: dict = {}


def certificate(name: str, region: Region, status: str) -> dict:
    key = (name, region)
    if key not in _CERTS:
        if name not in _COMPILED:
            _COMPILED[name] = compile_condition(CASES[name])
        rc = _COMPILED[name]
        proof = prove(CASES[name], region, compiled=rc, keep_leaves=True)
        assert str(proof.status) == status, str(proof)
        _CERTS[key] = certificate_dict(proof, rc)
    return copy.deepcopy(_CERTS[key])


TRUE = {
    "K1-reordered": Region(0.0, 0.05, 0.0, 1.5),
    "K2-acceleration": Region(0.2, 0.21, 0.0, 1.2),  # near the envelope: leaves need splitting
    "geometric-nondiagonal": Region(0.2, 0.21, 0.0, 1.45),
    "custom-nonpolynomial": Region(0.2, 0.21, 0.5, 0.9),
}
FALSE = {
    "K1-reordered": Region(0.0, 0.05, 0.0, 2.5),
    "geometric-nondiagonal": Region(0.0, 0.05, 0.0, 2.5),
    "custom-nonpolynomial": Region(0.2, 0.21, 0.0, 2.5),
}


# --- ball arithmetic ---------------------------------------------------------------------------
def bounds(x: arb) -> tuple[float, float]:
    return float(x.lower()), float(x.upper())


def test_ball_contains_its_interval_exactly():
    b = ball(0.1, 0.3)
    assert b.lower() <= arb(0.1) and b.upper() >= arb(0.3)
    assert ball(0.1).is_exact() and ball(0.1) == arb(0.1)


def test_even_powers_and_abs_of_balls_straddling_zero():
    x, y = sp.symbols("x y", real=True)
    p = ArbProgram([x**2, x**4, x**3, sp.Abs(x), x**2 + y**2, 1 / x**2], [x, y])
    sq, fourth, cube, ab, r2, inv = p([ball(-1.0, 2.0), ball(-3.0, 0.5)])
    # an arb ball's radius has a 30-bit mantissa, so [0, 4] comes out as [-7e-9, 4 + 7e-9]
    near = lambda v, target, tol: target - tol <= v <= target + tol  # noqa: E731
    lo, hi = bounds(sq)
    assert near(lo, 0.0, 1e-7) and lo <= 0 and 4.0 <= hi and near(hi, 4.0, 1e-7)  # arb's own b**2 / b*b: [-2, 4]
    assert bounds(arb.union(arb(-1), arb(2)) ** 2)[0] <= -1.9  # arb alone: why even powers are done by hand
    assert near(bounds(fourth)[0], 0.0, 1e-7) and near(bounds(fourth)[1], 16.0, 1e-7)
    assert near(bounds(cube)[0], -1.0, 1e-7) and near(bounds(cube)[1], 8.0, 1e-7)
    assert near(bounds(ab)[0], 0.0, 1e-7) and near(bounds(ab)[1], 2.0, 1e-7)
    assert near(bounds(r2)[0], 0.0, 1e-7)
    assert not inv.is_finite()  # 1 / [0, 4]: NaN, so it fails every check


def test_atan2_on_the_branch_cut_covers_minus_pi_to_pi():
    x, y = sp.symbols("x y", real=True)
    p = ArbProgram([sp.atan2(y, x)], [y, x])
    for yb in (ball(-1e-3, 1e-3), ball(0.0, 1e-3), ball(-1e-3, 0.0), arb(0)):
        (v,) = p([yb, ball(-2.0, -1.0)])
        assert v.lower() <= -arb.pi() or yb.lower() >= 0  # y >= 0: atan2 = pi is reached
        assert v.upper() >= arb.pi()
    (v,) = p([ball(-1.0, 1.0), ball(-1.0, 1.0)])  # the origin inside
    assert v.lower() <= -arb.pi() and v.upper() >= arb.pi()
    (v,) = p([ball(0.5, 1.0), ball(1.0, 2.0)])  # away from the cut: tight
    assert bounds(v)[0] > 0.2 and bounds(v)[1] < 0.8


def test_partial_functions_clip_to_their_domain():
    x = sp.Symbol("x", real=True)
    p = ArbProgram([sp.asin(x), sp.acos(x), sp.sqrt(x)], [x])
    a, c, s = p([ball(0.9, 1.0 + 1e-12)])  # arb's own asin/acos give NaN here
    assert a.is_finite() and a.upper() >= arb.pi() / 2 and bounds(a)[0] <= math.asin(0.9)
    assert c.is_finite() and c.lower() <= 0 and bounds(c)[1] >= math.acos(0.9)
    a, c, s = p([ball(-1e-12, 0.25)])
    assert -1e-8 < bounds(s)[0] <= 0.0 and bounds(s)[1] >= 0.5
    a, c, s = p([ball(1.5, 2.0)])  # entirely outside: NaN
    assert not a.is_finite() and not c.is_finite()


def test_evaluator_encloses_mpmath_values_of_the_conditions():
    rng = np.random.default_rng(1)
    for name in ("K1-reordered", "custom-nonpolynomial"):
        rc = compile_condition(CASES[name])
        expr = sp.sympify(sp.srepr(rc.expression))  # as a checker sees it
        variables = sorted(expr.free_symbols, key=lambda s: [str(v) for v in rc.point_program.variables].index(s.name))
        prog = ArbProgram([expr], variables)
        f = sp.lambdify(variables, expr, modules="mpmath")
        for _ in range(20):
            pt = [rng.uniform(0, 1), rng.uniform(0, 3), rng.uniform(-3, 3), rng.uniform(-2, 2), rng.uniform(0, 3), rng.uniform(-3, 3)]
            (v,) = prog([arb(t) for t in pt])
            with mpmath.workdps(40):
                exact = f(*[mpmath.mpf(t) for t in pt])
            assert v.lower() <= arb(str(exact)) + arb("1e-30") and v.upper() >= arb(str(exact)) - arb("1e-30")


# --- coverage ----------------------------------------------------------------------------------
def test_cover_check():
    chart_lo, chart_hi = [0.0, 0.0], [1.0, 2.0]
    tiles = ([[0, 0], [0.5, 0], [0.5, 1]], [[0.5, 2], [1, 1], [1, 2]])
    assert check_cover(*tiles, chart_lo, chart_hi)[0]
    gap = ([[0, 0], [0.5, 0]], [[0.5, 2], [1, 1]])
    assert not check_cover(*gap, chart_lo, chart_hi)[0]
    # an overlap compensated by a gap: volumes agree, the tiling is still wrong
    overlap = ([[0, 0], [0.25, 0], [0.5, 1.0]], [[0.75, 2], [0.75, 1], [1, 2]])
    ok, why = check_cover(*overlap, chart_lo, chart_hi)
    assert not ok, why
    outside = ([[0, 0], [0.5, 0]], [[0.5, 2], [1.5, 2]])
    assert not check_cover(*outside, chart_lo, chart_hi)[0]
    # a pinwheel tiles but has no guillotine cut: rejected (errs on the safe side)
    pin = ([[0, 0], [2, 0], [1, 2], [0, 1], [1, 1]], [[2, 1], [3, 2], [3, 3], [1, 3], [2, 2]])
    assert not check_cover(*pin, [0, 0], [3, 3])[0]


# --- honest certificates -----------------------------------------------------------------------
@pytest.mark.parametrize("name", list(TRUE))
def test_verified_certificates_check(name):
    cert = certificate(name, TRUE[name], "Verified")
    report = check_certificate(cert)
    assert report.ok, str(report)
    assert report.status == "Verified" and report.leaves == len(cert["leaves"]["lo"]) > 0
    assert report.mode == ("generic" if name == "custom-nonpolynomial" else "quadratic")
    assert "certificate OK" in str(report)


@pytest.mark.parametrize("name", list(FALSE))
def test_refuted_certificates_check(name):
    cert = certificate(name, FALSE[name], "Refuted")
    report = check_certificate(cert)
    assert report.ok, str(report)
    assert report.status == "Refuted"


def test_round_trip_through_json(tmp_path):
    name = "K2-acceleration"
    rc = compile_condition(CASES[name])
    proof = prove(CASES[name], TRUE[name], compiled=rc)
    path = save_certificate(proof, rc, tmp_path / "cert.json")
    data = load_certificate(path)
    assert data["leaves"]["lo"] == proof.leaves_lo.tolist() and data["leaves"]["mu"] == proof.leaves_mu.tolist()
    assert np.array_equal(np.array(data["leaves"]["hi"]), proof.leaves_hi)
    assert check_certificate(path).ok
    assert check_certificate(str(path)).ok


# --- tampering ---------------------------------------------------------------------------------
def test_deleted_leaf_is_caught():
    for name in ("K1-reordered", "custom-nonpolynomial"):
        cert = certificate(name, TRUE[name], "Verified")
        i = len(cert["leaves"]["lo"]) // 2
        for key in ("lo", "hi"):
            del cert["leaves"][key][i]
        if cert["leaves"]["mu"] is not None:
            del cert["leaves"]["mu"][i]
        report = check_certificate(cert)
        assert not report.ok and "cover" in report.message, str(report)


def test_overlapping_leaf_is_caught():
    cert = certificate("K1-reordered", TRUE["K1-reordered"], "Verified")
    # a leaf replaced by a copy of another of the same volume: the volumes add up, but there is
    # an overlap and a gap
    lo, hi = cert["leaves"]["lo"], cert["leaves"]["hi"]
    vol = lambda i: np.prod(np.subtract(hi[i], lo[i]))  # noqa: E731
    i, j = next((i, j) for i in range(len(lo)) for j in range(i + 1, len(lo)) if vol(i) == vol(j))
    lo[j], hi[j] = list(lo[i]), list(hi[i])
    report = check_certificate(cert)
    assert not report.ok and "cover" in report.message, str(report)


@pytest.mark.parametrize("bad_mu", [0.5, 0.0, -1e6, float("nan")])
def test_bad_multiplier_is_caught(bad_mu):
    cert = certificate("K1-reordered", TRUE["K1-reordered"], "Verified")
    cert["leaves"]["mu"][3] = bad_mu
    report = check_certificate(cert)
    assert not report.ok, str(report)
    assert [f.leaf for f in report.failures] == [3]


def test_raised_omega_bound_is_caught():
    cert = certificate("K1-reordered", TRUE["K1-reordered"], "Verified")
    cert["region"]["omega"][1] = 2.5  # the claim is now false (the region is Refuted)
    report = check_certificate(cert)
    assert not report.ok and report.failures, str(report)
    cert = certificate("custom-nonpolynomial", TRUE["custom-nonpolynomial"], "Verified")
    cert["region"]["omega"][1] = 2.5  # generic leaves no longer cover the shell
    assert not check_certificate(cert).ok


def test_tampered_quadratic_form_is_caught():
    cert = certificate("K1-reordered", TRUE["K1-reordered"], "Verified")
    cert["quadratic"]["c0"] = sp.srepr(sp.sympify(cert["quadratic"]["c0"]) + 100)  # an easier, false bound
    report = check_certificate(cert)
    assert not report.ok and "quadratic decomposition" in report.message, str(report)


def test_tampered_witness_is_caught():
    base = certificate("K1-reordered", FALSE["K1-reordered"], "Refuted")
    safe = copy.deepcopy(base)
    safe["witness"]["coordinates"][3:] = [0.0, 0.0, 0.0]  # Omega = 0 near theta = 0: y2 > 0
    assert not check_certificate(safe).ok
    outside = copy.deepcopy(base)
    outside["witness"]["coordinates"][0] = 0.5  # theta outside the region
    assert not check_certificate(outside).ok
    too_fast = copy.deepcopy(base)
    too_fast["region"]["omega"][1] = 2.0  # the witness (|Omega| = 2.5) is outside the region now
    assert not check_certificate(too_fast).ok
    gen = certificate("custom-nonpolynomial", FALSE["custom-nonpolynomial"], "Refuted")
    gen["witness"]["coordinates"][3] = 0.0  # r = 0
    assert not check_certificate(gen).ok


def test_malformed_and_claimless_certificates_fail():
    cert = certificate("K1-reordered", TRUE["K1-reordered"], "Verified")
    assert not check_certificate({**cert, "format": "other"}).ok
    assert not check_certificate({**cert, "status": "Inconclusive"}).ok
    broken = copy.deepcopy(cert)
    del broken["leaves"]
    report = check_certificate(broken)
    assert not report.ok and "malformed" in report.message
