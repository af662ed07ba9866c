"""SMT-LIB2 export of a gebc query: the NEGATION of ``condition >= 0`` over a region.

The script is satisfiable iff a counterexample exists (sat = refuted, unsat = verified). It is
derived from :meth:`gebc.conditions.Conditions.expressions` (the one symbolic definition) and
printed with a subclass of SymPy's :class:`~sympy.printing.smtlib.SMTLibPrinter`.

Two dialects:

* ``"smtlib"`` (standard QF_NRA, for z3 / cvc5 / any SMT-LIB solver): the rotation angle is
  replaced by ``cos_theta``, ``sin_theta`` tied by ``cos_theta^2 + sin_theta^2 = 1``,
  ``sin_theta >= 0`` and bounds rounded OUTWARD to exact rationals, so the exported set
  CONTAINS the real region (an unsat answer proves the real query). Only possible when the
  condition is polynomial in (cos theta, sin theta, xi, Omega): ``Abs(x)`` becomes an auxiliary
  variable ``a >= 0, a*a = x*x`` and ``sqrt(k)`` of a rational constant an auxiliary
  ``r >= 0, r*r = k``. Constants are printed exactly (``(/ p q)``, ``(- x)``), powers as
  products (no ``pow``/``^``, which z3 and cvc5 reject in strict SMT-LIB).
* ``"dreal"`` (dReal 4's SMT-LIB): variables theta, xi1..3, w1..3 with ``sin cos tan asin acos
  atan atan2 sinh cosh tanh exp log sqrt abs min max ^``. dReal's scanner reads integer literals
  with ``atoi``, so integers of 2^31 and more are written as decimals ``N.0`` (dReal encloses a
  decimal that is not a double in an interval); constants are otherwise exact rationals.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import mpmath
import sympy as sp
from sympy.printing.smtlib import SMTLibPrinter

from ..conditions import CONDITION_NAMES, OMEGA, STATE_SYMBOLS, THETA, XI, Conditions
from ..errors import InputError

DIALECTS = ("smtlib", "dreal")

#: cos theta and sin theta as variables of the standard dialect.
COS_THETA = sp.Symbol("cos_theta", real=True)
SIN_THETA = sp.Symbol("sin_theta", real=True)
#: Declared variables of the standard dialect before any auxiliaries, in order.
STANDARD_SYMBOLS: tuple[sp.Symbol, ...] = (COS_THETA, SIN_THETA, *XI, *OMEGA)

_DREAL_FUNCTIONS = {
    sp.sin: "sin", sp.cos: "cos", sp.tan: "tan", sp.asin: "asin", sp.acos: "acos", sp.atan: "atan",
    sp.atan2: "atan2", sp.sinh: "sinh", sp.cosh: "cosh", sp.tanh: "tanh", sp.exp: "exp", sp.log: "log",
    sp.Abs: "abs",
}
_BASE_FUNCTIONS = {
    sp.Add: "+", sp.Mul: "*",
    sp.Eq: "=", sp.Le: "<=", sp.Ge: ">=", sp.Lt: "<", sp.Gt: ">",
    sp.And: "and", sp.Or: "or", sp.Not: "not", sp.ITE: "ite",
}
_DREAL_INT_LIMIT = 2**31 - 1
#: Bounds of cos/sin theta are rounded outward to multiples of 2^-GRID_BITS.
GRID_BITS = 40


class GebcSMTLibPrinter(SMTLibPrinter):
    """SMT-LIB printer with exact constants and solver-portable powers.

    ``dialect="smtlib"``: integer powers as products, only + - * / and relations.
    ``dialect="dreal"``: dReal's function names, ``(^ x n)``, ``sqrt``, big integers as ``N.0``.
    """

    def __init__(self, dialect: str = "smtlib"):
        if dialect not in DIALECTS:
            raise InputError("dialect", f"unknown SMT dialect {dialect!r}", f"choose one of {DIALECTS}")
        self.dialect = dialect
        functions = dict(_BASE_FUNCTIONS)
        if dialect == "dreal":
            functions.update(_DREAL_FUNCTIONS)
        super().__init__({"known_functions": functions})

    # numbers ---------------------------------------------------------------------------------
    def _natural(self, n: int) -> str:
        assert n >= 0
        if self.dialect == "dreal" and n > _DREAL_INT_LIMIT:
            return f"{n}.0"
        return str(n)

    def _print_Integer(self, x: sp.Integer) -> str:
        n = int(x)
        return self._natural(n) if n >= 0 else f"(- {self._natural(-n)})"

    def _print_int(self, x: int) -> str:
        return self._print_Integer(sp.Integer(x))

    def _print_Rational(self, x: sp.Rational) -> str:
        if x.q == 1:
            return self._print_Integer(sp.Integer(x.p))
        text = f"(/ {self._natural(abs(int(x.p)))} {self._natural(int(x.q))})"
        return text if x.p > 0 else f"(- {text})"

    def _print_Float(self, x: sp.Float) -> str:
        raise InputError("smt export", f"inexact constant {x} in a condition", "model parameters must enter the conditions as exact Rationals")

    def _print_float(self, x: float) -> str:
        return self._print_Rational(sp.Rational(x))

    def _print_NumberSymbol(self, x) -> str:
        raise InputError("smt export", f"the constant {x} has no exact SMT-LIB form", "write the condition without it")

    # arithmetic ------------------------------------------------------------------------------
    def _print_Mul(self, e: sp.Mul) -> str:
        coeff, rest = e.as_coeff_Mul()
        if coeff.is_negative:
            return f"(- {self._print(-coeff * rest)})"
        numer, denom = [], []
        for arg in e.as_ordered_factors():
            if arg.is_Pow and arg.exp.is_negative and self.dialect == "dreal":
                denom.append(sp.Pow(arg.base, -arg.exp))
            else:
                numer.append(arg)
        top = self._s_expr("*", numer) if len(numer) > 1 else (self._print(numer[0]) if numer else "1")
        if denom:
            bottom = self._s_expr("*", denom) if len(denom) > 1 else self._print(denom[0])
            return f"(/ {top} {bottom})"
        return top

    def _print_Add(self, e: sp.Add) -> str:
        return self._s_expr("+", e.as_ordered_terms())

    def _print_Pow(self, e: sp.Pow) -> str:
        base, exponent = e.args
        if exponent.is_Integer and exponent > 0:
            n = int(exponent)
            if n == 1:
                return self._print(base)
            if self.dialect == "dreal":
                return f"(^ {self._print(base)} {n})"
            return self._s_expr("*", [base] * n)
        if self.dialect == "dreal":
            if exponent.is_negative:
                return f"(/ 1 {self._print(sp.Pow(base, -exponent))})"
            if exponent == sp.Rational(1, 2):
                return f"(sqrt {self._print(base)})"
            return f"(^ {self._print(base)} {self._print(exponent)})"
        raise InputError("smt export", f"the power {e} is not polynomial", "export with dialect='dreal'")

    def _print_Min(self, e) -> str:
        return self._nest("min", e.args)

    def _print_Max(self, e) -> str:
        return self._nest("max", e.args)

    def _nest(self, op: str, args) -> str:
        if self.dialect != "dreal":
            raise InputError("smt export", f"{op} is not standard SMT-LIB arithmetic", "export with dialect='dreal'")
        text = self._print(args[0])
        for a in args[1:]:
            text = f"({op} {text} {self._print(a)})"
        return text

    def _print_Symbol(self, x: sp.Symbol) -> str:
        if not self._is_legal_name(x.name):
            raise InputError("smt export", f"variable name {x.name!r} is not a simple SMT-LIB symbol")
        return x.name

    def _print_Function(self, e):
        if type(e) not in self._known_functions:
            name = type(e).__name__
            fix = "export with dialect='dreal'" if self.dialect == "smtlib" else "dReal has no such function"
            raise InputError("smt export", f"function {name} has no {self.dialect} SMT-LIB form", fix)
        return super()._print_Function(e)


def smt_expr(expr: sp.Expr, dialect: str = "smtlib") -> str:
    """One SymPy expression as an SMT-LIB term of ``dialect`` (exact constants)."""
    return GebcSMTLibPrinter(dialect).doprint(sp.sympify(expr))


@dataclass(frozen=True)
class SmtQuery:
    """An exported query: ``text`` asserts ``region and body < 0``.

    ``variables``: the declared reals, in order; ``body``: the condition over them (SymPy);
    ``auxiliaries``: auxiliary variable -> the expression it stands for (over the other
    variables: ``Abs(...)``, ``sqrt(k)``); the body with auxiliaries substituted is the
    condition (with ``cos_theta``, ``sin_theta`` for cos, sin of theta in the standard dialect).
    """

    dialect: str
    condition: str
    variables: tuple[sp.Symbol, ...]
    body: sp.Expr
    auxiliaries: dict = field(default_factory=dict)
    text: str = ""


# rigorous outward-rounded bounds of cos/sin over [a, b] (exact rationals) -----------------------
def _raw_rational(raw) -> sp.Rational:
    """The exact value of an mpmath raw mpf tuple (sign, man, exp, bc)."""
    sign, man, exp, _ = raw
    value = sp.Integer(man) * sp.Integer(2) ** exp if exp >= 0 else sp.Rational(man, 2**-exp)
    return -value if sign else value


def _enclose(func: str, x: float) -> tuple[sp.Rational, sp.Rational]:
    """Exact rational [lo, hi] containing func(x) (mpmath interval arithmetic, 80 bits)."""
    iv = mpmath.iv
    old = iv.prec
    iv.prec = 80
    try:
        lo, hi = getattr(iv, func)(iv.mpf(x))._mpi_
    finally:
        iv.prec = old
    lo, hi = _raw_rational(lo), _raw_rational(hi)
    assert lo <= hi
    # outward to a grid of 2^-GRID_BITS: small exact numbers keep the solvers fast
    scale = sp.Integer(2) ** GRID_BITS
    return sp.floor(lo * scale) / scale, sp.ceiling(hi * scale) / scale


def trig_bounds(a: float, b: float) -> tuple[tuple[sp.Rational, sp.Rational], tuple[sp.Rational, sp.Rational]]:
    """Exact rational enclosures ([c_lo, c_hi], [s_lo, s_hi]) of (cos, sin) over [a, b] in [0, pi).

    Rounded outward, so {(cos t, sin t): t in [a, b]} lies inside the box; with
    ``c^2 + s^2 = 1, s >= 0`` the exported arc contains [a, b].
    """
    cos_b, cos_a = _enclose("cos", b), _enclose("cos", a)
    sin_a, sin_b = _enclose("sin", a), _enclose("sin", b)
    c_lo, c_hi = max(cos_b[0], sp.Integer(-1)), min(cos_a[1], sp.Integer(1))
    s_lo = max(min(sin_a[0], sin_b[0]), sp.Integer(0))
    # sin is concave on [0, pi]: its maximum is at an endpoint unless pi/2 lies in [a, b]
    s_hi = sp.Integer(1) if (a <= 1.5708 and b >= 1.5707) else min(max(sin_a[1], sin_b[1]), sp.Integer(1))
    return (c_lo, c_hi), (s_lo, s_hi)


def _enclose_constant(value: sp.Expr) -> tuple[sp.Rational, sp.Rational]:
    """Exact rationals around a constant expression, from gebc's outward-rounded intervals."""
    from ..evaluators import Program
    from .. import intervals

    (iv,) = Program([value], []).run(intervals, [])
    return sp.Rational(float(iv.lo)), sp.Rational(float(iv.hi))


# polynomial form for the standard dialect -------------------------------------------------------
class _Polynomializer:
    def __init__(self, controller: str, condition: str):
        self.controller, self.condition = controller, condition
        self.aux: dict[sp.Symbol, sp.Expr] = {}
        self._names: dict[sp.Expr, sp.Symbol] = {}
        self.offending: set[str] = set()

    def _new(self, prefix: str, meaning: sp.Expr) -> sp.Symbol:
        if meaning not in self._names:
            sym = sp.Symbol(f"{prefix}{len(self._names) + 1}", real=True)
            self._names[meaning] = sym
            self.aux[sym] = meaning
        return self._names[meaning]

    def walk(self, e: sp.Expr) -> sp.Expr:
        if e.is_Symbol:
            if e == THETA:
                self.offending.add("theta outside cos/sin")
            return e
        if e.is_Rational:
            return e
        if not e.free_symbols:
            # a transcendental constant (cos(alpha) of a tilt or pointing barrier, pi): a fresh
            # variable bounded by a rigorous enclosure. unsat then holds for the true value too;
            # a model is a candidate only (backends re-check it rigorously)
            return self._new("const_aux", e)
        if isinstance(e, (sp.Add, sp.Mul)):
            return e.func(*[self.walk(a) for a in e.args])
        if isinstance(e, sp.Pow):
            base, exponent = e.args
            if exponent.is_Integer and exponent > 0:
                return sp.Pow(self.walk(base), exponent)
            if base.is_Rational and base > 0 and exponent == sp.Rational(1, 2):
                return self._new("sqrt_aux", e)
            if base.is_Rational and base > 0 and exponent == -sp.Rational(1, 2):
                return self._new("sqrt_aux", sp.Pow(base, sp.Rational(1, 2), evaluate=False)) / base  # 1/sqrt(k) = sqrt(k)/k
            self.offending.add(f"the power {e}")
            return e
        if isinstance(e, sp.Abs):
            inner = self.walk(e.args[0])
            return self._new("abs_aux", sp.Abs(inner))
        self.offending.add(type(e).__name__)
        return e


def _polynomial_body(conditions: Conditions, condition: str) -> tuple[sp.Expr, dict]:
    expr = _state_expression(conditions, condition)
    expr = expr.xreplace({sp.cos(THETA): COS_THETA, sp.sin(THETA): SIN_THETA})
    walker = _Polynomializer(conditions.controller.name, condition)
    body = walker.walk(expr)
    if not walker.offending and any(a.is_Pow and a.exp.is_negative for a in body.atoms(sp.Pow)):
        walker.offending.add("division")
    if walker.offending:
        what = ", ".join(sorted(walker.offending))
        raise InputError(
            f"controller '{conditions.controller.name}'",
            f"condition {condition} is not polynomial in (cos theta, sin theta, xi, Omega) (it contains {what}), "
            "so it has no standard QF_NRA SMT-LIB form",
            "use the dreal dialect (export_smt(..., dialect='dreal')) or the dReal backend",
        )
    return body, walker.aux


def _state_expression(conditions: Conditions, condition: str) -> sp.Expr:
    if condition not in CONDITION_NAMES:
        raise InputError("condition", f"unknown condition {condition!r}", f"choose one of {CONDITION_NAMES}")
    expr = conditions.expressions(THETA, XI, OMEGA, sum(w**2 for w in OMEGA))[condition]
    # a float literal in a user law (``0.5 * W[0]``) is its exact binary value, as everywhere in gebc
    return expr.xreplace({f: sp.Rational(f) for f in expr.atoms(sp.Float)})


# script assembly --------------------------------------------------------------------------------
def smt_query(conditions: Conditions, region, *, condition: str = "y2", dialect: str = "smtlib") -> SmtQuery:
    """The exported negated query with its SymPy body (see :class:`SmtQuery`)."""
    if dialect not in DIALECTS:
        raise InputError("dialect", f"unknown SMT dialect {dialect!r}", f"choose one of {DIALECTS}")
    p = GebcSMTLibPrinter(dialect)
    pr = p.doprint
    q = sp.Rational
    va, vb = q(region.omega_lo), q(region.omega_hi)
    lines = [
        f"; gebc: negation of `{condition} >= 0` for controller '{conditions.controller.name}'",
        f"; region theta in [{region.theta_lo!r}, {region.theta_hi!r}], |Omega| in [{region.omega_lo!r}, {region.omega_hi!r}], unit xi",
        "; sat = counterexample exists (refuted), unsat = verified",
    ]
    if dialect == "dreal":
        lines.append("; dialect: dReal 4")
        body, aux = _state_expression(conditions, condition), {}
        variables: tuple[sp.Symbol, ...] = STATE_SYMBOLS
        bounds = [(THETA, q(region.theta_lo), q(region.theta_hi))]
        extra: list[str] = []
    else:
        lines.append("; dialect: standard SMT-LIB 2 (QF_NRA); cos_theta, sin_theta stand for cos, sin of theta, bounds rounded outward")
        body, aux = _polynomial_body(conditions, condition)
        variables = STANDARD_SYMBOLS + tuple(aux)
        (c_lo, c_hi), (s_lo, s_hi) = trig_bounds(region.theta_lo, region.theta_hi)
        bounds = [(COS_THETA, c_lo, c_hi), (SIN_THETA, s_lo, s_hi)]
        extra = [f"(assert (= {pr(COS_THETA**2 + SIN_THETA**2)} 1))"]
        for sym, meaning in aux.items():
            if isinstance(meaning, sp.Abs):
                extra.append(f"(assert (>= {sym.name} 0))")
                extra.append(f"(assert (= {pr(sym**2)} {pr(meaning.args[0] ** 2)}))")
            elif sym.name.startswith("const_aux"):
                lo, hi = _enclose_constant(meaning)
                extra.append(f"; {sym.name} = {meaning} (enclosed, rounded outward)")
                extra.append(f"(assert (<= {pr(lo)} {sym.name}))")
                extra.append(f"(assert (<= {sym.name} {pr(hi)}))")
            else:  # sqrt of a positive rational
                extra.append(f"(assert (>= {sym.name} 0))")
                extra.append(f"(assert (= {pr(sym**2)} {pr(meaning.args[0])}))")
    bounds += [(x, sp.Integer(-1), sp.Integer(1)) for x in XI]
    bounds += [(w, -vb, vb) for w in OMEGA]
    lines.append("(set-logic QF_NRA)")
    lines += [f"(declare-fun {v.name} () Real)" for v in variables]
    for v, lo, hi in bounds:
        lines.append(f"(assert (<= {pr(lo)} {v.name}))")
        lines.append(f"(assert (<= {v.name} {pr(hi)}))")
    lines += extra
    lines.append(f"(assert (= {pr(sum(x**2 for x in XI))} 1))")
    omega_sq = sum(w**2 for w in OMEGA)
    if va > 0:
        lines.append(f"(assert (<= {pr(va**2)} {pr(omega_sq)}))")
    lines.append(f"(assert (<= {pr(omega_sq)} {pr(vb**2)}))")
    lines.append(f"; the negated condition {condition} < 0 (always the last assertion)")
    lines.append(f"(assert (< {pr(body)} 0))")
    lines.append("(check-sat)")
    lines.append("(exit)")
    return SmtQuery(dialect, condition, variables, body, dict(aux), "\n".join(lines) + "\n")


def export_smt(conditions: Conditions, region, *, condition: str = "y2", dialect: str = "smtlib") -> str:
    """SMT-LIB2 script asserting the negation of ``condition >= 0`` over ``region``.

    sat = a counterexample exists, unsat = verified. ``dialect``: ``"smtlib"`` (standard
    QF_NRA over cos/sin of theta; raises :class:`~gebc.errors.InputError` for conditions that
    are not polynomial there, e.g. Euler-angle PD) or ``"dreal"`` (dReal 4, any condition).
    """
    return smt_query(conditions, region, condition=condition, dialect=dialect).text


def write_smt(conditions: Conditions, region, path: str | Path, *, condition: str = "y2", dialect: str = "smtlib") -> Path:
    """Write :func:`export_smt`'s script to ``path`` (returned)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(export_smt(conditions, region, condition=condition, dialect=dialect))
    return path
