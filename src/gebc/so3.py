"""SO(3) basics, vectorized over leading axes: hat/vee, exponential coordinates, ZYX Euler angles.

Conventions follow MATH.md: ``R = exp(theta hat(xi))`` with theta in [0, pi) and xi a unit
vector; ZYX Euler angles are roll = atan2(R32, R33), pitch = asin(-R31), yaw = atan2(R21, R11)
(1-based indices), i.e. ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def hat(v: ArrayLike) -> Array:
    """Skew-symmetric matrix of ``v`` (shape (..., 3) -> (..., 3, 3)): ``hat(v) @ x == v x x``."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))  # filled in place: the integrator calls this on small batches
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -w, y, -x
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = w, -y, x
    return out


def cross(a: Array, b: Array) -> Array:
    """``a x b`` over the last axis (broadcasting; several times faster than ``np.cross`` on
    small batches, which is what the integrator's inner loop evaluates)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0], out[..., 1], out[..., 2] = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    return out


def vee(m: ArrayLike) -> Array:
    """Inverse of :func:`hat` (uses the skew part of ``m``: (m - m^T)/2)."""
    m = np.asarray(m, dtype=float)
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1
    )


def exp(theta: ArrayLike, xi: ArrayLike) -> Array:
    """Rodrigues' formula ``R = c I + s hat(xi) + (1 - c) xi xi^T`` for unit ``xi``."""
    theta = np.asarray(theta, dtype=float)[..., None, None]
    xi = np.asarray(xi, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    outer = xi[..., :, None] * xi[..., None, :]
    return c * np.eye(3) + s * hat(xi) + (1.0 - c) * outer


def exp_vector(v: ArrayLike) -> Array:
    """Exponential of the rotation vector ``v = theta xi`` (theta = |v|)."""
    v = np.asarray(v, dtype=float)
    theta = np.linalg.norm(v, axis=-1)
    safe = np.where(theta > 0, theta, 1.0)
    xi = np.where((theta > 0)[..., None], v / safe[..., None], np.array([1.0, 0.0, 0.0]))
    return exp(theta, xi)


def log(R: ArrayLike) -> tuple[Array, Array]:
    """Exponential coordinates ``(theta, xi)`` of ``R`` with theta in [0, pi].

    At theta = 0 the axis is undefined and ``xi = e1`` is returned. Near theta = pi the
    axis is recovered from the symmetric part (``R + I = 2 xi xi^T`` there).
    """
    R = np.asarray(R, dtype=float)
    cos_theta = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    axis = 2.0 * vee(R)  # = 2 sin(theta) xi
    sin_theta = 0.5 * np.linalg.norm(axis, axis=-1)
    theta = np.arctan2(sin_theta, cos_theta)
    xi = np.empty(R.shape[:-1])
    small = sin_theta < 1e-8
    regular = ~small
    xi[regular] = axis[regular] / (2.0 * sin_theta[regular, None])
    near_pi = small & (cos_theta < 0)
    if np.any(near_pi):
        sym = (R[near_pi] + np.eye(3)) / 2.0  # = xi xi^T
        col = np.argmax(np.diagonal(sym, axis1=-2, axis2=-1), axis=-1)
        v = sym[np.arange(len(col)), :, col]
        v = v / np.linalg.norm(v, axis=-1, keepdims=True)
        # fix the sign with the (tiny) skew part when it is informative
        sign = np.sign(np.sum(v * axis[near_pi], axis=-1))
        v = v * np.where(sign < 0, -1.0, 1.0)[..., None]
        xi[near_pi] = v
    xi[small & ~near_pi] = np.array([1.0, 0.0, 0.0])
    return theta, xi


def euler_zyx(R: ArrayLike) -> Array:
    """ZYX Euler angles ``(roll, pitch, yaw)`` of ``R`` (shape (..., 3))."""
    R = np.asarray(R, dtype=float)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], -1)


def from_euler_zyx(angles: ArrayLike) -> Array:
    """Rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` from ``(roll, pitch, yaw)``."""
    a = np.asarray(angles, dtype=float)
    cr, sr = np.cos(a[..., 0]), np.sin(a[..., 0])
    cp, sp = np.cos(a[..., 1]), np.sin(a[..., 1])
    cy, sy = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            np.stack([-sp, cp * sr, cp * cr], -1),
        ],
        -2,
    )


def unit_from_spherical(polar: ArrayLike, azimuth: ArrayLike) -> Array:
    """Unit vector ``(sin p cos a, sin p sin a, cos p)``: the chart the prover uses for directions."""
    p = np.asarray(polar, dtype=float)
    a = np.asarray(azimuth, dtype=float)
    return np.stack([np.sin(p) * np.cos(a), np.sin(p) * np.sin(a), np.cos(p)], -1)
