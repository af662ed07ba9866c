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
