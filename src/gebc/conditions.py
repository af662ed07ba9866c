"""The GEBC conditions B, Bdot, Bddot, y1, y2 as ONE symbolic definition (MATH.md).

Every evaluator (float, rigorous interval, interval gradient) and every solver backend is
derived from the expressions built here. The worst case over the uncertainty set is taken in
closed form, so the conditions are functions of the state (theta, xi, Omega) only.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import sympy as sp

from .controllers import Controller
from .model import AttitudeSystem, Barrier

ConditionName = Literal["B", "Bdot", "Bddot", "y1", "y2"]
CONDITION_NAMES: tuple[str, ...] = ("B", "Bdot", "Bddot", "y1", "y2")

THETA = sp.Symbol("theta", real=True)
XI = sp.Matrix(sp.symbols("xi1:4", real=True))
OMEGA = sp.Matrix(sp.symbols("w1:4", real=True))
#: The state variables of the symbolic conditions, in order.
STATE_SYMBOLS: tuple[sp.Symbol, ...] = (THETA, *XI, *OMEGA)


def rodrigues(c: sp.Expr, s: sp.Expr, xi: sp.Matrix) -> sp.Matrix:
    """``R = c I + s hat(xi) + (1 - c) xi xi^T`` (unit xi)."""
    hat = sp.Matrix([[0, -xi[2], xi[1]], [xi[2], 0, -xi[0]], [-xi[1], xi[0], 0]])
    return c * sp.eye(3) + s * hat + (1 - c) * xi * xi.T


@dataclass(frozen=True)
class Conditions:
    """The conditions of Theorem 1 for one (system, controller, barrier).

    ``expressions(theta, xi, Omega, omega_sq)`` builds them over any symbols or expressions
    (the prover substitutes its charts there); the properties give them over
    :data:`STATE_SYMBOLS` with ``|Omega|^2 = w1^2 + w2^2 + w3^2``.
    """

    system: AttitudeSystem
    controller: Controller
    barrier: Barrier

    def angular_acceleration(self, R: sp.Matrix, Omega: sp.Matrix) -> sp.Matrix:
        """Nominal ``Omegadot = J^-1 (J Omega x Omega + tau)`` (uncertainty excluded)."""
        J = self.system.J_exact
        Jinv = J.inv()
        u = self.controller.symbolic(R, Omega)
        applied = Jinv * u if self.controller.output == "torque" else u
        return Jinv * (J * Omega).cross(Omega) + applied

    def expressions(self, theta: sp.Expr, xi: sp.Matrix, Omega: sp.Matrix, omega_sq: sp.Expr, xi_dot_omega: sp.Expr | None = None) -> dict[str, sp.Expr]:
        """B, Bdot, Bddot (worst case over the uncertainty), y1, y2.

        ``omega_sq`` (and optionally ``xi_dot_omega``) let a caller whose coordinates make
        |Omega|^2 and xi.Omega simple pass those forms instead of the expanded products.
        """
        c, s = sp.cos(theta), sp.sin(theta)
        D = self.barrier.exact_D
        l1, l2 = sp.Rational(self.barrier.lambda1), sp.Rational(self.barrier.lambda2)
        R = rodrigues(c, s, xi)
        if xi_dot_omega is None:
            xi_dot_omega = (xi.T * Omega)[0]
        Omegadot = self.angular_acceleration(R, Omega)
        B = D - (1 - c)
        Bdot = -s * xi_dot_omega
        Bddot = (
            -(c + 1) / 2 * omega_sq
            - (c - 1) / 2 * xi_dot_omega**2
            - s * (xi.T * Omegadot)[0]
            + self.system.uncertainty.worst_case(s, xi)
        )
        y1 = Bdot + self.barrier.exact_mu1 * B
        y2 = Bddot + l2 * Bdot + l1 * B
        return {"B": B, "Bdot": Bdot, "Bddot": Bddot, "y1": y1, "y2": y2}

    @cached_property
    def _state(self) -> dict[str, sp.Expr]:
        return self.expressions(THETA, XI, OMEGA, sum(w**2 for w in OMEGA))

    def __getitem__(self, name: str) -> sp.Expr:
        if name not in CONDITION_NAMES:
            raise KeyError(f"unknown condition {name!r}; choose one of {CONDITION_NAMES}")
        return self._state[name]

    @property
    def y2(self) -> sp.Expr:
        return self._state["y2"]

    @property
    def y1(self) -> sp.Expr:
        return self._state["y1"]
