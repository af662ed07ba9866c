"""Prover soundness: Verified regions survive dense sampling, false regions are Refuted with
witnesses whose negative value is confirmed by mpmath at high precision."""

import math
import zlib

import mpmath
import numpy as np
import pytest
import sympy as sp

from gebc.conditions import STATE_SYMBOLS, Conditions
from gebc.evaluators import FLOATS, Program
from gebc.envelope import bracket_slice
from gebc.prover import GenericCondition, QuadraticCondition, Region, Status, compile_condition, prove
from helpers import standard_cases, random_unit

CASES = standard_cases()


def sample_states(rng, region: Region, n: int) -> np.ndarray:
    theta = rng.uniform(region.theta_lo, region.theta_hi, n)
    xi = random_unit(rng, n)
    r = rng.uniform(region.omega_lo, region.omega_hi, n)
    r[: n // 10] = region.omega_hi  # the outer sphere, where violations start
    w = random_unit(rng, n) * r[:, None]
    return np.column_stack([theta, xi, w])


def y2_state_values(conditions: Conditions, states: np.ndarray) -> np.ndarray:
    """y2 over state variables (theta, xi, Omega): written independently of the prover's charts."""
    program = Program([conditions.y2], STATE_SYMBOLS)
    with np.errstate(all="ignore"):
        return np.asarray(program.run(FLOATS, [states[:, i] for i in range(7)])[0]) * np.ones(len(states))


def mp_value(conditions: Conditions, theta: float, xi, omega) -> mpmath.mpf:
    """y2 at a state with mpmath at 50 digits (xi renormalized exactly in mpmath)."""
    with mpmath.workdps(50):
        xi = [mpmath.mpf(v) for v in xi]
        n = mpmath.sqrt(sum(v * v for v in xi))
        subs = {STATE_SYMBOLS[0]: mpmath.mpf(theta)}
        subs.update({s: v / n for s, v in zip(STATE_SYMBOLS[1:4], xi)})
        subs.update({s: mpmath.mpf(v) for s, v in zip(STATE_SYMBOLS[4:], omega)})
        f = sp.lambdify(STATE_SYMBOLS, conditions.y2, modules="mpmath")
        return f(*[subs[s] for s in STATE_SYMBOLS])


@pytest.mark.parametrize("name", list(CASES))
def test_verified_regions_survive_dense_sampling(name):
    cond = CASES[name]
    rc = compile_condition(cond)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    verified = refuted = 0
    for _ in range(12):
        a = rng.uniform(0, 0.6)
        b = a + rng.uniform(0.001, 0.08)
        v0 = rng.uniform(0, 1.5)
        region = Region(a, b, v0, v0 + rng.uniform(0.01, 1.5))
        proof = prove(cond, region, compiled=rc, max_boxes=300_000, keep_leaves=False)
        if proof.verified:
            verified += 1
            values = y2_state_values(cond, sample_states(rng, region, 40_000))
            assert values.min() >= -1e-9, f"{name}: Verified {region} but sampling found y2 = {values.min()}"
        elif proof.refuted:
            refuted += 1
            w = proof.witness
            assert w.value[1] < 0
            assert region.theta_lo <= w.theta <= region.theta_hi
            assert region.omega_lo - 1e-12 <= math.hypot(*w.omega) <= region.omega_hi + 1e-12
            assert mp_value(cond, w.theta, w.xi, w.omega) < 0
    assert verified + refuted >= 6, "too many Inconclusive results on easy random regions"


@pytest.mark.parametrize("name", ["K1-reordered", "K2-acceleration", "geometric-nondiagonal"])
def test_known_false_region_is_refuted(name):
    # near theta = 0, y2 = lambda1 D - |Omega|^2 + O(theta) = 4.68 - |Omega|^2 < 0 for |Omega| = 2.5
    cond = CASES[name]
    proof = prove(cond, Region(0.0, 0.05, 0.0, 2.5))
    assert proof.status is Status.REFUTED
    w = proof.witness
    assert w.value[0] <= w.value[1] < 0
    assert mp_value(cond, w.theta, w.xi, w.omega) < 0
    # the witness re-evaluates rigorously from its coordinates
    assert compile_condition(cond).enclose_points(np.array([w.coordinates])).hi[0] < 0


def test_true_region_is_verified_with_a_certificate():
    cond = CASES["K1-reordered"]
    region = Region(0.0, 0.05, 0.0, 1.5)
    proof = prove(cond, region)
    assert proof.verified, str(proof)
    assert len(proof.leaves_lo) > 0 and proof.leaves_lo.shape == proof.leaves_hi.shape
    assert proof.mode == "quadratic" and proof.leaves_mu.shape == (len(proof.leaves_lo),) and np.all(proof.leaves_mu < 0)
    # the leaves tile theta x sphere chart exactly: their volumes add up to the chart's
    volume = np.prod(proof.leaves_hi - proof.leaves_lo, axis=1).sum()
    assert volume == pytest.approx((region.theta_hi - region.theta_lo) * np.pi * 2 * np.pi, rel=1e-12)


def test_compiled_modes():
    assert isinstance(compile_condition(CASES["K1-reordered"]), QuadraticCondition)
    assert isinstance(compile_condition(CASES["geometric-nondiagonal"]), QuadraticCondition)
    assert isinstance(compile_condition(CASES["custom-nonpolynomial"]), GenericCondition)


@pytest.mark.parametrize("name, delta", [("K1-reordered", 1e-3), ("K2-acceleration", 1e-3), ("custom-nonpolynomial", 0.1)])
def test_thin_margins_at_the_envelope_boundary(name, delta):
    """Just below the bracket the region is Verified; just above it is Refuted."""
    cond = CASES[name]
    rc = compile_condition(cond)
    a, b = (0.2, 0.21) if rc.dim == 3 else (0.2, 0.203)  # 6-D charts: a thinner slice, the same question
    v_lo, v_hi, _, witness = bracket_slice(rc, a, b, 5.0, delta, max_boxes=400_000)
    assert v_hi is not None and v_hi - v_lo <= delta
    assert mp_value(cond, witness.theta, witness.xi, witness.omega) < 0
    below = prove(cond, Region(a, b, 0.0, v_lo), compiled=rc, max_boxes=1_000_000, keep_leaves=False)
    above = prove(cond, Region(a, b, 0.0, v_hi + delta), compiled=rc, max_boxes=1_000_000, keep_leaves=False)
    assert below.status is Status.VERIFIED, str(below)
    assert above.status is Status.REFUTED, str(above)
    values = y2_state_values(cond, sample_states(np.random.default_rng(3), Region(a, b, 0.0, v_lo), 100_000))
    assert values.min() >= -1e-9


def sample_box_points(rc, lo, hi, region, rng):
    """Points of each box (and of the shell, in quadratic mode) in evaluation coordinates."""
    m = len(lo)
    x = lo + (hi - lo) * rng.uniform(size=lo.shape)
    if rc.dim == 6:
        return x
    r = rng.uniform(region.omega_lo, region.omega_hi, m)
    return np.column_stack([x, random_unit(rng, m) * r[:, None]])


@pytest.mark.parametrize("name", list(CASES))
def test_box_bounds_enclose_samples_and_mpmath(name):
    """Lower bounds over random small boxes never exceed sampled values; point enclosures contain mpmath values."""
    cond = CASES[name]
    rc = compile_condition(cond)
    rng = np.random.default_rng(7)
    m = 300
    ranges = [(0, 1.2), (0, np.pi), (-np.pi, np.pi), (0, 3), (0, np.pi), (-np.pi, np.pi)][: rc.dim]
    centre = np.column_stack([rng.uniform(a, b, m) for a, b in ranges])
    half = rng.uniform(0, 0.05, (m, rc.dim)) * (rng.uniform(size=(m, 1)) < 0.8)
    lo = np.maximum(centre - half, [a for a, _ in ranges])
    hi = np.maximum(centre + half, lo)
    region = Region(0.0, 1.3, 0.5, 0.5 + rng.uniform(0, 2))
    bounds = rc.bound(lo, hi, region)
    for _ in range(20):
        pts = sample_box_points(rc, lo, hi, region, rng)
        vals = rc.values(pts)
        ok = np.isfinite(vals)
        assert np.all(vals[ok] >= bounds.lower[ok] - 1e-12)
    f = sp.lambdify(rc.point_program.variables, rc.expression, modules="mpmath")
    pts = sample_box_points(rc, lo, hi, region, rng)
    enc = rc.enclose_points(pts)
    with mpmath.workdps(40):
        for i in range(0, m, 10):
            exact = f(*[mpmath.mpf(v) for v in pts[i]])
            assert mpmath.mpf(enc.lo[i]) <= exact <= mpmath.mpf(enc.hi[i])
