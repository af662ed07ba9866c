"""The arb re-checker of certificates (gebc.certificate): honest certificates pass, tampered
ones fail, and the ball arithmetic underneath is sound where arb itself is loose or NaN."""

import copy
import json
import math
import os
import zlib

import mpmath
import numpy as np
import pytest
import sympy as sp
from flint import arb

from gebc.certificate import ArbProgram, ball, check_certificate, check_cover
from gebc.conditions import Conditions
from gebc.config import load_scenario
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
        _CERTS[key] = {**certificate_dict(proof, rc), "_case": name}  # the checker ignores "_case"
    return copy.deepcopy(_CERTS[key])


def check(cert: dict, **kw):
    """check_certificate against the test case's own conditions (these certificates come from
    models built in Python, without a scenario record)."""
    return check_certificate(cert, conditions=CASES[cert["_case"]], **kw)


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
    report = check(cert)
    assert report.ok, str(report)
    assert report.status == "Verified" and report.leaves == len(cert["leaves"]["lo"]) > 0
    assert report.mode == ("generic" if name == "custom-nonpolynomial" else "quadratic")
    assert "certificate OK" in str(report)


@pytest.mark.parametrize("name", list(FALSE))
def test_refuted_certificates_check(name):
    cert = certificate(name, FALSE[name], "Refuted")
    report = check(cert)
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
    assert check_certificate(path, conditions=CASES[name]).ok
    assert check_certificate(str(path), conditions=CASES[name]).ok


# --- tampering ---------------------------------------------------------------------------------
def leaf_positions(n: int, key: str) -> list[int]:
    """The first, the middle, the last and three random leaves (seeded by a stable hash)."""
    rng = np.random.default_rng(zlib.crc32(key.encode()))
    return sorted({0, n // 2, n - 1, *(int(i) for i in rng.integers(1, n - 1, 3))})


@pytest.mark.parametrize("name", ["K1-reordered", "K2-acceleration", "custom-nonpolynomial"])
def test_deleted_leaf_is_caught_wherever_it_is(name):
    base = certificate(name, TRUE[name], "Verified")
    for i in leaf_positions(len(base["leaves"]["lo"]), f"delete-{name}"):
        cert = copy.deepcopy(base)
        for key in ("lo", "hi"):
            del cert["leaves"][key][i]
        if cert["leaves"]["mu"] is not None:
            del cert["leaves"]["mu"][i]
        report = check(cert)
        assert not report.ok and "cover" in report.message, (i, str(report))


def leaf_M(cert: dict, i: int) -> np.ndarray:
    """M (3x3, floats) of the certificate's quadratic form at the centre of leaf i."""
    q = cert["quadratic"]
    variables = [sp.Symbol(v, real=True) for v in q["variables"]]
    m = [float(sp.sympify(e).subs(dict(zip(variables, 0.5 * (np.array(cert["leaves"]["lo"][i]) + cert["leaves"]["hi"][i]))))) for e in q["M"]]
    return np.array([[m[0], m[1], m[2]], [m[1], m[3], m[4]], [m[2], m[4], m[5]]])


@pytest.mark.parametrize("name", ["K1-reordered", "K2-acceleration", "geometric-nondiagonal"])
def test_tampered_multiplier_is_caught_at_any_leaf(name):
    """A leaf's mu forged where the checker must catch it, at the first, the last and random
    leaves: one leaf false means the certificate fails, at that leaf. A mu between lambda_min(M)
    and 0 (and the forged mu = -0.5) makes N = M - mu I indefinite or negative definite, where
    the final inequality alone can still hold: the positive-definiteness checks must say so."""
    base = certificate(name, TRUE[name], "Verified")
    n = len(base["leaves"]["lo"])
    pd = ("N11 = M11 - mu", "N11 N22 - N12^2", "det N")
    cheap = name == "K1-reordered"  # 32 leaves; the others have 100+, some split: fewer whole re-checks
    for i in leaf_positions(n, f"mu-{name}") if cheap else sorted({0, n // 2, n - 1}):
        lam = np.linalg.eigvalsh(leaf_M(base, i))
        assert lam[0] < base["leaves"]["mu"][i] < 0 or base["leaves"]["mu"][i] < lam[0]
        for bad_mu, reasons in ((0.5 * lam[0], pd), (-0.5, pd), (-1e6, ("mu Vb^2",))) if cheap else ((0.5 * lam[0], pd), (-0.5, pd)):
            if bad_mu == -0.5:
                assert lam[0] < -0.5, lam  # -0.5 lies between lambda_min(M) and 0 here
            cert = copy.deepcopy(base)
            cert["leaves"]["mu"][i] = bad_mu
            report = check(cert, max_splits=16)  # a false leaf is bisected in vain: keep that short
            assert not report.ok, (i, bad_mu, str(report))
            assert [f.leaf for f in report.failures] == [i], (i, bad_mu, str(report))
            assert any(r in report.failures[0].reason for r in reasons), (i, bad_mu, report.failures[0].reason)


def test_every_leaf_is_checked():
    """The forged mu = -0.5 on each leaf in turn: no leaf may go unchecked."""
    base = certificate("K1-reordered", TRUE["K1-reordered"], "Verified")
    for i in range(len(base["leaves"]["lo"])):
        cert = copy.deepcopy(base)
        cert["leaves"]["mu"][i] = -0.5
        report = check(cert, max_splits=4)
        assert not report.ok and [f.leaf for f in report.failures] == [i], (i, str(report))


def test_overlapping_leaf_is_caught():
    cert = certificate("K1-reordered", TRUE["K1-reordered"], "Verified")
    # a leaf replaced by a copy of another of the same volume: the volumes add up, but there is
    # an overlap and a gap
    lo, hi = cert["leaves"]["lo"], cert["leaves"]["hi"]
    vol = lambda i: np.prod(np.subtract(hi[i], lo[i]))  # noqa: E731
    i, j = next((i, j) for i in range(len(lo)) for j in range(i + 1, len(lo)) if vol(i) == vol(j))
    lo[j], hi[j] = list(lo[i]), list(hi[i])
    report = check(cert)
    assert not report.ok and "cover" in report.message, str(report)


@pytest.mark.parametrize("bad_mu", [0.5, 0.0, -1e6, float("nan")])
def test_bad_multiplier_is_caught(bad_mu):
    cert = certificate("K1-reordered", TRUE["K1-reordered"], "Verified")
    cert["leaves"]["mu"][3] = bad_mu
    report = check(cert)
    assert not report.ok, str(report)
    assert [f.leaf for f in report.failures] == [3]


def test_raised_omega_bound_is_caught():
    cert = certificate("K1-reordered", TRUE["K1-reordered"], "Verified")
    cert["region"]["omega"][1] = 2.5  # the claim is now false (the region is Refuted)
    report = check(cert)
    assert not report.ok and report.failures, str(report)
    cert = certificate("custom-nonpolynomial", TRUE["custom-nonpolynomial"], "Verified")
    cert["region"]["omega"][1] = 2.5  # generic leaves no longer cover the shell
    assert not check(cert).ok


def test_tampered_quadratic_form_is_caught():
    cert = certificate("K1-reordered", TRUE["K1-reordered"], "Verified")
    cert["quadratic"]["c0"] = sp.srepr(sp.sympify(cert["quadratic"]["c0"]) + 100)  # an easier, false bound
    report = check(cert)
    assert not report.ok and "quadratic decomposition" in report.message, str(report)


def test_tampered_witness_is_caught():
    base = certificate("K1-reordered", FALSE["K1-reordered"], "Refuted")
    safe = copy.deepcopy(base)
    safe["witness"]["coordinates"][3:] = [0.0, 0.0, 0.0]  # Omega = 0 near theta = 0: y2 > 0
    assert not check(safe).ok
    outside = copy.deepcopy(base)
    outside["witness"]["coordinates"][0] = 0.5  # theta outside the region
    assert not check(outside).ok
    too_fast = copy.deepcopy(base)
    too_fast["region"]["omega"][1] = 2.0  # the witness (|Omega| = 2.5) is outside the region now
    assert not check(too_fast).ok
    gen = certificate("custom-nonpolynomial", FALSE["custom-nonpolynomial"], "Refuted")
    gen["witness"]["coordinates"][3] = 0.0  # r = 0
    assert not check(gen).ok


def test_malformed_and_claimless_certificates_fail():
    cert = certificate("K1-reordered", TRUE["K1-reordered"], "Verified")
    assert not check({**cert, "format": "other"}).ok
    assert not check({**cert, "status": "Inconclusive"}).ok
    broken = copy.deepcopy(cert)
    del broken["leaves"]
    report = check(broken)
    assert not report.ok and "malformed" in report.message


# --- the condition is rebuilt from the recorded scenario -----------------------------------------
EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")
REORDERED = os.path.join(EXAMPLES, "paper-gains-reordered.toml")
_SCENARIO_CERTS: dict = {}


def scenario_certificate(region: Region, status: str, controller: str = "K1", scenario_file: str = REORDERED) -> dict:
    """A certificate as gebc verify --certificate writes it: with the scenario record."""
    key = (region, controller, scenario_file)
    if key not in _SCENARIO_CERTS:
        sc = load_scenario(scenario_file)
        cond = Conditions(sc.system, sc.controller(controller), sc.barrier)
        rc = compile_condition(cond)
        proof = prove(cond, region, compiled=rc)
        assert str(proof.status) == status, str(proof)
        record = {"name": sc.name, "path": scenario_file, "controller": controller, **sc.source}
        _SCENARIO_CERTS[key] = json.loads(json.dumps(certificate_dict(proof, rc, scenario=record)))  # as on disk
    return copy.deepcopy(_SCENARIO_CERTS[key])


def test_recorded_scenario_rebuilds_the_condition():
    for cert in (scenario_certificate(Region(0.0, 0.05, 0.0, 1.5), "Verified"), scenario_certificate(Region(0.0, 0.05, 0.0, 2.5), "Refuted"),
                 scenario_certificate(Region(0.0, 0.05, 0.0, 1.5), "Verified", "geometric", os.path.join(EXAMPLES, "geometric-pd.toml"))):
        report = check_certificate(cert)
        assert report.ok, str(report)
        assert "rebuilt from controller" in report.condition and "identical" in report.condition


def _forge_easier(cert: dict, shift: int = 100) -> dict:
    """The forgery of issue 9: 100 added to the expression and to c0, the region widened to a
    provably false one. The quadratic identity, the coverage and every leaf still check."""
    forged = copy.deepcopy(cert)
    forged["expression"] = sp.srepr(sp.sympify(forged["expression"]) + shift)
    forged["quadratic"]["c0"] = sp.srepr(sp.sympify(forged["quadratic"]["c0"]) + shift)
    forged["region"]["omega"][1] = 2.5
    return forged


def test_forged_easier_condition_is_caught(monkeypatch):
    import gebc.certificate as checker

    forged = _forge_easier(scenario_certificate(Region(0.0, 0.05, 0.0, 1.5), "Verified"))
    assert prove(CASES["K1-reordered"], Region(0.0, 0.05, 0.0, 2.5)).refuted  # the claim is false
    report = check_certificate(forged)
    assert not report.ok and "is not y2 of controller 'K1'" in report.message, str(report)
    assert not check_certificate(forged, conditions=CASES["K1-reordered"]).ok
    # without the comparison the forgery would pass: the test is about the rebuild
    monkeypatch.setattr(checker, "_rebuild_check", lambda *a: (None, ""))
    assert check_certificate(forged).ok


def test_forged_refutation_is_caught():
    cert = scenario_certificate(Region(0.0, 0.05, 0.0, 2.5), "Refuted")
    forged = copy.deepcopy(cert)
    forged["expression"] = sp.srepr(sp.sympify(forged["expression"]) - 100)  # negative everywhere
    forged["region"]["omega"][1] = 1.5  # a true region
    x = forged["witness"]["coordinates"]
    forged["witness"]["coordinates"] = x[:3] + [v * 1.4 / math.sqrt(sum(w * w for w in x[3:])) for v in x[3:]]
    report = check_certificate(forged)
    assert not report.ok and "is not y2" in report.message, str(report)


@pytest.mark.parametrize("edit", ["gain", "inertia", "uncertainty", "barrier", "controller", "missing", "empty", "no controller"])
def test_edited_scenario_record_is_caught(edit):
    cert = scenario_certificate(Region(0.0, 0.05, 0.0, 1.5), "Verified")
    sc = cert["scenario"]
    if edit == "gain":
        sc["controllers"][0] = {"name": "K1", "kp": [2.0, 2.0, 1.5], "kd": [0.025, 0.025, 0.029]}  # K1 reordered, kd3 edited
    elif edit == "inertia":
        sc["system"]["J"][2] = 0.0021
    elif edit == "uncertainty":
        sc["system"]["uncertainty"] = {"kind": "ball", "radius": 0.3}
    elif edit == "barrier":
        sc["barrier"]["lambda1"] = 21.0
    elif edit == "controller":
        sc["controller"] = "K2"
    elif edit == "missing":
        del cert["scenario"]
    elif edit == "empty":
        cert["scenario"] = {}
    else:
        del sc["controller"]
    report = check_certificate(cert)
    assert not report.ok, (edit, str(report))
    expected = {"missing": "records no scenario", "empty": "records no scenario", "no controller": "names no controller"}.get(edit, "is not y2")
    assert expected in report.message, (edit, report.message)


def test_unedited_gain_written_out_still_checks():
    """The record is compared by what it defines, not by its text: K1 written with explicit
    gains instead of the preset is the same controller."""
    cert = scenario_certificate(Region(0.0, 0.05, 0.0, 1.5), "Verified")
    cert["scenario"]["controllers"][0] = {"name": "K1", "kp": [2.0, 2.0, 1.5], "kd": [0.025, 0.025, 0.028]}
    report = check_certificate(cert)
    assert report.ok, str(report)


def test_cli_rejects_a_forged_certificate(tmp_path):
    from typer.testing import CliRunner

    from gebc.cli import app

    runner = CliRunner()
    ok = runner.invoke(app, ["verify", REORDERED, "--theta", "0", "0.05", "--omega", "0", "1.5", "--controller", "K1", "--certificate", str(tmp_path / "c.json")])
    assert ok.exit_code == 0, ok.output
    data = json.loads((tmp_path / "c.json").read_text())
    (tmp_path / "forged.json").write_text(json.dumps(_forge_easier(data)))
    r = runner.invoke(app, ["check-certificate", str(tmp_path / "forged.json")])
    assert r.exit_code == 1 and "REJECTED" in r.output and "is not y2" in r.output, r.output
    r = runner.invoke(app, ["check-certificate", str(tmp_path / "c.json")])
    assert r.exit_code == 0 and "rebuilt from controller 'K1'" in r.output, r.output


def test_checking_runs_none_of_the_provers_arithmetic(monkeypatch):
    """The rebuild uses the model code only: with gebc's interval arithmetic, gradients,
    evaluator and prover made to fail, a certificate still checks (and a forgery still fails)."""
    import gebc.evaluators
    import gebc.gradients
    import gebc.intervals
    import gebc.prover

    cert = scenario_certificate(Region(0.0, 0.05, 0.0, 1.5), "Verified")

    def forbidden(*args, **kwargs):
        raise AssertionError("the checker ran gebc's own arithmetic")

    for module, names in ((gebc.intervals, ("add", "sub", "mul", "div", "sin", "cos", "sqrt")), (gebc.gradients, ("add", "mul")),
                          (gebc.prover, ("prove", "compile_condition")), (gebc.prover.QuadraticCondition, ("try_compile",)),
                          (gebc.evaluators, ("kernel_run",)), (gebc.prover, ("quadratic_programs",))):
        for name in names:
            if hasattr(module, name):
                monkeypatch.setattr(module, name, forbidden)
    monkeypatch.setattr(gebc.evaluators.Program, "__init__", forbidden)
    assert check_certificate(cert).ok
    assert not check_certificate(_forge_easier(cert)).ok


def test_registered_rebuilder_for_other_conditions(monkeypatch):
    """A condition beyond B..y2 is checked only through a registered rebuilder."""
    import gebc.certificate as checker

    cert = scenario_certificate(Region(0.0, 0.05, 0.0, 1.5), "Verified")
    scaled = copy.deepcopy(cert)  # 2 y2 >= 0, with M, g, c0 and every mu doubled: a valid certificate
    scaled["condition"] = "scaled-y2"
    scaled["expression"] = sp.srepr(2 * sp.sympify(cert["expression"]))
    q = scaled["quadratic"]
    q["M"], q["g"], q["c0"] = ([sp.srepr(2 * sp.sympify(e)) for e in q["M"]], [sp.srepr(2 * sp.sympify(e)) for e in q["g"]], sp.srepr(2 * sp.sympify(q["c0"])))
    scaled["leaves"]["mu"] = [2 * m for m in scaled["leaves"]["mu"]]
    assert "cannot rebuild" in check_certificate(scaled).message
    monkeypatch.setitem(checker.CONDITION_REBUILDERS, "scaled-", lambda c, d: 2 * checker.chart_expression(c, "y2", d["mode"]))
    assert check_certificate(scaled).ok
    monkeypatch.setitem(checker.CONDITION_REBUILDERS, "scaled-", lambda c, d: 3 * checker.chart_expression(c, "y2", d["mode"]))
    assert "is not scaled-y2" in check_certificate(scaled).message
