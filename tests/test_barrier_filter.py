"""The CBF-QP safety filter with a barrier beyond the paper's cone: a tilt limit held in flight.

The nominal law drives the vehicle toward an attitude tilted 53 deg (outside the 30 deg tilt
set); unfiltered it leaves the set, filtered (the same y2 with the torque free, from the one
definition) it stays inside, under the worst-case disturbance pushing outward.
"""

import math

import numpy as np
import sympy as sp

from gebc import so3
from gebc.barriers import Tilt
from gebc.conditions import Conditions
from gebc.controllers import Controller
from gebc.dynamics import RigidBody, integrate
from gebc.model import AttitudeSystem, Uncertainty
from gebc.safety_filter import AttitudeFilter

J = [[0.000906, 0.00002, 0.0], [0.00002, 0.001242, 0.00001], [0.0, 0.00001, 0.002054]]
# a tilt of acos(3/5) = 53.1 deg about the body x axis, exactly
RD = sp.Matrix([[1, 0, 0], [0, sp.Rational(3, 5), -sp.Rational(4, 5)], [0, sp.Rational(4, 5), sp.Rational(3, 5)]])


def _toward_tilted(R, W):
    E = (RD.T * R - R.T * RD) / 2
    eR = sp.Matrix([E[2, 1], E[0, 2], E[1, 0]])
    Jm = sp.Matrix(J).applyfunc(sp.nsimplify)
    return -sp.Rational(1, 100) * eR - sp.Rational(1, 200) * W + W.cross(Jm * W)


def _fly(filtered: bool, seconds: float = 1.5, dt: float = 1e-3):
    system = AttitudeSystem(J, Uncertainty.ball(0.2))
    barrier = Tilt(math.radians(30), 20.0, 12.0)
    cond = Conditions(system, Controller.from_function(_toward_tilted, output="torque", name="toward-53deg"), barrier)
    filt = AttitudeFilter(cond) if filtered else None
    body = RigidBody(system)
    worst = {"B": np.inf, "steps": 0}

    def field(t, R, W):
        tau = cond.controller(R, W)
        if filt is not None:
            tau = filt(R, W, tau).tau
            # the disturbance of the proof's worst case: -r g/|g| (pushes B down hardest)
        g = filt.constraint.gradient(R, W) if filt is not None else None
        d = np.zeros_like(W) if g is None else -0.2 * g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
        return W, body.angular_acceleration(W, tau, d)

    def on_step(k, t, R, W):
        worst["B"] = min(worst["B"], float(np.min(barrier.value(R))))
        worst["steps"] = k

    R0 = so3.exp(np.array([0.2, 0.35]), np.array([[1.0, 0.0, 0.0], [0.6, 0.8, 0.0]]))
    integrate(field, R0, np.zeros((2, 3)), seconds, dt, on_step)
    return worst


def test_unfiltered_nominal_law_leaves_the_tilt_set():
    assert _fly(False)["B"] < -0.05  # it heads for 53 deg


def test_filter_holds_the_tilt_limit_under_the_worst_disturbance():
    worst = _fly(True)
    assert worst["steps"] == 1500
    assert worst["B"] >= -1e-6, worst  # RKMK4 at 1 ms: the continuous-time guarantee up to integration error


def test_filter_constraint_is_the_proofs_y2_for_the_tilt_barrier():
    system = AttitudeSystem(J, Uncertainty.ball(0.2))
    cond = Conditions(system, Controller.from_function(_toward_tilted, output="torque", name="toward-53deg"), Tilt(math.radians(30), 20.0, 12.0))
    from gebc.conditions import STATE_SYMBOLS

    y2 = sp.lambdify(list(STATE_SYMBOLS), cond["y2"], "numpy")
    rng = np.random.default_rng(5)
    theta = rng.uniform(0.0, 2.5, 50)
    xi = rng.normal(size=(50, 3))
    xi /= np.linalg.norm(xi, axis=1, keepdims=True)
    W = rng.normal(size=(50, 3))
    R = so3.exp(theta, xi)
    a, b = AttitudeFilter(cond).constraint(R, W)
    tau = cond.controller(R, W)
    th, ax = so3.log(R)
    expected = y2(th, *ax.T, *W.T)
    assert np.allclose(a + np.einsum("ij,ij->i", b, tau), expected, rtol=1e-9, atol=1e-9)
