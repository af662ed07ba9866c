"""Tests written to kill the mutants that survived ``benchmarks/mutation.py`` (mutmut 3.8.1).

Each test names the mutant(s) it kills (mutmut's names; ``benchmarks/mutation_report.md`` lists
the run and every survivor). All of them fail on their mutant and pass on the original code.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import sympy

from gebc import gradients
from gebc import intervals as I
from gebc.intervals import Interval

MAX = np.finfo(float).max


# ------------------------------------------------------------------------------------------
# intervals
# ------------------------------------------------------------------------------------------
def test_getitem_keeps_both_ends():
    """x_Interval__getitem__ 3, 4 (the item of one end only, as a point interval)."""
    x = Interval([1.0, 2.0], [3.0, 4.0])
    item = x[1]
    assert (float(item.lo), float(item.hi)) == (2.0, 4.0)
    part = x[:1]
    assert part.lo.tolist() == [1.0] and part.hi.tolist() == [3.0]


def test_interval_operators_defer_to_gradients():
    """x_Interval__add__ 1 (``_defer(o) and False``): Interval + Gradient must give the
    Gradient's reflected sum (value and derivative), not coerce the Gradient to a constant."""
    (g,) = gradients.Gradient.variables(np.array([[1.0]]), np.array([[2.0]]))
    for total in (Interval(10.0) + g, g + Interval(10.0)):
        assert isinstance(total, gradients.Gradient)
        assert total.value.lo[0] <= 11.0 and total.value.hi[0] >= 12.0
        assert total.grad.lo[0, 0] <= 1.0 <= total.grad.hi[0, 0]


def test_atan2_cut_marks_unbounded_boxes():
    """x_atan2_cut 18 (``... & isfinite(y.lo) | isfinite(y.hi)``): a box with an infinite end
    counts as touching the cut even when y.hi is finite (gradients.atan2 relies on it to
    discard the derivative (-y, x) / r^2, inf / inf there)."""
    for y, x in [((1.0, 2.0), (-np.inf, 1.0)), ((1.0, 2.0), (1.0, np.inf)), ((-np.inf, -1.0), (1.0, 2.0)), ((1.0, np.inf), (1.0, 2.0))]:
        assert bool(I.atan2_cut(Interval(*y), Interval(*x))), (y, x)
    assert not bool(I.atan2_cut(Interval(1.0, 2.0), Interval(1.0, 2.0)))


def test_sympy_values_that_are_not_real_numbers_are_refused():
    """x__const_scalar 35 (``is_number or is_real``): a complex number or a real symbol is not
    enclosed; the error names the value instead of failing inside sympy.Rational."""
    for value in (sympy.I, 1 + 2 * sympy.I, sympy.Symbol("x", real=True)):
        with pytest.raises(TypeError, match="cannot enclose sympy value"):
            I.const(value)


def test_extreme_operands_raise_no_floating_point_warnings():
    """x__libm 1, x__pow_nonneg 6, x_add 7, x_div 7 (an ``np.errstate`` entry dropped):
    overflow, inf - inf, inf / inf and libm overflow are handled (rounded outward, or nan where
    documented), silently: under ``-W error`` a RuntimeWarning would abort a proof."""
    big = Interval(MAX / 2, MAX)
    inf = Interval(np.inf)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = I.add(big, big)
        assert s.hi == np.inf and s.lo >= MAX / 2
        I.add(Interval(-np.inf, 0.0), inf)      # -inf + inf: invalid, nan
        I.div(inf, inf)                          # inf / inf
        I.div(Interval(0.0, np.inf), Interval(np.inf))
        p = I.pow_int(Interval(1e200, 1e201), 3)
        assert p.hi == np.inf
        p = I.pow_int(Interval(-1e201, -1e200), 2)
        assert p.hi == np.inf
        e = I.exp(Interval(1000.0, 2000.0))
        assert e.hi == np.inf
        I.sin(Interval(np.inf))
        I.log(Interval(0.0, 1.0))
        I.sub(inf, inf)                          # inf - inf (x_sub 4)


def test_interval_entry_points_that_run_i_left_untested():
    """Mutation run I (intervals, seed 3): mpmath constants (x__const_scalar 70), an integer
    upper end (Interval.__init__ 13), a number plus an interval (__radd__ 4), asin wholly outside
    [-1, 1] (x_asin 36: nan at BOTH ends, or a probe could read a finite upper end as proven)."""
    import mpmath

    tenth = I.const(mpmath.mpf(0.1))  # the mpf of a float is exact: a point
    assert tenth.lo == tenth.hi == 0.1
    with mpmath.workdps(30):  # a third to 100 bits: no float, so one ulp wide around it
        third_exact = mpmath.mpf(1) / 3
        third = I.const(third_exact)
        assert third.lo < third.hi and mpmath.mpf(float(third.lo)) < third_exact < mpmath.mpf(float(third.hi))
    x = Interval(np.array([0.5]), np.array([1]))
    assert x.hi.dtype == np.float64 and x.lo.dtype == np.float64
    y = 1 + Interval(2.0)
    assert isinstance(y, Interval) and y.lo <= 3.0 <= y.hi and y.hi - y.lo < 1e-15
    out = I.asin(Interval(np.array([1.5, -3.0]), np.array([2.0, -2.0])))
    assert np.all(np.isnan(out.lo)) and np.all(np.isnan(out.hi))


# ------------------------------------------------------------------------------------------
# prover
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def generic_condition():
    from helpers import PAPER_J, paper_barrier

    from gebc.conditions import Conditions
    from gebc.controllers import Controller
    from gebc.model import AttitudeSystem
    from gebc.prover import GenericCondition, compile_condition

    law = Controller.from_function(lambda R, W: sympy.Matrix([-2 * sympy.atan2(R[2, 1], R[2, 2]) - 3 * sympy.sin(W[0]), -3 * W[1], -3 * W[2]]),
                                   output="acceleration", name="custom")
    cond = compile_condition(Conditions(AttitudeSystem(PAPER_J), law, paper_barrier()))
    assert isinstance(cond, GenericCondition)
    return cond


@pytest.mark.parametrize("omega_hi", [1.5, 0.0])
def test_generic_initial_boxes_tile_the_whole_chart(generic_condition, omega_hi):
    """x_GenericCondition_initial_boxes 15 (a polar upper end taken from the azimuth) and 7 (the
    direction of Omega at |Omega| = 0 starting at polar 1): the first boxes must tile the chart
    the certificate checker requires, [a, b] x [0, pi] x [-pi, pi] x [va, vb] x [0, pi] x [-pi, pi]
    (pi rounded up), at |Omega| = 0 too (the mutation run found the Omega direction ending at
    float(pi) there: a gap for the checker, now closed)."""
    from gebc.certificate import PI_UP, check_cover
    from gebc.prover import Region

    region = Region(0.0, 0.1, 0.0, omega_hi)
    lo, hi = generic_condition.initial_boxes(region)
    w_end = PI_UP
    ok, why = check_cover(lo.tolist(), hi.tolist(), [0.0, 0.0, -PI_UP, 0.0, 0.0, -w_end], [0.1, PI_UP, PI_UP, omega_hi, w_end, w_end])
    assert ok, why


def test_proof_text_names_the_witness_and_why_inconclusive():
    """x_Proof__str__ 9 (``'XX, XX'.join``) and 16 (``text -= message``, a TypeError)."""
    from gebc.prover import Proof, Region, Status, Witness

    region = Region(0.0, 0.1, 0.0, 1.0)
    w = Witness(0.05, (1.0, 0.0, 0.0), (0.5, 0.25, 0.0), (0.05, 0.0, 0.0, 0.5, 0.25, 0.0), (-2.0, -1.0))
    refuted = str(Proof(Status.REFUTED, "y2", region, "counterexample", "quadratic", ("theta",), w))
    assert "xi = [1, 0, 0]" in refuted and "Omega = [0.5, 0.25, 0]" in refuted and "y2 in [-2, -1] < 0" in refuted
    inconclusive = str(Proof(Status.INCONCLUSIVE, "y2", region, "box budget of 10 exhausted", "quadratic", ("theta",)))
    assert inconclusive.endswith("\n  box budget of 10 exhausted")


# ------------------------------------------------------------------------------------------
# model
# ------------------------------------------------------------------------------------------
def test_uncertainty_kinds_and_closed_form_worst_cases():
    """x_Uncertainty_box 8 (``cls("XXboxXX", ...)``: a box read as a fixed vector, whose worst
    case -s xi.d is not the minimum over the box). Every kind's closed form is compared with the
    minimum over the set's extreme points."""
    from itertools import product

    from gebc.model import Uncertainty

    s, xi = sympy.Rational(1, 2), sympy.Matrix([-0.6, 0.0, 0.8])
    box = Uncertainty.box((0.1, 0.2, 0.3))
    assert (box.kind, box.values) == ("box", (0.1, 0.2, 0.3))
    assert Uncertainty.box(0.5).values == (0.5, 0.5, 0.5)
    vertices = [np.array(signs) * np.array(box.values) for signs in product((-1.0, 1.0), repeat=3)]
    brute = min(-0.5 * float(np.dot(np.array(xi, dtype=float).ravel(), d)) for d in vertices)
    assert float(box.worst_case(s, xi)) == pytest.approx(brute, rel=1e-12)
    assert float(Uncertainty.ball(0.2).worst_case(s, xi)) == pytest.approx(-0.1, rel=1e-12)
    assert float(Uncertainty.vector((1.0, 2.0, 3.0)).worst_case(s, xi)) == pytest.approx(-0.5 * (-0.6 + 2.4), rel=1e-12)
    assert Uncertainty.none().worst_case(s, xi) == 0
    assert (Uncertainty.none().kind, Uncertainty.none().values) == ("none", ())


def test_min_dot_of_every_kind_against_sampled_disturbances():
    """xǁUncertaintyǁmin_dot 4 (``sp.Integer(None)`` for no uncertainty) and 26 (the ball's
    radius read from ``values[1]``; run F, seed 1 at 63367b0): min over the set of g.d in closed
    form against the minimum over sampled members (and the extreme member) of the set."""
    from gebc.model import Uncertainty

    rng = np.random.default_rng(3)
    g = sympy.Matrix([0.3, -1.2, 0.5])
    gf = np.array(g, dtype=float).ravel()
    assert Uncertainty.none().min_dot(g) == 0
    ball = Uncertainty.ball(0.25)
    d = rng.normal(size=(20000, 3))
    d = 0.25 * d / np.linalg.norm(d, axis=1)[:, None]
    assert float(ball.min_dot(g)) == pytest.approx(-0.25 * np.linalg.norm(gf), rel=1e-12)
    assert float(ball.min_dot(g)) <= (d @ gf).min() <= float(ball.min_dot(g)) + 1e-3
    box = Uncertainty.box((0.1, 0.2, 0.3))
    corners = np.array(box.values) * rng.choice([-1.0, 1.0], size=(64, 3))
    assert float(box.min_dot(g)) == pytest.approx(min((corners @ gf).min(), -np.dot(np.abs(gf), box.values)), rel=1e-12)
    assert float(Uncertainty.vector((1.0, 2.0, 3.0)).min_dot(g)) == pytest.approx(float(np.dot(gf, [1.0, 2.0, 3.0])), rel=1e-12)
    assert [u.describe() for u in (Uncertainty.none(), ball)] == ["none", "ball |d| <= 0.25 rad/s^2"]  # xǁUncertaintyǁdescribe 5


def test_gain_and_barrier_checks_name_the_key_and_the_fix():
    """x_check_gains 18 (lambda2 <= 0 accepted: s^2 - 3 s + 1 has real, POSITIVE roots, an
    unstable GEBC), xǁBarrierǁ__post_init__ 19 (the hint of a D outside (0, 2) dropped) and
    xǁBarrierǁcap 19 (the cap at theta = 0 None instead of unbounded); run F at 63367b0."""
    from gebc.errors import InputError
    from gebc.model import Barrier, check_gains

    for l2 in (-3.0, 0.0):
        with pytest.raises(InputError) as err:
            check_gains(1.0, l2, "larger")
        assert err.value.field == "barrier.lambda2"
    with pytest.raises(InputError) as err:
        Barrier(D=2.5, lambda1=1.0, lambda2=3.0)
    assert err.value.field == "barrier.D" and "1 - cos(theta_safe)" in err.value.fix
    barrier = Barrier(D=0.234, lambda1=1.0, lambda2=3.0)
    caps = barrier.cap(np.array([0.0, 0.3]))
    assert caps.dtype == float and caps[0] == np.inf and 0 < caps[1] < np.inf
    assert float(barrier.cap(0.0)) == np.inf


# --- certificate.py: the checker's own arithmetic (mutation run at b164868, seed 1) -------------
@pytest.mark.parametrize("margin, passes", [(1e-3, True), (-1e-3, False)])
def test_checker_dual_bound_is_the_exact_trust_region_formula(margin, passes):
    """x__quadratic_test 58 (a sign flipped in g^T adj(N) g) and 65 (``+ q / (4 det)``): the
    checker's bound ``mu Vb^2 + c0 - g^T (M - mu I)^-1 g / 4`` against numpy's, on a leaf whose
    margin is +-1e-3 around it (the fast tests only ever met certificates far from their edge)."""
    from flint import arb

    from gebc.certificate import _quadratic_test

    M = np.array([[2.0, 0.7, -0.9], [0.7, 1.5, 0.4], [-0.9, 0.4, 3.0]])
    g = np.array([1.3, -0.8, 2.1])
    mu, vb2 = -0.75, 0.64
    F = mu * vb2 - g @ np.linalg.solve(M - mu * np.eye(3), g) / 4  # without c0
    c0 = -F + margin
    consts = [M[0, 0], M[0, 1], M[0, 2], M[1, 1], M[1, 2], M[2, 2], *g, c0]

    def coef(values):  # constants, written so that forward-mode duals flow through
        return [values[0] * 0 + arb(float(c)) for c in consts]

    test = _quadratic_test(coef, mu, arb(vb2))
    why, _ = test([0.1, 0.2, 0.3], [0.1, 0.2, 0.3])
    assert (why is None) is passes, why


def test_affine_identity_checks_c0_and_the_gradient_norm():
    """x__affine_identity 5 (``sp.diff(expression, None)``): the affine mode's identity check on
    its own -- right decomposition accepted, an edited c0 or g2, or a quadratic term, refused."""
    import sympy as sp

    from gebc.certificate import _affine_identity

    t = sp.Symbol("theta", real=True)
    w = sp.symbols("w1:4", real=True)
    g = [sp.sin(t), 2 * sp.cos(t), sp.Rational(1, 3)]
    c0 = 1 - sp.cos(t)
    expr = sum(gi * wi for gi, wi in zip(g, w)) + c0
    g2 = sum(gi**2 for gi in g)
    assert _affine_identity(expr, w, c0, g2) is None
    assert "c0" in _affine_identity(expr, w, c0 + sp.Rational(1, 100), g2)
    assert "g2" in _affine_identity(expr, w, c0, g2 + sp.Rational(1, 100))
    assert "not affine" in _affine_identity(expr + w[0] * w[1], w, c0, g2)


# --- prover.py, run E (seed 2): the local search and the shell's probes ---------------------------
def test_local_search_returns_the_best_proven_witness(generic_condition):
    """x__local_search 57 and 67 (``enc.hi[1]`` / ``enc.lo[1]`` of a one-point enclosure) and
    x_prove 236 (the search called without its condition): several starts near a violation of
    the generic (non-quadratic) condition; the best one comes back with its own enclosure."""
    from gebc.prover import Region, _local_search

    region = Region(0.0, 0.05, 0.0, 6.0)  # false far out: the custom law lets |Omega| = 6 violate y2
    rng = np.random.default_rng(11)
    starts = np.column_stack([rng.uniform(0, 0.05, 6), rng.uniform(0, math.pi, 6), rng.uniform(-math.pi, math.pi, 6),
                              np.full(6, 5.5), rng.uniform(0, math.pi, 6), rng.uniform(-math.pi, math.pi, 6)])
    assert np.sum(generic_condition.values(starts) < 0) >= 2  # more than one start succeeds
    w = _local_search(generic_condition, starts, region)
    assert w is not None and w.value[0] <= w.value[1] < 0
    enc = generic_condition.enclose_points(np.array([w.coordinates]))
    assert (enc.lo[0], enc.hi[0]) == w.value
    values = generic_condition.values(starts)
    assert w.value[1] <= values.min() + 1e-9  # at least as bad as the best start


def test_generic_prove_refutes_through_its_local_search(generic_condition):
    from gebc.prover import Region, prove

    # |Omega| <= 3: the first batch's probes all hold, so the search over its most suspicious
    # probes (run when the budget ends) is what refutes it
    proof = prove(generic_condition.conditions, Region(0.0, 0.05, 0.0, 3.0), 1e-3, compiled=generic_condition, max_boxes=1024)
    assert proof.refuted and proof.message == "counterexample found by local search"
    assert proof.witness.value[1] < 0 and proof.witness.omega_norm <= 3.0


def test_quadratic_probes_stay_inside_the_shell():
    """Refuted witnesses of shell regions lie in the shell (x_QuadraticCondition_bound 127, the
    push back into the shell after the probe's 1e-13 shrink, is NOT reached here: it needs a
    minimiser inside |Omega| < omega_lo, which these conditions do not have; see
    benchmarks/mutation_report.md)."""
    from helpers import PAPER_J, paper_barrier

    from gebc.conditions import Conditions
    from gebc.controllers import paper_controller
    from gebc.model import AttitudeSystem
    from gebc.prover import Region, prove

    cond = Conditions(AttitudeSystem(PAPER_J), paper_controller("K1", reading="reordered"), paper_barrier())
    for va in (2.0, 2.2, 3.0):
        proof = prove(cond, Region(0.0, 0.05, va, va + 0.5), 1e-6, max_boxes=20_000)
        assert proof.refuted
        assert proof.witness.omega_norm >= va * (1 - 1e-15), (va, proof.witness.omega_norm)


def test_region_errors_name_the_bound():
    """x_Region__post_init__ 17 (the field of a NaN |Omega| bound)."""
    from gebc.errors import InputError
    from gebc.prover import Region

    with pytest.raises(InputError) as err:
        Region(0.0, 0.1, float("nan"), 1.0)
    assert err.value.field == "region.omega[0]"


def test_a_true_generic_region_that_needs_the_local_search_stays_verified(generic_condition, monkeypatch):
    """x__local_search 51 (run J: ``hi < 0 and ...`` as ``or``): the local search that ends a
    generic proof (here after 9 batches) took any descended point as a counterexample. A Refuted
    without a negative enclosure is now an internal error, never an answer."""
    import gebc.prover as prover_module
    from gebc.prover import Region, Status, Witness, prove

    cond, rc = generic_condition.conditions, generic_condition
    region = Region(0.2, 0.203, 0.0, 1.0)
    proof = prove(cond, region, 0.05, compiled=rc, max_boxes=100_000)  # leaves kept (x_prove 157: a generic leaf has no multiplier)
    assert proof.status is Status.VERIFIED and proof.statistics.batches > 1
    assert len(proof.leaves_lo) > 0 and proof.leaves_mu is None
    fake = Witness(0.2, (1.0, 0.0, 0.0), (0.0, 0.0, 0.5), (0.2, 0.0, 0.0, 0.5, 0.0, 0.0), (0.1, 0.2))  # y in [0.1, 0.2]: no violation
    monkeypatch.setattr(prover_module, "_local_search", lambda *a, **k: fake)
    with pytest.raises(RuntimeError, match="without a witness whose enclosure is negative"):
        prove(cond, region, 0.05, compiled=rc, keep_leaves=False, max_boxes=100_000)
