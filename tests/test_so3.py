import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gebc import so3
from helpers import random_unit


@pytest.fixture
def rng():
    return np.random.default_rng(1)


def test_hat_vee_round_trip_and_cross_product(rng):
    v, x = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
    assert np.allclose(so3.vee(so3.hat(v)), v)
    assert np.allclose(np.einsum("nij,nj->ni", so3.hat(v), x), np.cross(v, x))


def test_exp_matches_scipy_rotvec(rng):
    theta = rng.uniform(0, np.pi, 200)
    xi = random_unit(rng, 200)
    R = so3.exp(theta, xi)
    assert np.allclose(R, Rotation.from_rotvec(theta[:, None] * xi).as_matrix(), atol=1e-12)
    assert np.allclose(so3.exp_vector(theta[:, None] * xi), R)
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)


def test_log_exp_round_trip(rng):
    theta = np.concatenate([rng.uniform(0, np.pi - 1e-3, 300), [1e-9, np.pi - 1e-6]])
    xi = random_unit(rng, len(theta))
    t2, xi2 = so3.log(so3.exp(theta, xi))
    assert np.allclose(t2, theta, atol=1e-8)
    regular = theta > 1e-6
    assert np.allclose(xi2[regular], xi[regular], atol=1e-6)
    assert np.allclose(so3.exp(t2, xi2), so3.exp(theta, xi), atol=1e-9)


def test_log_identity():
    theta, xi = so3.log(np.eye(3))
    assert theta == 0.0 and np.allclose(np.linalg.norm(xi), 1.0)


def test_euler_zyx_matches_scipy(rng):
    R = Rotation.random(200, random_state=3)
    yaw_pitch_roll = R.as_euler("ZYX")  # intrinsic z-y'-x'' = extrinsic x, y, z
    ours = so3.euler_zyx(R.as_matrix())
    assert np.allclose(ours[:, 0], yaw_pitch_roll[:, 2])
    assert np.allclose(ours[:, 1], yaw_pitch_roll[:, 1])
    assert np.allclose(ours[:, 2], yaw_pitch_roll[:, 0])
    assert np.allclose(so3.from_euler_zyx(ours), R.as_matrix(), atol=1e-12)


def test_spherical_chart_is_unit(rng):
    u = so3.unit_from_spherical(rng.uniform(0, np.pi, 50), rng.uniform(-np.pi, np.pi, 50))
    assert np.allclose(np.linalg.norm(u, axis=1), 1.0)
