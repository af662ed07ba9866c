"""Bad input is rejected at construction with an error naming the field."""

import math

import numpy as np
import pytest

from gebc.controllers import EulerPD, GeometricPD, paper_controller
from gebc.errors import InputError
from gebc.model import AttitudeSystem, Barrier, Uncertainty
from gebc.prover import Region
from helpers import PAPER_J


@pytest.mark.parametrize(
    "J, message",
    [
        (((1, 0, 0), (0, -1, 0), (0, 0, 1)), "positive definite"),
        (((1, 2, 0), (2, 1, 0), (0, 0, 1)), "positive definite"),
        (((1, 0.1, 0), (0, 1, 0), (0, 0, 1)), "symmetric"),
        ((1, 2), "3x3"),
        ((1, float("nan"), 1), "finite"),
    ],
)
def test_bad_inertia(J, message):
    with pytest.raises(InputError, match=message) as err:
        AttitudeSystem(J)
    assert err.value.field.startswith("system.J")


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(D=0.0, lambda1=20, lambda2=12), "barrier.D"),
        (dict(D=2.0, lambda1=20, lambda2=12), "barrier.D"),
        (dict(D=0.2, lambda1=20, lambda2=8), "barrier.lambda2"),  # 64 < 80: complex roots
        (dict(D=0.2, lambda1=-1, lambda2=12), "barrier.lambda1"),
        (dict(D=float("inf"), lambda1=20, lambda2=12), "barrier.D"),
        (dict(D=0.2, lambda1=20, lambda2=12, cap_mu1="biggest"), "barrier.cap_mu1"),
    ],
)
def test_bad_barrier(kwargs, field):
    with pytest.raises(InputError) as err:
        Barrier(**kwargs)
    assert err.value.field == field


def test_barrier_roots_and_cap():
    b = Barrier(D=0.234, lambda1=20, lambda2=12)
    assert (b.mu1, b.mu2) == (10.0, 2.0)
    assert Barrier(D=0.234, lambda1=20, lambda2=12, cap_mu1="smaller").mu1 == 2.0
    paper = Barrier(D=0.234, lambda1=20, lambda2=12, cap_mu1="paper")
    assert paper.mu1 == 1.0
    theta = 0.3
    assert paper.cap(theta) == pytest.approx((0.234 - 1 + math.cos(theta)) / math.sin(theta))
    assert b.theta_safe == pytest.approx(math.acos(1 - 0.234))


@pytest.mark.parametrize(
    "args, field",
    [
        ((0.0, math.pi, 0, 1), "region.theta"),
        ((-0.1, 0.3, 0, 1), "region.theta"),
        ((0.3, 0.2, 0, 1), "region.theta"),
        ((0.0, 0.3, -1, 1), "region.omega"),
        ((0.0, 0.3, 2, 1), "region.omega"),
        ((0.0, float("nan"), 0, 1), "region.theta[1]"),
    ],
)
def test_bad_region(args, field):
    with pytest.raises(InputError) as err:
        Region(*args)
    assert err.value.field == field


def test_bad_gains_and_uncertainty():
    with pytest.raises(InputError, match="kp"):
        EulerPD(kp=(1, float("nan"), 1), kd=(1, 1, 1))
    with pytest.raises(InputError, match="preset"):
        paper_controller("K3")
    with pytest.raises(InputError, match="J"):
        GeometricPD(kR=1, kW=1)
    with pytest.raises(InputError, match="uncertainty"):
        Uncertainty.box((0.1, -0.2, 0.1))
    with pytest.raises(InputError, match="output"):
        EulerPD(kp=1, kd=1, output="force")


def test_controllers_numeric_matches_definition():
    from gebc import so3

    rng = np.random.default_rng(0)
    R = so3.exp_vector(rng.normal(size=(5, 3)) * 0.3)
    W = rng.normal(size=(5, 3))
    k1 = paper_controller("K1")  # printed: kd = (2, 2, 1.5), kp = (0.025, 0.025, 0.028)
    angles = so3.euler_zyx(R)
    expected = np.array([2.0, 2.0, 1.5]) * (-np.array([0.025, 0.025, 0.028]) * angles - W)
    assert np.allclose(k1(R, W), expected)
    k1r = paper_controller("K1", reading="reordered")
    expected_r = np.array([0.025, 0.025, 0.028]) * (-np.array([2.0, 2.0, 1.5]) * angles - W)
    assert np.allclose(k1r(R, W), expected_r)
    J = np.diag(PAPER_J)
    g = GeometricPD(kR=0.5, kW=0.1, J=J)
    eR = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    assert np.allclose(g(R, W), -0.5 * eR - 0.1 * W + np.cross(W, W @ J.T))
