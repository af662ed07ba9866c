"""Rigid-body dynamics on SO(3), disturbances inside the uncertainty set, and the integrator.

Everything is vectorized over a leading batch axis of N runs, so a Monte Carlo study is one
integration of N vehicles at once.

Integrator: fourth-order Runge-Kutta-Munthe-Kaas (RKMK4) on SO(3) x R^k, fixed step. The
attitude is updated as ``R <- R exp(hat(sigma))`` with Rodrigues' formula, so R stays a
rotation to rounding error at every step (no renormalisation, no drift by construction),
and the closed loop is integrated as the ODE ``x' = f(x, k(x))`` (the command is evaluated at
every stage, as in the continuous-time barrier argument). A fixed step keeps Monte Carlo
runs in lockstep and makes piecewise-constant disturbances switch exactly on the grid.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Callable, Literal

import numpy as np

from . import so3
from .errors import InputError
from .model import AttitudeSystem, Uncertainty

Array = np.ndarray
#: ``field(t, R, y) -> (omega, ydot)``: body rate of ``R' = R hat(omega)`` and ``y' = ydot``.
VectorField = Callable[[float, Array, Array], tuple[Array, Array]]

DisturbanceKind = Literal["none", "constant", "random", "adversarial"]
DISTURBANCE_KINDS: tuple[str, ...] = ("none", "constant", "random", "adversarial")


def dexp_inverse(sigma: Array, omega: Array) -> Array:
    """``sigma'`` for ``R = R0 exp(hat(sigma))`` with ``R' = R hat(omega)``, truncated after the
    second bracket (enough for order 4): ``omega + sigma x omega / 2 + sigma x (sigma x omega) / 12``."""
    c = so3.cross(sigma, omega)
    return omega + 0.5 * c + so3.cross(sigma, c) / 12.0


def rkmk4_step(field: VectorField, t: float, R: Array, y: Array, dt: float) -> tuple[Array, Array]:
    """One RKMK4 step of ``R' = R hat(omega(t, R, y))``, ``y' = ydot(t, R, y)`` (batched)."""
    w1, f1 = field(t, R, y)
    s2 = 0.5 * dt * w1
    w2, f2 = field(t + 0.5 * dt, R @ so3.exp_vector(s2), y + 0.5 * dt * f1)
    k2 = dexp_inverse(s2, w2)
    s3 = 0.5 * dt * k2
    w3, f3 = field(t + 0.5 * dt, R @ so3.exp_vector(s3), y + 0.5 * dt * f2)
    k3 = dexp_inverse(s3, w3)
    s4 = dt * k3
    w4, f4 = field(t + dt, R @ so3.exp_vector(s4), y + dt * f3)
    k4 = dexp_inverse(s4, w4)
    sigma = dt / 6.0 * (w1 + 2.0 * k2 + 2.0 * k3 + k4)
    return R @ so3.exp_vector(sigma), y + dt / 6.0 * (f1 + 2.0 * f2 + 2.0 * f3 + f4)


def integrate(field: VectorField, R0: Array, y0: Array, duration: float, dt: float,
              on_step: Callable[[int, float, Array, Array], None] | None = None) -> tuple[Array, Array]:
    """Integrate from t = 0 to ``duration`` in steps of ``dt``; ``on_step(k, t, R, y)`` sees each
    state before step k (and the final one with k = steps). Returns the final (R, y)."""
    steps = step_count(duration, dt)
    R, y = np.asarray(R0, dtype=float), np.asarray(y0, dtype=float)
    for k in range(steps):
        t = k * dt
        if on_step is not None:
            on_step(k, t, R, y)
        R, y = rkmk4_step(field, t, R, y, dt)
    if on_step is not None:
        on_step(steps, steps * dt, R, y)
    return R, y


def step_count(duration: float, dt: float) -> int:
    """Number of fixed steps covering ``duration`` (validated)."""
    if not (np.isfinite(duration) and duration > 0):
        raise InputError("simulation.duration", f"must be a positive number of seconds, got {duration}")
    if not (np.isfinite(dt) and 0 < dt <= duration):
        raise InputError("simulation.dt", f"must lie in (0, duration = {duration}], got {dt}")
    return max(1, int(round(duration / dt)))


@dataclass(frozen=True)
class RigidBody:
    """``J Omega' = J Omega x Omega + tau + J d``: the paper's attitude dynamics (8)-(9), with the
    disturbance as an angular acceleration ``d = J^-1 Delta`` like the uncertainty set."""

    system: AttitudeSystem

    @cached_property
    def J(self) -> Array:
        return self.system.J_array

    @cached_property
    def J_inverse(self) -> Array:
        return np.linalg.inv(self.system.J_array)

    def angular_acceleration(self, W: Array, tau: Array, d: Array) -> Array:
        J = self.J
        gyro = so3.cross(W @ J.T, W)
        return (gyro + tau) @ self.J_inverse.T + d

    def torque(self, u: Array, output: str) -> Array:
        """A controller's command as a torque (``tau = J u`` for acceleration commands)."""
        return u if output == "torque" else u @ self.J.T


# --- disturbances ---------------------------------------------------------------------------

def sample_uncertainty(uncertainty: Uncertainty, n: int, rng: np.random.Generator, *, extreme: bool = False) -> Array:
    """``n`` draws of ``d`` from the uncertainty set, uniform (or on its extreme points:
    box vertices, ball surface)."""
    kind, v = uncertainty.kind, np.asarray(uncertainty.values, dtype=float)
    if kind == "none":
        return np.zeros((n, 3))
    if kind == "vector":
        return np.broadcast_to(v, (n, 3)).copy()
    if kind == "box":
        if extreme:
            return v * rng.choice([-1.0, 1.0], size=(n, 3))
        return v * rng.uniform(-1.0, 1.0, size=(n, 3))
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = v[0] if extreme else v[0] * rng.uniform(size=(n, 1)) ** (1.0 / 3.0)
    return radius * direction


def worst_disturbance(uncertainty: Uncertainty, g: Array) -> Array:
    """The ``d`` of the set minimising ``g . d`` (so, with ``g`` the barrier's gradient, the one
    that makes B'' smallest): box ``-b sign(g)``, ball ``-r g / |g|``, vector ``d``, none ``0``."""
    kind, v = uncertainty.kind, np.asarray(uncertainty.values, dtype=float)
    g = np.asarray(g, dtype=float)
    if kind == "none":
        return np.zeros_like(g)
    if kind == "vector":
        return np.broadcast_to(v, g.shape).copy()
    if kind == "box":
        return -v * np.where(g >= 0, 1.0, -1.0)
    norm = np.linalg.norm(g, axis=-1, keepdims=True)
    return -v[0] * np.divide(g, norm, out=np.zeros_like(g), where=norm > 0)


class Disturbance:
    """``d(t, R, W, g)`` for a batch of runs; ``g`` is the barrier gradient (for the adversary).

    ``none``: 0; ``constant``: one extreme point of the set per run; ``random``: a uniform draw,
    held for ``hold`` seconds then redrawn (per run); ``adversarial``: at each instant the
    minimiser of B'' over the set (the worst case the proof assumes).
    """

    def __init__(self, kind: str, uncertainty: Uncertainty, runs: int, *, seed: int = 0, hold: float = 0.05):
        if kind not in DISTURBANCE_KINDS:
            raise InputError("simulation.disturbance", f"unknown disturbance {kind!r}", f"choose one of {list(DISTURBANCE_KINDS)}")
        if not (np.isfinite(hold) and hold > 0):
            raise InputError("simulation.hold", f"must be > 0 seconds, got {hold}")
        self.kind, self.uncertainty, self.runs, self.hold = kind, uncertainty, runs, hold
        self._rng = np.random.default_rng(seed)
        self._constant = sample_uncertainty(uncertainty, runs, self._rng, extreme=True)
        self._period = -1
        self._held = np.zeros((runs, 3))

    def __call__(self, t: float, g: Array) -> Array:
        if self.kind == "none":
            return np.zeros((self.runs, 3))
        if self.kind == "constant":
            return self._constant
        if self.kind == "adversarial":
            return worst_disturbance(self.uncertainty, g)
        period = max(0, int(np.ceil(t / self.hold - 1e-9)) - 1)  # left-continuous: (k h, (k+1) h] -> k
        while self._period < period:  # draws in time order, reproducible from the seed
            self._held = sample_uncertainty(self.uncertainty, self.runs, self._rng)
            self._period += 1
        return self._held
