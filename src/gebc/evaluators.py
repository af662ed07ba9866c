"""Compile a SymPy expression once; evaluate it over floats, rigorous intervals or gradients.

A :class:`Program` is the common-subexpression-eliminated expression as a flat list of
instructions. :meth:`Program.run` interprets it with a *namespace* (:data:`FLOATS`,
``gebc.intervals`` or ``gebc.gradients``), which supplies the arithmetic: Python operators on
its values plus ``const, sin, cos, sqrt, abs_, asin, acos, atan, atan2, exp, log``. So the
float evaluator, the interval evaluator and the interval-gradient evaluator are the same code
reading the same definition.
"""

from __future__ import annotations

import types
from typing import Any, Sequence

import numpy as np
import sympy as sp

#: Float namespace (numpy): the non-rigorous evaluator, for sampling and simulation.
FLOATS = types.SimpleNamespace(
    const=lambda v: float(v),
    PI=np.pi,
    sin=np.sin,
    cos=np.cos,
    sqrt=np.sqrt,
    abs_=np.abs,
    asin=np.arcsin,
    acos=np.arccos,
    atan=np.arctan,
    atan2=np.arctan2,
    exp=np.exp,
    log=np.log,
)

_FUNCTIONS = {
    sp.sin: "sin",
    sp.cos: "cos",
    sp.Abs: "abs_",
    sp.asin: "asin",
    sp.acos: "acos",
    sp.atan: "atan",
    sp.atan2: "atan2",
    sp.exp: "exp",
    sp.log: "log",
}


class UnsupportedExpression(ValueError):
    """The expression uses an operation the rigorous evaluators do not implement."""


class Program:
    """A list of SymPy expressions over ``variables``, compiled to instructions."""

    def __init__(self, expressions: Sequence[sp.Expr], variables: Sequence[sp.Symbol]):
        self.variables = tuple(variables)
        self.expressions = tuple(sp.sympify(e) for e in expressions)
        replacements, reduced = sp.cse(list(self.expressions), optimizations="basic")
        self._slots: dict[sp.Basic, int] = {v: i for i, v in enumerate(self.variables)}
        self._code: list[tuple] = []
        for symbol, expr in replacements:
            self._slots[symbol] = self._emit(expr)
        self._outputs = [self._emit(e) for e in reduced]

    def _emit(self, expr: sp.Basic) -> int:
        """Append instructions computing ``expr``; return its slot."""
        if expr in self._slots:
            return self._slots[expr]
        if isinstance(expr, sp.Symbol):
            raise UnsupportedExpression(f"free symbol {expr} is not a variable {self.variables}")
        if expr.is_Number or expr is sp.pi:
            op: tuple = ("const", expr)
        elif isinstance(expr, sp.Add):
            op = ("add", [self._emit(a) for a in expr.args])
        elif isinstance(expr, sp.Mul):
            op = ("mul", [self._emit(a) for a in expr.args])
        elif isinstance(expr, sp.Pow):
            base, exponent = expr.args
            if exponent.is_Integer:
                op = ("pow", self._emit(base), int(exponent))
            elif exponent.is_Rational and exponent.q == 2:
                op = ("sqrtpow", self._emit(base), int(exponent.p))
            else:
                raise UnsupportedExpression(f"power {expr} with exponent {exponent}")
        elif type(expr) in _FUNCTIONS or expr.func in _FUNCTIONS:
            op = ("call", _FUNCTIONS[expr.func], [self._emit(a) for a in expr.args])
        else:
            raise UnsupportedExpression(f"{expr.func.__name__} in {expr}")
        self._code.append(op)
        slot = len(self.variables) + len(self._code) - 1
        self._slots[expr] = slot
        return slot

    def __len__(self) -> int:
        return len(self._code)

    def run(self, ns: Any, inputs: Sequence[Any]) -> list[Any]:
        """Evaluate all expressions with namespace ``ns`` on ``inputs`` (one per variable)."""
        if len(inputs) != len(self.variables):
            raise ValueError(f"expected {len(self.variables)} inputs, got {len(inputs)}")
        values: list[Any] = list(inputs)
        for op in self._code:
            kind = op[0]
            if kind == "const":
                values.append(ns.PI if op[1] is sp.pi else ns.const(op[1]))
            elif kind == "add":
                args = op[1]
                acc = values[args[0]]
                for a in args[1:]:
                    acc = acc + values[a]
                values.append(acc)
            elif kind == "mul":
                args = op[1]
                acc = values[args[0]]
                for a in args[1:]:
                    acc = acc * values[a]
                values.append(acc)
            elif kind == "pow":
                base, n = values[op[1]], op[2]
                values.append(base**n if n >= 0 else ns.const(1) / base ** (-n))
            elif kind == "sqrtpow":
                root, n = ns.sqrt(values[op[1]]), op[2]
                values.append(root**n if n >= 0 else ns.const(1) / root ** (-n))
            else:
                fn = getattr(ns, op[1])
                values.append(fn(*[values[a] for a in op[2]]))
        return [values[i] for i in self._outputs]

