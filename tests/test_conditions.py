"""The closed forms of B, Bdot, Bddot against numerical differentiation of the closed-loop flow."""

import numpy as np
import pytest
import sympy as sp

from gebc import so3
from gebc.conditions import STATE_SYMBOLS, Conditions
from gebc.controllers import Controller, GeometricPD, paper_controller
from gebc.evaluators import FLOATS, Program
from gebc.model import AttitudeSystem, Uncertainty
from helpers import NONDIAGONAL_J, PAPER_J, paper_barrier, random_unit, simulate

CONTROLLERS = {
    "K1-torque": lambda J: paper_controller("K1", reading="reordered", output="torque"),
    "K2-acceleration": lambda J: paper_controller("K2", reading="printed", output="acceleration"),
    "geometric": lambda J: GeometricPD(kR=0.02, kW=0.004, J=J),
    "custom-acceleration": lambda J: Controller.from_function(
        lambda R, W: sp.Matrix([-3 * (R[2, 1] - R[1, 2]) - 2 * W[0], -sp.sin(W[1]) - R[0, 2], -W[2] * R[0, 0]]), output="acceleration"
    ),
}


def barrier_along_flow(conditions, d, R0, W0, h):
    """B at t = -2h, -h, 0, h, 2h along the simulated flow."""
    out = []
    for t in (-2 * h, -h, 0.0, h, 2 * h):
        R, _ = simulate(conditions, d, R0, W0, t) if t else (R0, W0)
        theta, _ = so3.log(R)
        out.append(conditions.barrier.D - (1 - np.cos(theta)))
    return out


@pytest.mark.parametrize("J", [PAPER_J, NONDIAGONAL_J], ids=["diagonal", "nondiagonal"])
@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_derivatives_match_flow(J, name):
    rng = np.random.default_rng(hash(name) % 2**32)
    d = rng.uniform(-0.3, 0.3, 3)
    system = AttitudeSystem(J, Uncertainty.vector(d))
    cond = Conditions(system, CONTROLLERS[name](J), paper_barrier())
    program = Program([cond["B"], cond["Bdot"], cond["Bddot"]], STATE_SYMBOLS)
    for _ in range(3):
        theta = rng.uniform(0.1, 0.6)
        xi = random_unit(rng, 1)[0]
        W = rng.normal(size=3) * 0.7
        R0 = so3.exp(theta, xi)
        B, Bdot, Bddot = (float(v) for v in program.run(FLOATS, [theta, *xi, *W]))
        h = 1e-3
        Bmm, Bm, B0, Bp, Bpp = barrier_along_flow(cond, d, R0, W, h)
        assert B == pytest.approx(B0, abs=1e-12)
        # five-point stencils, truncation error O(h^4)
        assert Bdot == pytest.approx((-Bpp + 8 * Bp - 8 * Bm + Bmm) / (12 * h), abs=1e-7 * (1 + abs(Bdot)))
        second = (-Bpp + 16 * Bp - 30 * B0 + 16 * Bm - Bmm) / (12 * h**2)
        assert Bddot == pytest.approx(second, abs=1e-5 * (1 + abs(Bddot)))


def test_box_uncertainty_is_the_worst_case():
    rng = np.random.default_rng(5)
    b = (0.3, 0.2, 0.1)
    ctrl = paper_controller("K1", reading="reordered")
    worst = Conditions(AttitudeSystem(PAPER_J, Uncertainty.box(b)), ctrl, paper_barrier())
    f_worst = Program([worst.y2], STATE_SYMBOLS)
    for _ in range(20):
        theta, xi, W = rng.uniform(0, 0.7), random_unit(rng, 1)[0], rng.normal(size=3)
        y_worst = float(f_worst.run(FLOATS, [theta, *xi, *W])[0])
        corners = [np.array(b) * np.sign(rng.normal(size=3)) for _ in range(8)] + [np.array(b) * np.sign(xi)]
        values = []
        for dvec in corners:
            c = Conditions(AttitudeSystem(PAPER_J, Uncertainty.vector(dvec)), ctrl, paper_barrier())
            values.append(float(Program([c.y2], STATE_SYMBOLS).run(FLOATS, [theta, *xi, *W])[0]))
        assert min(values) >= y_worst - 1e-12
        assert values[-1] == pytest.approx(y_worst, abs=1e-12)  # attained at d = b sign(xi)


def test_y1_y2_factorization():
    cond = Conditions(AttitudeSystem(PAPER_J), paper_controller("K2"), paper_barrier())
    mu1, mu2 = cond.barrier.mu1, cond.barrier.mu2
    assert (mu1, mu2) == (10.0, 2.0)
    p = Program([cond["y1"], cond["y2"], cond["B"], cond["Bdot"], cond["Bddot"]], STATE_SYMBOLS)
    rng = np.random.default_rng(2)
    x = [rng.uniform(0, 0.5), *random_unit(rng, 1)[0], *rng.normal(size=3)]
    y1, y2, B, Bd, Bdd = (float(v) for v in p.run(FLOATS, x))
    assert y1 == pytest.approx(Bd + mu1 * B)
    assert y2 == pytest.approx(Bdd + (mu1 + mu2) * Bd + mu1 * mu2 * B)
