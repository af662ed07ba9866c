"""SMT-LIB export: solvers parse it, constants are exact, the set encloses the region, and the
exported formula computes the same condition as gebc's own evaluator."""

import math
import re
from fractions import Fraction

import cvc5
import mpmath
import numpy as np
import pytest
import sympy as sp
import z3

from gebc.backends.smtlib import GebcSMTLibPrinter, export_smt, smt_query, trig_bounds, write_smt
from gebc.conditions import STATE_SYMBOLS, Conditions
from gebc.controllers import Controller, GeometricPD, paper_controller
from gebc.errors import InputError
from gebc.evaluators import FLOATS, Program
from gebc.model import AttitudeSystem, Barrier, Uncertainty
from gebc.prover import Region
from helpers import NONDIAGONAL_J, PAPER_J, paper_barrier, random_unit


def polynomial_controller() -> Controller:
    return Controller.from_function(
        lambda R, W: sp.Matrix([-2 * (R[2, 1] - R[1, 2]) - 3 * W[0] + R[0, 1] * W[1],
                                -2 * R[0, 2] - 3 * W[1] + W[0] * W[2],
                                -R[1, 0] - 3 * W[2] * R[2, 2]]),
        output="acceleration", name="poly")


STANDARD = {
    "geometric-box": (Conditions(AttitudeSystem(PAPER_J, Uncertainty.box(0.3)), GeometricPD(0.005, 0.02, J=PAPER_J), paper_barrier()), "y2"),
    "geometric-ball-nondiagonal": (Conditions(AttitudeSystem(NONDIAGONAL_J, Uncertainty.ball(0.2)), GeometricPD(0.005, 0.02, J=NONDIAGONAL_J), paper_barrier()), "y2"),
    "poly-none": (Conditions(AttitudeSystem(PAPER_J), polynomial_controller(), paper_barrier()), "y2"),
    "poly-box": (Conditions(AttitudeSystem(PAPER_J, Uncertainty.box((0.3, 0.2, 0.1))), polynomial_controller(), paper_barrier()), "y2"),
    # lambda2^2 - 4 lambda1 = 20 is not a square: mu1 = 5 + sqrt(5) needs an auxiliary variable
    "geometric-y1-irrational-mu1": (Conditions(AttitudeSystem(PAPER_J), GeometricPD(0.005, 0.02, J=PAPER_J), Barrier(D=0.234, lambda1=20.0, lambda2=10.0)), "y1"),
}
REGIONS = [Region(0.0, 0.05, 0.0, 2.5), Region(0.3, 0.35, 0.5, 1.25), Region(1.5, 1.7, 0.1, 0.2)]
EULER = Conditions(AttitudeSystem(PAPER_J, Uncertainty.box(0.3)), paper_controller("K1", reading="reordered"), paper_barrier())


def code_lines(text: str) -> str:
    return "\n".join(line for line in text.splitlines() if not line.lstrip().startswith(";"))


def cvc5_parse(text: str) -> int:
    """Parse (and execute, except check-sat) every command with cvc5; return the assertion count."""
    tm = cvc5.TermManager()
    solver = cvc5.Solver(tm)
    sm = cvc5.SymbolManager(tm)
    parser = cvc5.InputParser(solver, sm)
    parser.setStringInput(cvc5.InputLanguage.SMT_LIB_2_6, text, "gebc")
    while True:
        cmd = parser.nextCommand()
        if cmd.isNull():
            break
        if cmd.getCommandName() not in ("check-sat", "exit"):
            cmd.invoke(solver, sm)
    return len(solver.getAssertions())


def body_z3(text: str) -> z3.ExprRef:
    """The condition term of the last assertion ``(< body 0)``."""
    last = z3.parse_smt2_string(text)[-1]
    assert last.decl().kind() == z3.Z3_OP_LT and z3.is_rational_value(last.arg(1)) and last.arg(1).as_long() == 0
    return last.arg(0)


def z3_value(term: z3.ExprRef, values: dict) -> Fraction:
    pairs = [(z3.Real(k), z3.RealVal(Fraction(v))) for k, v in values.items()]
    v = z3.simplify(z3.substitute(term, *pairs))
    assert z3.is_rational_value(v), v
    return Fraction(v.numerator_as_long(), v.denominator_as_long())


@pytest.mark.parametrize("name", list(STANDARD))
def test_standard_export_parses_and_is_exact(name):
    cond, which = STANDARD[name]
    for region in REGIONS:
        text = export_smt(cond, region, condition=which)
        code = code_lines(text)
        assert "(set-logic QF_NRA)" in code and "(check-sat)" in code
        assert "pow" not in code and "^" not in code
        assert not re.search(r"\d\.\d|\de-?\d", code), "float literal in the standard dialect"
        n_asserts = code.count("(assert ")
        assert cvc5_parse(text) == n_asserts
        assert len(z3.parse_smt2_string(text)) == n_asserts
        assert code.count("(") == code.count(")")


def test_constants_are_exact_rationals():
    cond, _ = STANDARD["geometric-box"]
    text = export_smt(cond, REGIONS[0])
    # the box bound 0.3 enters as the exact Rational of the binary float
    r = sp.Rational(0.3)
    assert f"(/ {r.p} {r.q})" in text
    # at theta = 0, xi = e1, Omega = 0 (abs aux = |xi_i|): y2 = lambda1 D exactly
    body = body_z3(text)
    at = {"cos_theta": 1, "sin_theta": 0, "xi1": 1, "xi2": 0, "xi3": 0, "w1": 0, "w2": 0, "w3": 0, "abs_aux1": 1, "abs_aux2": 0, "abs_aux3": 0}
    assert z3_value(body, at) == 20 * Fraction(0.234)
    # a negative integer is printed as (- n), a rational as (/ p q)
    p = GebcSMTLibPrinter("smtlib")
    assert p.doprint(sp.Integer(-7)) == "(- 7)"
    assert p.doprint(sp.Rational(-3, 8)) == "(- (/ 3 8))"
    assert p.doprint(sp.Symbol("x") ** 3) == "(* x x x)"
    assert GebcSMTLibPrinter("dreal").doprint(sp.Rational(2**40 + 1, 3)) == f"(/ {2**40 + 1}.0 3)"


@pytest.mark.parametrize("name", list(STANDARD))
def test_exported_formula_matches_float_evaluator(name):
    cond, which = STANDARD[name]
    query = smt_query(cond, REGIONS[1], condition=which)
    body = body_z3(query.text)
    reference = Program([cond[which]], STATE_SYMBOLS)
    aux = {sym.name: sp.lambdify(list(STATE_SYMBOLS[1:]) + [sp.Symbol("cos_theta", real=True), sp.Symbol("sin_theta", real=True)], meaning)
           for sym, meaning in query.auxiliaries.items()}
    rng = np.random.default_rng(11)
    for _ in range(25):
        theta, xi, w = rng.uniform(0, 3.0), random_unit(rng, 1)[0], rng.normal(size=3) * 1.5
        expected = float(reference.run(FLOATS, [theta, *xi, *w])[0])
        c, s = math.cos(theta), math.sin(theta)
        values = {"cos_theta": c, "sin_theta": s, **{f"xi{i + 1}": xi[i] for i in range(3)}, **{f"w{i + 1}": w[i] for i in range(3)}}
        values.update({k: float(f(*xi, *w, c, s)) for k, f in aux.items()})
        got = float(z3_value(body, values))
        assert got == pytest.approx(expected, abs=1e-9 * (1 + abs(expected)))


def test_trig_bounds_enclose_the_arc():
    mpmath.mp.dps = 60
    try:
        for a, b in [(0.0, 0.0), (0.0, 0.05), (0.1, 0.1), (0.3, 0.35), (1.5, 1.7), (2.0, 3.1)]:
            (c_lo, c_hi), (s_lo, s_hi) = trig_bounds(a, b)
            for t in np.linspace(a, b, 9):
                c, s = mpmath.cos(mpmath.mpf(t)), mpmath.sin(mpmath.mpf(t))
                assert mpmath.mpf(c_lo.p) / c_lo.q <= c <= mpmath.mpf(c_hi.p) / c_hi.q
                assert mpmath.mpf(s_lo.p) / s_lo.q <= s <= mpmath.mpf(s_hi.p) / s_hi.q
            assert c_lo < c_hi and s_lo < s_hi or a == b == 0.0  # a point arc still encloses its (irrational) point
            assert float(c_hi - c_lo) <= abs(math.cos(a) - math.cos(b)) + 1e-11
        assert trig_bounds(1.5, 1.7)[1][1] == 1
    finally:
        mpmath.mp.dps = 15


def test_enclosure_admits_the_real_point():
    """The exported set is non-empty at a point arc: z3 finds a model of the region constraints."""
    cond, _ = STANDARD["geometric-box"]
    text = export_smt(cond, Region(0.1, 0.1, 0.5, 2.5))
    region_only = z3.parse_smt2_string(text)[:-1]
    s = z3.SolverFor("QF_NRA")
    s.set("timeout", 20000)
    s.add(region_only)
    assert s.check() == z3.sat


def test_non_polynomial_controller_needs_the_dreal_dialect():
    with pytest.raises(InputError, match="dreal") as info:
        export_smt(EULER, REGIONS[0])
    assert "K1" in str(info.value) and "atan2" in str(info.value)


def test_dreal_dialect_for_euler_pd():
    text = export_smt(EULER, Region(0.1, 0.2, 0.5, 2.5), dialect="dreal")
    code = code_lines(text)
    assert "(atan2 " in code and "(asin " in code and "(sin theta)" in code and "(abs xi1)" in code
    assert "arctan" not in code and "pow" not in code and "declare-const" not in code
    for token in re.findall(r"(?<![\w.])\d+(?![\w.])", code):  # dReal reads bare integers with atoi
        assert int(token) < 2**31


def test_errors_and_write(tmp_path):
    cond, _ = STANDARD["geometric-box"]
    with pytest.raises(InputError, match="dialect"):
        export_smt(cond, REGIONS[0], dialect="cvc5")
    with pytest.raises(InputError, match="condition"):
        export_smt(cond, REGIONS[0], condition="y3")
    path = write_smt(cond, REGIONS[0], tmp_path / "q.smt2", condition="y1")
    assert path.read_text() == export_smt(cond, REGIONS[0], condition="y1")


def test_float_literals_in_a_user_law_are_exact():
    law = Controller.from_function(lambda R, W: sp.Matrix([-0.5 * (R[2, 1] - R[1, 2]) - 3 * W[0], -R[0, 2] - 0.1 * W[1], -W[2]]), output="acceleration")
    cond = Conditions(AttitudeSystem(PAPER_J), law, paper_barrier())
    for dialect in ("smtlib", "dreal"):
        code = code_lines(export_smt(cond, REGIONS[1], dialect=dialect))
        r = sp.Rational(0.1)
        assert f"{r.p}" in code and "0.1" not in code
