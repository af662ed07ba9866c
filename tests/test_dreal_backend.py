"""dReal backend: the clear error without dReal, a well-formed dReal-dialect export, the worker
plumbing (with a stand-in module), and real dReal runs where it is installed."""

import multiprocessing as mp
import re
import sys
import time
import types

import numpy as np
import pytest
import sympy as sp

import gebc.backends.dreal as dreal_backend
from gebc.backends.dreal import _to_dreal, decide_dreal, dreal_available
from gebc.backends.smtlib import export_smt
from gebc.conditions import STATE_SYMBOLS, Conditions
from gebc.controllers import GeometricPD, paper_controller
from gebc.errors import InputError
from gebc.evaluators import FLOATS, Program
from gebc.model import AttitudeSystem, Uncertainty
from gebc.prover import Region, Status, prove
from helpers import PAPER_J, paper_barrier

EULER = Conditions(AttitudeSystem(PAPER_J, Uncertainty.box(0.3)), paper_controller("K1", reading="reordered"), paper_barrier())
GEOMETRIC = Conditions(AttitudeSystem(PAPER_J, Uncertainty.ball(0.2)), GeometricPD(0.005, 0.02, J=PAPER_J), paper_barrier())
FALSE_REGION = Region(0.0, 0.05, 0.0, 2.5)
DREAL_WORDS = {"set-logic", "QF_NRA", "declare-fun", "Real", "assert", "check-sat", "exit", "and", "or", "not", "ite",
               "+", "-", "*", "/", "=", "<", "<=", ">", ">=", "^", "sin", "cos", "tan", "asin", "acos", "atan", "atan2",
               "sinh", "cosh", "tanh", "exp", "log", "sqrt", "abs", "min", "max"}


def mp_y2(w, cond=EULER):
    """The condition at a witness with mpmath at 50 digits (xi renormalised in mpmath)."""
    import mpmath

    with mpmath.workdps(50):
        xi = [mpmath.mpf(v) for v in w.xi]
        n = mpmath.sqrt(sum(v * v for v in xi))
        f = sp.lambdify(STATE_SYMBOLS, cond.y2, modules="mpmath")
        return f(mpmath.mpf(w.theta), *[v / n for v in xi], *[mpmath.mpf(v) for v in w.omega])


def test_missing_dreal_is_a_clear_input_error(monkeypatch):
    monkeypatch.setattr(dreal_backend, "dreal_available", lambda: False)
    with pytest.raises(InputError) as info:
        decide_dreal(EULER, FALSE_REGION)
    assert info.value.field == "backend"
    assert "not installed" in str(info.value) and "pip install dreal" in str(info.value) and "IBEX" in str(info.value)


@pytest.mark.parametrize("cond", [EULER, GEOMETRIC], ids=["euler", "geometric"])
def test_dreal_dialect_is_well_formed(cond):
    text = export_smt(cond, Region(0.1, 0.2, 0.5, 2.5), dialect="dreal")
    code = "\n".join(line for line in text.splitlines() if not line.startswith(";"))
    depth = 0
    for ch in code:
        depth += {"(": 1, ")": -1}.get(ch, 0)
        assert depth >= 0
    assert depth == 0
    commands = re.findall(r"^\(([^\s()]+)", code, flags=re.M)
    assert set(commands) <= {"set-logic", "declare-fun", "assert", "check-sat", "exit"}  # dReal's grammar: no declare-const
    declared = set(re.findall(r"\(declare-fun (\S+) \(\) Real\)", code))
    assert declared == {s.name for s in STATE_SYMBOLS}
    tokens = set(re.findall(r"[^\s()]+", code))
    symbols = {t for t in tokens if not re.fullmatch(r"\d+(\.\d+)?", t)}
    assert symbols - DREAL_WORDS == declared, "undeclared symbol or unknown function in the dReal script"
    for t in tokens:
        if re.fullmatch(r"\d+", t):
            assert int(t) < 2**31  # dReal's scanner reads bare integers with atoi


def test_converter_builds_the_same_function():
    """_to_dreal over a stand-in namespace (SymPy's own functions) reproduces the condition."""
    fake = types.SimpleNamespace(sqrt=sp.sqrt, sin=sp.sin, cos=sp.cos, asin=sp.asin, atan2=sp.atan2, acos=sp.acos, atan=sp.atan)
    env = {s.name: sp.Symbol(s.name + "_d", real=True) for s in STATE_SYMBOLS}
    rebuilt = _to_dreal(EULER.y2, env, fake)
    f = sp.lambdify([env[s.name] for s in STATE_SYMBOLS], rebuilt)
    ref = Program([EULER.y2], STATE_SYMBOLS)
    rng = np.random.default_rng(4)
    for _ in range(10):
        xi = rng.normal(size=3)
        x = [rng.uniform(0, 1), *(xi / np.linalg.norm(xi)), *rng.normal(size=3)]
        assert float(f(*x)) == pytest.approx(float(ref.run(FLOATS, x)[0]), rel=1e-12, abs=1e-12)


# the worker plumbing, with a stand-in `dreal` module inherited by the forked worker ----------
class _Interval:
    def __init__(self, lo, hi):
        self._lo, self._hi = lo, hi

    def lb(self):
        return self._lo

    def ub(self):
        return self._hi


class _Box:
    def __init__(self, d):
        self.d = d

    def __getitem__(self, var):
        return _Interval(*self.d[str(var)])


def _fake_dreal(answer):
    m = types.ModuleType("dreal")
    m.Variable = lambda name: sp.Symbol(name, real=True)
    for name in ("sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh", "exp", "log", "sqrt"):
        setattr(m, name, getattr(sp, name))
    m.And = lambda *parts: parts

    def check(formula, delta):
        assert len(formula) > 10 and delta > 0
        if answer == "hang":
            time.sleep(60)
        if answer == "crash":
            raise RuntimeError("IBEX exploded")
        return None if answer is None else _Box(answer)

    m.CheckSatisfiability = check
    return m


def _point_box(theta, xi, omega, half=1e-6):
    values = {"theta": theta, "xi1": xi[0], "xi2": xi[1], "xi3": xi[2], "w1": omega[0], "w2": omega[1], "w3": omega[2]}
    return {k: (v - half, v + half) for k, v in values.items()}


needs_fork = pytest.mark.skipif("fork" not in mp.get_all_start_methods(), reason="the stand-in module reaches the worker only through fork")


@needs_fork
def test_worker_plumbing_with_a_stand_in(monkeypatch):
    monkeypatch.setattr(dreal_backend, "dreal_available", lambda: True)
    witness = prove(EULER, FALSE_REGION).witness
    true_region = Region(0.0, 0.05, 0.0, 1.0)
    assert prove(EULER, true_region).status is Status.VERIFIED
    cases = [
        (None, FALSE_REGION, Status.VERIFIED, "unsat"),
        (_point_box(witness.theta, witness.xi, witness.omega), FALSE_REGION, Status.REFUTED, "midpoint is a proven counterexample"),
        # a delta-sat box around a safe state (Omega = 0) of a false region: the local search from
        # the box finds a real, proven counterexample inside the region
        (_point_box(0.01, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0)), FALSE_REGION, Status.REFUTED, "local search"),
        # a delta-sat box on a true region (dReal may say delta-sat there): never Refuted
        (_point_box(0.01, (0.0, 0.0, 1.0), (0.0, 0.0, 0.9)), true_region, Status.INCONCLUSIVE, "delta-sat box without a proven witness"),
        ("crash", FALSE_REGION, Status.INCONCLUSIVE, "IBEX exploded"),
    ]
    for answer, region, status, words in cases:
        monkeypatch.setitem(sys.modules, "dreal", _fake_dreal(answer))
        res = decide_dreal(EULER, region, timeout=30.0)
        assert res.status is status and words in res.message, str(res)
        if status is Status.REFUTED:
            w = res.witness
            assert w.value[0] <= w.value[1] < 0
            assert region.theta_lo <= w.theta <= region.theta_hi and region.omega_lo <= w.omega_norm <= region.omega_hi
            assert mp_y2(w) < 0
    monkeypatch.setitem(sys.modules, "dreal", _fake_dreal(_point_box(witness.theta, witness.xi, witness.omega)))
    assert decide_dreal(EULER, FALSE_REGION, timeout=30.0).witness.theta == pytest.approx(witness.theta)


@needs_fork
def test_hard_timeout_terminates_the_worker(monkeypatch):
    monkeypatch.setattr(dreal_backend, "dreal_available", lambda: True)
    monkeypatch.setitem(sys.modules, "dreal", _fake_dreal("hang"))
    start = time.perf_counter()
    res = decide_dreal(GEOMETRIC, FALSE_REGION, timeout=1.0)
    assert res.status is Status.INCONCLUSIVE and "timed out" in res.message
    assert time.perf_counter() - start < 10.0
    assert not [p for p in mp.active_children() if p.is_alive()]


# real dReal, where installed ---------------------------------------------------------------
@pytest.fixture
def real_dreal():
    pytest.importorskip("dreal", reason="dReal needs the system IBEX library; not installable from PyPI here")
    if not dreal_available():
        pytest.skip("dreal imports but is unusable")


def test_real_dreal_refutes_a_false_region(real_dreal):
    res = decide_dreal(EULER, FALSE_REGION, timeout=60.0)
    assert res.status is Status.REFUTED, str(res)  # with the local search from its box
    w = res.witness
    assert w.value[1] < 0 and mp_y2(w) < 0
    assert FALSE_REGION.theta_lo <= w.theta <= FALSE_REGION.theta_hi and w.omega_norm <= FALSE_REGION.omega_hi


def test_real_dreal_never_refutes_a_true_region(real_dreal):
    region = Region(0.0, 0.05, 0.0, 1.0)
    assert prove(EULER, region).status is Status.VERIFIED
    res = decide_dreal(EULER, region, delta=1e-3, timeout=60.0)
    assert res.status in (Status.VERIFIED, Status.INCONCLUSIVE), str(res)
