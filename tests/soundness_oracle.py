"""The soundness campaign's generator and oracle, shared by tests/test_soundness.py (Hypothesis,
a small CI budget) and benchmarks/soundness.py (numpy RNG, many regions).

A *model* is a random attitude system (SPD inertia with off-diagonal terms, an uncertainty of
any kind), barrier (D, lambda1, lambda2 with real roots, any cap root) and controller (Euler PD
or geometric PD, torque or acceleration output, gains over wide ranges). A *region* is a random
theta slab times an |Omega| shell. The prover decides ``condition >= 0`` on the region; the
oracle, written without the prover's charts, evaluators or interval code, then checks:

* Verified: dense sampling of the region in state coordinates (theta, unit xi, Omega), then a
  multi-start local minimisation from the lowest samples through a map of R^8 onto the region's
  states, on the condition lambdified by SymPy for numpy. A minimum below -tol is a *false
  Verified* (tol: 1e-9 relative to the largest sampled magnitude, a float-evaluation margin).
* Refuted: the witness state, rebuilt from its evaluation coordinates in mpmath at 50 digits
  (so exactly the state whose enclosure was proven), lies in the region and its condition,
  evaluated by SymPy's mpmath printer at 50 digits, is < 0.

``draw`` is any object with ``uniform(lo, hi)``, ``log_uniform(lo, hi)``, ``choice(options)``
and ``vector(lo, hi, log=False)`` (three floats); :class:`RngDraw` wraps a numpy Generator.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import mpmath
import numpy as np
import sympy as sp

from gebc.conditions import STATE_SYMBOLS, Conditions
from gebc.controllers import EulerPD, GeometricPD
from gebc.model import AttitudeSystem, Barrier, Uncertainty
from gebc.prover import Region, compile_condition, prove

CONDITIONS = ("y2", "y2", "y2", "y1")  # y2 three times as often


class RngDraw:
    """The ``draw`` interface over a numpy Generator."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def uniform(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def log_uniform(self, lo: float, hi: float) -> float:
        return float(math.exp(self.rng.uniform(math.log(lo), math.log(hi))))

    def choice(self, options: Sequence[Any]) -> Any:
        return options[int(self.rng.integers(len(options)))]

    def vector(self, lo: float, hi: float, log: bool = False) -> tuple[float, float, float]:
        f = self.log_uniform if log else self.uniform
        return (f(lo, hi), f(lo, hi), f(lo, hi))


# --- models ---------------------------------------------------------------------------------
def random_inertia(draw) -> tuple[tuple[float, ...], ...]:
    """Q diag(moments) Q^T with a random rotation Q: an SPD inertia with off-diagonal terms,
    exactly symmetric in floats."""
    moments = np.array(draw.vector(3e-4, 5e-3, log=True))
    q = np.array([draw.uniform(-1, 1) for _ in range(4)])
    q = q / np.linalg.norm(q) if np.linalg.norm(q) > 1e-6 else np.array([1.0, 0, 0, 0])
    w, x, y, z = q
    Q = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    J = Q @ np.diag(moments) @ Q.T
    J = (J + J.T) / 2  # exactly symmetric
    return tuple(tuple(float(v) for v in row) for row in J)


def random_uncertainty(draw) -> Uncertainty:
    kind = draw.choice(("none", "box", "ball", "vector"))
    if kind == "none":
        return Uncertainty.none()
    if kind == "box":
        return Uncertainty.box(draw.vector(0.0, 0.5))
    if kind == "ball":
        return Uncertainty.ball(draw.uniform(0.0, 0.5))
    return Uncertainty.vector(draw.vector(-0.4, 0.4))


def random_barrier(draw) -> Barrier:
    l1 = draw.log_uniform(1.0, 50.0)
    l2 = 2.0 * math.sqrt(l1) * (1.0 + draw.uniform(1e-6, 1.5))  # real roots
    return Barrier(D=draw.uniform(0.05, 0.8), lambda1=l1, lambda2=l2, cap_mu1=draw.choice(("larger", "smaller", "paper")))


def random_controller(draw, J, kind: str | None = None, output: str | None = None) -> Any:
    kind = kind or draw.choice(("euler_pd", "geometric_pd"))
    output = output or draw.choice(("torque", "acceleration"))
    if kind == "euler_pd":
        kp = draw.vector(0.3, 10.0, log=True)  # rad/s per rad
        kd = draw.vector(1e-3, 0.1, log=True) if output == "torque" else draw.vector(1.0, 100.0, log=True)
        return EulerPD(kp, kd, output=output, name=f"euler-{output}")
    if output == "torque":
        return GeometricPD(draw.vector(1e-3, 0.1, log=True), draw.vector(1e-4, 0.02, log=True), J=J, output="torque", name="geometric-torque")
    return GeometricPD(draw.vector(0.5, 50.0, log=True), draw.vector(0.5, 20.0, log=True), output="acceleration", name="geometric-acceleration")


def random_conditions(draw, kind: str | None = None, output: str | None = None) -> Conditions:
    """A random model; ``kind`` ('euler_pd' | 'geometric_pd') and ``output`` fix the controller's."""
    J = random_inertia(draw)
    system = AttitudeSystem(J, random_uncertainty(draw))
    return Conditions(system, random_controller(draw, J, kind, output), random_barrier(draw))


def random_region(draw) -> Region:
    a = draw.choice((0.0, draw.uniform(0.0, 1.5)))
    b = min(a + draw.log_uniform(1e-4, 0.2), 3.0)
    v0 = draw.choice((0.0, draw.uniform(0.0, 3.0)))
    width = draw.log_uniform(1e-3, 3.0)
    return Region(a, b, v0, v0 + draw.choice((0.0, width, width, width)))  # a quarter are spheres |Omega| = v0


def first_failing_speed(oracle: "Oracle", theta_lo: float, theta_hi: float, rng: np.random.Generator, n: int = 20_000) -> float:
    """An estimate (from above) of the smallest |Omega| at which the condition fails on the
    slab, from the oracle's own evaluation: along a ray Omega = r u a PD law's condition is a
    quadratic a r^2 + b r + c (fitted exactly from r = 0, 1, 2), whose first positive root is
    where the ray leaves the condition's set. inf when no sampled ray fails."""
    theta = rng.uniform(theta_lo, theta_hi, n)
    xi, u = _unit_rows(rng, n), _unit_rows(rng, n)
    f0, f1, f2 = (oracle.values(theta, xi, r * u) for r in (0.0, 1.0, 2.0))
    a, b, c = (f2 - 2 * f1 + f0) / 2, (4 * f1 - 3 * f0 - f2) / 2, f0
    with np.errstate(all="ignore"):
        disc = b * b - 4 * a * c
        roots = np.stack([(-b - np.sqrt(disc)) / (2 * a), (-b + np.sqrt(disc)) / (2 * a), -c / b])
    roots = np.where(np.isfinite(roots) & (roots > 0), roots, np.inf)
    roots[2] = np.where(a == 0, roots[2], np.inf)
    first = np.where(c < 0, 0.0, roots.min(axis=0))
    return float(np.min(first))


def near_boundary_region(oracle: "Oracle", draw, rng: np.random.Generator) -> Region:
    """A slab with |Omega| up to within a few percent of where the condition starts to fail
    (above or below it): the delicate regions, where a loose bound would prove a false claim
    and a probe at a box centre would miss the small violating set."""
    a = draw.uniform(0.0, 1.2)
    b = a + draw.log_uniform(1e-3, 0.1)
    limit = first_failing_speed(oracle, a, b, rng)
    if not (math.isfinite(limit) and 1e-3 < limit < 50.0):
        return random_region(draw)
    return Region(a, b, 0.0, limit * (1.0 + draw.uniform(-0.03, 0.03)))


def describe(cond: Conditions) -> str:
    s, c, b = cond.system, cond.controller, cond.barrier
    return (f"{c.name} {c.parameters} J={[list(r) for r in s.J]} {s.uncertainty.describe()} "
            f"D={b.D} lambda1={b.lambda1} lambda2={b.lambda2} cap_mu1={b.cap_mu1}")


# --- the oracle -----------------------------------------------------------------------------
@dataclass
class Oracle:
    """One model's condition, compiled for the prover and, independently, for the oracle."""

    conditions: Conditions
    name: str = "y2"
    compiled: Any = field(init=False)
    numeric: Any = field(init=False)
    precise: Any = field(init=False)

    def __post_init__(self) -> None:
        expr = self.conditions[self.name]
        self.compiled = compile_condition(self.conditions, self.name)
        # numpy has no sqrt of a Python integer beyond 64 bits: constants as 30-digit floats
        self.numeric = sp.lambdify(STATE_SYMBOLS, expr.evalf(30), modules="numpy")
        self.precise = sp.lambdify(STATE_SYMBOLS, expr, modules="mpmath")

    def values(self, theta: np.ndarray, xi: np.ndarray, omega: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            v = self.numeric(theta, *xi.T, *omega.T)
        return np.asarray(v, dtype=float) * np.ones(len(theta))


def _unit_rows(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def sample_region(rng: np.random.Generator, region: Region, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States of the region: theta uniform (and both ends), xi uniform on the sphere, |Omega|
    uniform in volume over the shell with a quarter on the outer and a tenth on the inner sphere."""
    a, b, va, vb = region.theta_lo, region.theta_hi, region.omega_lo, region.omega_hi
    theta = rng.uniform(a, b, n)
    theta[:8] = a
    theta[8:16] = b
    u = rng.uniform(0, 1, n)
    r = (va**3 + u * (vb**3 - va**3)) ** (1 / 3)
    r[: n // 4] = vb
    r[n // 4: n // 4 + n // 10] = va
    return theta, _unit_rows(rng, n), _unit_rows(rng, n) * r[:, None]


def _states(z: np.ndarray, region: Region) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """R^8 onto the region's states: theta and |Omega| through tanh, xi and the direction of
    Omega normalised."""
    a, b, va, vb = region.theta_lo, region.theta_hi, region.omega_lo, region.omega_hi
    theta = a + (b - a) * (0.5 + 0.5 * np.tanh(z[:, 0]))
    xi = z[:, 1:4] / np.maximum(np.linalg.norm(z[:, 1:4], axis=1, keepdims=True), 1e-300)
    r = va + (vb - va) * (0.5 + 0.5 * np.tanh(z[:, 4]))
    w = z[:, 5:8] / np.maximum(np.linalg.norm(z[:, 5:8], axis=1, keepdims=True), 1e-300)
    return np.clip(theta, a, b), xi, w * np.clip(r, va, vb)[:, None]


def local_minimum(oracle: Oracle, region: Region, theta, xi, omega, steps: int = 120) -> float:
    """Multi-start descent in state coordinates (all starts at once): central-difference
    gradients, normalised steps with an adaptive length, a step kept only when it lowers the
    value. Returns the smallest value reached (starts included)."""
    a, b, va, vb = region.theta_lo, region.theta_hi, region.omega_lo, region.omega_hi
    k = len(theta)

    def atanh_of(x, lo, hi):
        return np.arctanh(np.clip(2 * (x - lo) / (hi - lo) - 1, -0.96, 0.96)) if hi > lo else np.zeros_like(x)

    r = np.linalg.norm(omega, axis=1)
    direction = np.where(r[:, None] > 0, omega / np.maximum(r, 1e-300)[:, None], np.array([0.0, 0.0, 1.0]))
    z = np.column_stack([atanh_of(theta, a, b), xi, atanh_of(r, va, vb), direction])

    def f(zz):
        v = oracle.values(*_states(zz, region))
        return np.where(np.isfinite(v), v, np.inf)

    fz = f(z)
    best = float(np.min(fz))
    step = np.full(k, 0.05)
    h = 1e-6
    E = np.eye(8) * h
    for _ in range(steps):
        pts = np.concatenate([z[:, None, :] + E[None], z[:, None, :] - E[None]], axis=1).reshape(-1, 8)
        fp = f(pts).reshape(k, 16)
        g = (fp[:, :8] - fp[:, 8:]) / (2 * h)
        g = np.where(np.isfinite(g), g, 0.0)
        n = np.linalg.norm(g, axis=1, keepdims=True)
        trial = z - step[:, None] * g / np.maximum(n, 1e-300)
        ft = f(trial)
        better = ft < fz
        z[better], fz[better] = trial[better], ft[better]
        step = np.where(better, step * 1.6, step * 0.4)
        if np.all(step < 1e-10):
            break
    return min(best, float(np.min(fz)))


def verified_minimum(oracle: Oracle, region: Region, rng: np.random.Generator, samples: int = 20_000, starts: int = 8) -> tuple[float, float]:
    """(the smallest value found by sampling and local minimisation, the tolerance)."""
    theta, xi, omega = sample_region(rng, region, samples)
    vals = oracle.values(theta, xi, omega)
    finite = np.isfinite(vals)
    tol = 1e-9 * (1.0 + float(np.max(np.abs(vals[finite]))) if finite.any() else 1.0)
    order = np.argsort(np.where(finite, vals, np.inf))[:starts]
    low = local_minimum(oracle, region, theta[order], xi[order], omega[order])
    return min(float(np.min(vals[finite])) if finite.any() else math.inf, low), tol


def witness_value(oracle: Oracle, mode: str, coordinates: Sequence[float], region: Region) -> tuple[mpmath.mpf, float]:
    """(the condition at the witness state, in mpmath at 50 digits; how far the state lies
    outside the region, relative: 0 inside). The state is rebuilt from the evaluation
    coordinates in mpmath: quadratic mode (theta, polar, azimuth, w1, w2, w3), generic mode
    (theta, polar, azimuth, r, polar_w, azimuth_w)."""
    with mpmath.workdps(50):
        x = [mpmath.mpf(float(v)) for v in coordinates]
        theta, p, az = x[:3]
        xi = [mpmath.sin(p) * mpmath.cos(az), mpmath.sin(p) * mpmath.sin(az), mpmath.cos(p)]
        if mode == "quadratic":
            omega = x[3:6]
        else:
            r, pw, aw = x[3:6]
            omega = [r * mpmath.sin(pw) * mpmath.cos(aw), r * mpmath.sin(pw) * mpmath.sin(aw), r * mpmath.cos(pw)]
        norm = mpmath.sqrt(sum(w * w for w in omega))
        excess = max(region.theta_lo - theta, theta - region.theta_hi, 0) / max(1.0, region.theta_hi)
        excess = max(excess, max(region.omega_lo - norm, norm - region.omega_hi, 0) / max(1.0, region.omega_hi))
        return oracle.precise(theta, *xi, *omega), float(excess)


#: a witness this far outside the region (relative) is the float rendering of a state on its
#: boundary (a probe at |Omega| = omega_hi rounds to a norm an ulp above it), not a wrong answer
ROUNDING = 1e-12


@dataclass
class Outcome:
    status: str
    seconds: float
    false_verified: bool = False
    bad_witness: bool = False
    witness_outside_by_rounding: bool = False
    detail: str = ""


def check_region(oracle: Oracle, region: Region, rng: np.random.Generator, *, max_boxes: int = 40_000, time_limit: float = 2.0,
                 samples: int = 20_000) -> Outcome:
    """Prove, then confront the answer with the oracle."""
    start = time.perf_counter()
    proof = prove(oracle.conditions, region, compiled=oracle.compiled, keep_leaves=False, max_boxes=max_boxes, time_limit=time_limit)
    seconds = time.perf_counter() - start
    status = str(proof.status)
    if proof.verified:
        low, tol = verified_minimum(oracle, region, rng, samples=samples)
        if low < -tol:
            return Outcome(status, seconds, false_verified=True, detail=f"Verified, but the oracle found {oracle.name} = {low!r} (tol {tol:.3g})")
        return Outcome(status, seconds, detail=f"oracle minimum {low:.6g}")
    if proof.refuted:
        w = proof.witness
        value, excess = witness_value(oracle, proof.mode, w.coordinates, region)
        if not (value < 0 and excess <= ROUNDING):
            return Outcome(status, seconds, bad_witness=True, detail=f"witness {w.coordinates}: value {mpmath.nstr(value, 20)}, outside the region by {excess:.3g}")
        return Outcome(status, seconds, witness_outside_by_rounding=excess > 0,
                       detail=f"witness value {mpmath.nstr(value, 8)}" + (f", outside the region by {excess:.3g} (rounding)" if excess else ""))
    return Outcome(status, seconds, detail=proof.message)
