"""Independent decision procedures for gebc queries (SMT-LIB export, dReal, z3, codac).

Every backend answers the same query as :func:`gebc.prover.prove` -- ``condition >= 0`` on a
:class:`~gebc.prover.Region` -- from the same symbolic conditions. Whatever a backend calls a
counterexample (a dReal delta-sat box, a codac box, a z3 model) is re-checked here with gebc's
rigorous evaluator, and reported Refuted only when the violation is proven.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..prover import CompiledCondition, GenericCondition, Status, Witness


@dataclass
class BackendResult:
    """A backend's answer: status, proven witness (Refuted only), time, and what it said."""

    status: Status
    backend: str
    seconds: float
    message: str = ""
    witness: Witness | None = None
    raw: dict = field(default_factory=dict)

    def __str__(self) -> str:
        text = f"[{self.backend}] {self.status} ({self.seconds:.3f} s)"
        if self.message:
            text += f": {self.message}"
        if self.witness is not None:
            w = self.witness
            text += f"\n  witness: theta = {w.theta:.12g}, xi = {list(w.xi)}, Omega = {list(w.omega)}; value in [{w.value[0]:.6g}, {w.value[1]:.6g}]"
        return text


def evaluation_point(compiled: CompiledCondition, theta: float, xi: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """The evaluation coordinates of the state (theta, xi / |xi|, Omega) for ``compiled``."""
    xi = np.asarray(xi, dtype=float)
    xi = xi / np.linalg.norm(xi)
    omega = np.asarray(omega, dtype=float)
    polar, azimuth = math.acos(max(-1.0, min(1.0, xi[2]))), math.atan2(xi[1], xi[0])
    if isinstance(compiled, GenericCondition):
        r = float(np.linalg.norm(omega))
        u = omega / r if r > 0 else np.array([0.0, 0.0, 1.0])
        return np.array([theta, polar, azimuth, r, math.acos(max(-1.0, min(1.0, u[2]))), math.atan2(u[1], u[0])])
    return np.array([theta, polar, azimuth, *omega])


def proven_witness(compiled: CompiledCondition, theta: float, xi: np.ndarray, omega: np.ndarray) -> Witness | None:
    """A Witness if the condition is provably negative at the given state (rigorous), else None.

    The state checked is the one defined by its evaluation coordinates (xi exactly unit); its
    float rendering is in the Witness.
    """
    point = evaluation_point(compiled, theta, xi, omega)
    enc = compiled.enclose_points(point[None, :])
    if enc.hi[0] < 0:
        return Witness.from_probe(compiled, point, (float(enc.lo[0]), float(enc.hi[0])))
    return None


def _sigmoid(z: float) -> float:
    return 0.5 + 0.5 * math.tanh(z)


def _logit(u: float) -> float:
    """Inverse of :func:`_sigmoid`, with u kept in [0.02, 0.98]: a start on the edge of an
    interval would sit where the map is flat and the descent could not leave it."""
    return math.atanh(min(max(2.0 * u - 1.0, -0.96), 0.96))


def search_witness(compiled: CompiledCondition, region, starts, *, max_starts: int = 6, maxiter: int = 300) -> Witness | None:
    """A proven counterexample near the given states, or None.

    Used where a backend's answer is not itself a counterexample (a dReal delta-sat box, codac's
    undecided boxes) but points at where one may be: from each start ``(theta, xi, Omega)``
    (clamped into the region) the float condition is minimised locally (scipy, L-BFGS-B) over
    the state coordinates of the region -- theta in [theta_lo, theta_hi], unit xi,
    omega_lo <= |Omega| <= omega_hi, through a smooth map of R^8 onto them, so every iterate is
    a state of the region -- and the end point is checked with :func:`proven_witness`
    (rigorous). A float minimum is only a candidate: Refuted needs the rigorous check.
    """
    from scipy.optimize import minimize

    a, b, va, vb = region.theta_lo, region.theta_hi, region.omega_lo, region.omega_hi
    # |Omega| strictly inside the shell, so that the witness' float norm stays in the region
    r_lo = min(va * (1 + 1e-12), vb) if va > 0 else 0.0
    r_hi = max(vb * (1 - 1e-12), r_lo)

    def state(z: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        theta = a + (b - a) * _sigmoid(z[0])
        xi = z[1:4] / (np.linalg.norm(z[1:4]) or 1.0)
        direction = z[5:8] / (np.linalg.norm(z[5:8]) or 1.0)
        return min(max(theta, a), b), xi, (r_lo + (r_hi - r_lo) * _sigmoid(z[4])) * direction

    def value(z: np.ndarray) -> float:
        theta, xi, omega = state(z)
        if not np.linalg.norm(xi) > 0:
            return 1e300
        v = float(compiled.values(evaluation_point(compiled, theta, xi, omega)[None, :])[0])
        return v if math.isfinite(v) else 1e300

    best: Witness | None = None
    for theta, xi, omega in list(starts)[:max_starts]:
        xi = np.asarray(xi, dtype=float)
        omega = np.asarray(omega, dtype=float)
        r = float(np.linalg.norm(omega))
        z0 = np.concatenate([[_logit((min(max(theta, a), b) - a) / (b - a)) if b > a else 0.0],
                             xi if np.linalg.norm(xi) > 0 else np.array([0.0, 0.0, 1.0]),
                             [_logit((min(max(r, r_lo), r_hi) - r_lo) / (r_hi - r_lo)) if r_hi > r_lo else 0.0],
                             omega / r if r > 0 else np.array([0.0, 0.0, 1.0])])
        with np.errstate(all="ignore"):
            res = minimize(value, z0, method="L-BFGS-B", options={"maxiter": maxiter})
        for z in (res.x, z0):
            theta_w, xi_w, omega_w = state(z)
            w = proven_witness(compiled, theta_w, xi_w, omega_w)
            if w is not None and a <= w.theta <= b and va <= w.omega_norm <= vb and (best is None or w.value[1] < best.value[1]):
                best = w
                break
        if best is not None:
            return best
    return best


def decide(backend: str, conditions, region, *, condition: str = "y2", timeout: float | None = None) -> BackendResult:
    """Decide one query with the named independent backend ("z3", "dreal" or "codac")."""
    kw = {} if timeout is None else {"timeout": timeout}
    if backend == "z3":
        from .z3 import decide_z3

        return decide_z3(conditions, region, condition=condition, **kw)
    if backend == "dreal":
        from .dreal import decide_dreal

        return decide_dreal(conditions, region, condition=condition, **kw)
    if backend == "codac":
        from .codac import decide_codac

        return decide_codac(conditions, region, condition=condition, **kw)
    from ..errors import InputError

    raise InputError("backend", f"unknown backend {backend!r}", "choose gebc, z3, dreal or codac")


def stop_worker(process, connection) -> None:
    """Terminate a backend's worker process (then kill it if it ignores that) and close its pipe."""
    if process.is_alive():
        process.terminate()
        process.join(2.0)
        if process.is_alive():
            process.kill()
    process.join()
    connection.close()
