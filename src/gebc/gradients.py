"""Forward-mode automatic differentiation over :mod:`gebc.intervals`.

A :class:`Gradient` carries ``value`` (an Interval of shape ``S``) and
``grad`` (an Interval of shape ``S + (n,)``), an enclosure of the gradient
with respect to the ``n`` independent variables over the whole box.

The module exposes the same function names as :mod:`gebc.intervals`
(``add sub mul div neg pow_int sqr sqrt abs_ sin cos asin acos atan atan2 exp
log const where`` and ``PI``), so a generic interpreter can evaluate one
expression tree with either namespace.  Functions dispatch: if any argument is
a Gradient the chain rule is applied, otherwise the Interval function is used.
The ``value`` part is always exactly the plain Interval result.

Soundness notes
---------------
* ``abs_`` uses the sign interval ([-1, 1] when the argument straddles 0),
  i.e. an enclosure of Clarke's generalised gradient; abs is Lipschitz so the
  mean-value form remains valid.
* ``atan2`` is discontinuous across the cut {x <= 0, y = 0}; on boxes touching
  it the gradient is set to the entire line, so the mean-value form degrades
  to [-inf, inf] instead of becoming unsound.
* ``where`` selects per element; the caller must ensure the selected branch is
  the function on the *whole* element box (otherwise the gradient of a
  piecewise function across the switch is not captured).
"""

from __future__ import annotations

import numpy as np

from . import intervals as iv
from .intervals import Interval, PI, const  # noqa: F401  (re-exported)

__all__ = [
    "Gradient", "PI", "const", "add", "sub", "mul", "div", "neg", "pow_int",
    "sqr", "sqrt", "abs_", "sin", "cos", "asin", "acos", "atan", "atan2",
    "exp", "log", "where",
]


def _col(u: Interval) -> Interval:
    """Append a length-1 trailing axis so u scales a gradient S + (n,)."""
    return Interval(u.lo[..., None], u.hi[..., None])


class Gradient:
    """Interval value with an interval enclosure of its gradient."""

    __slots__ = ("value", "grad")
    __array_ufunc__ = None
    _gebc_priority = 1      # Interval operators defer to Gradient

    def __init__(self, value, grad):
        value = iv._iv(value)
        grad = iv._iv(grad)
        n = grad.shape[-1]
        shape = np.broadcast_shapes(value.shape, grad.shape[:-1])
        if value.shape != shape:
            value = Interval(np.broadcast_to(value.lo, shape),
                             np.broadcast_to(value.hi, shape))
        if grad.shape != shape + (n,):
            grad = Interval(np.broadcast_to(grad.lo, shape + (n,)),
                            np.broadcast_to(grad.hi, shape + (n,)))
        self.value = value
        self.grad = grad

    @classmethod
    def variables(cls, box_lo, box_hi):
        """Independent variables of boxes (m, n): list of n Gradients, value shape (m,)."""
        box_lo = np.asarray(box_lo, dtype=np.float64)
        box_hi = np.asarray(box_hi, dtype=np.float64)
        m, n = box_lo.shape
        out = []
        for i in range(n):
            e = np.zeros((m, n))
            e[:, i] = 1.0
            out.append(cls(Interval(box_lo[:, i], box_hi[:, i]), Interval(e)))
        return out

    @property
    def shape(self):
        return self.value.shape

    @property
    def nvars(self):
        return self.grad.shape[-1]

    def __getitem__(self, idx):
        return Gradient(self.value[idx],
                        Interval(self.grad.lo[idx], self.grad.hi[idx]))

    def __len__(self):
        return len(self.value)

    def __repr__(self):
        return f"Gradient(value={self.value!r}, grad={self.grad!r})"

    def __add__(self, o):
        return add(self, o)

    def __radd__(self, o):
        return add(o, self)

    def __sub__(self, o):
        return sub(self, o)

    def __rsub__(self, o):
        return sub(o, self)

    def __mul__(self, o):
        return mul(self, o)

    def __rmul__(self, o):
        return mul(o, self)

    def __truediv__(self, o):
        return div(self, o)

    def __rtruediv__(self, o):
        return div(o, self)

    def __neg__(self):
        return neg(self)

    def __pos__(self):
        return self

    def __pow__(self, n):
        return pow_int(self, n)

    def __abs__(self):
        return abs_(self)


def _isg(x):
    return isinstance(x, Gradient)


def _val(x) -> Interval:
    return x.value if isinstance(x, Gradient) else iv._iv(x)


def _chain(u: Gradient, value: Interval, dfdu: Interval) -> Gradient:
    """Gradient of f(u) given value f(u) and an enclosure of f'(u)."""
    return Gradient(value, iv.mul(_col(dfdu), u.grad))


def _entire_where(mask, g: Interval) -> Interval:
    m = np.asarray(mask, dtype=bool)[..., None]
    return Interval(np.where(m, -np.inf, g.lo), np.where(m, np.inf, g.hi))


# --------------------------------------------------------------------------
# arithmetic
# --------------------------------------------------------------------------
def add(a, b):
    """a + b (chain rule if either is a Gradient)."""
    if not (_isg(a) or _isg(b)):
        return iv.add(a, b)
    v = iv.add(_val(a), _val(b))
    if _isg(a) and _isg(b):
        return Gradient(v, iv.add(a.grad, b.grad))
    return Gradient(v, a.grad if _isg(a) else b.grad)


def sub(a, b):
    """a - b (chain rule if either is a Gradient)."""
    if not (_isg(a) or _isg(b)):
        return iv.sub(a, b)
    v = iv.sub(_val(a), _val(b))
    if _isg(a) and _isg(b):
        return Gradient(v, iv.sub(a.grad, b.grad))
    return Gradient(v, a.grad if _isg(a) else iv.neg(b.grad))


def neg(a):
    """-a."""
    if not _isg(a):
        return iv.neg(a)
    return Gradient(iv.neg(a.value), iv.neg(a.grad))


def mul(a, b):
    """a * b with the product rule."""
    if not (_isg(a) or _isg(b)):
        return iv.mul(a, b)
    u, w = _val(a), _val(b)
    v = iv.mul(u, w)
    if _isg(a) and _isg(b):
        g = iv.add(iv.mul(_col(w), a.grad), iv.mul(_col(u), b.grad))
    elif _isg(a):
        g = iv.mul(_col(w), a.grad)
    else:
        g = iv.mul(_col(u), b.grad)
    return Gradient(v, g)


def div(a, b):
    """a / b with the quotient rule: (a' - (a/b) b') / b."""
    if not (_isg(a) or _isg(b)):
        return iv.div(a, b)
    u, w = _val(a), _val(b)
    q = iv.div(u, w)
    if _isg(a) and _isg(b):
        g = iv.div(iv.sub(a.grad, iv.mul(_col(q), b.grad)), _col(w))
    elif _isg(a):
        g = iv.div(a.grad, _col(w))
    else:
        g = iv.div(iv.neg(iv.mul(_col(q), b.grad)), _col(w))
    return Gradient(q, g)


def pow_int(x, n):
    """x**n for integer n: d = n x^(n-1) dx."""
    if not _isg(x):
        return iv.pow_int(x, n)
    v = iv.pow_int(x.value, n)
    if isinstance(n, float) and n.is_integer():
        n = int(n)
    n = int(n)
    if n == 0:
        return Gradient(v, Interval(np.zeros(x.grad.shape)))
    d = iv.mul(iv.const(n), iv.pow_int(x.value, n - 1))
    return _chain(x, v, d)


def sqr(x):
    """x**2."""
    return pow_int(x, 2)


# --------------------------------------------------------------------------
# elementary functions
# --------------------------------------------------------------------------
def sqrt(x):
    """sqrt(x): d = dx / (2 sqrt(x))."""
    if not _isg(x):
        return iv.sqrt(x)
    s = iv.sqrt(x.value)
    return _chain(x, s, iv.div(1.0, iv.mul(2.0, s)))


def abs_(x):
    """|x|: d = sign-interval(x) dx."""
    if not _isg(x):
        return iv.abs_(x)
    u = x.value
    slo = np.where(u.lo >= 0, 1.0, -1.0)
    shi = np.where(u.hi <= 0, -1.0, 1.0)
    nanm = iv._any_nan(u)
    sgn = Interval(np.where(nanm, np.nan, slo), np.where(nanm, np.nan, shi))
    return _chain(x, iv.abs_(u), sgn)


def sin(x):
    """sin(x): d = cos(x) dx."""
    if not _isg(x):
        return iv.sin(x)
    return _chain(x, iv.sin(x.value), iv.cos(x.value))


def cos(x):
    """cos(x): d = -sin(x) dx."""
    if not _isg(x):
        return iv.cos(x)
    return _chain(x, iv.cos(x.value), iv.neg(iv.sin(x.value)))


def exp(x):
    """exp(x): d = exp(x) dx."""
    if not _isg(x):
        return iv.exp(x)
    e = iv.exp(x.value)
    return _chain(x, e, e)


def log(x):
    """log(x): d = dx / x."""
    if not _isg(x):
        return iv.log(x)
    u = x.value
    # domain precondition x > 0: clip the argument of the derivative too
    uc = Interval(np.maximum(u.lo, 0.0), u.hi)
    return _chain(x, iv.log(u), iv.div(1.0, uc))


def _unit_clip(u: Interval) -> Interval:
    # domain precondition |x| <= 1 (matches iv.asin / iv.acos)
    return Interval(np.maximum(u.lo, -1.0), np.minimum(u.hi, 1.0))


def asin(x):
    """asin(x): d = dx / sqrt(1 - x^2)."""
    if not _isg(x):
        return iv.asin(x)
    uc = _unit_clip(x.value)
    d = iv.div(1.0, iv.sqrt(iv.sub(1.0, iv.sqr(uc))))
    return _chain(x, iv.asin(x.value), d)


def acos(x):
    """acos(x): d = -dx / sqrt(1 - x^2)."""
    if not _isg(x):
        return iv.acos(x)
    uc = _unit_clip(x.value)
    d = iv.div(-1.0, iv.sqrt(iv.sub(1.0, iv.sqr(uc))))
    return _chain(x, iv.acos(x.value), d)


def atan(x):
    """atan(x): d = dx / (1 + x^2)."""
    if not _isg(x):
        return iv.atan(x)
    d = iv.div(1.0, iv.add(1.0, iv.sqr(x.value)))
    return _chain(x, iv.atan(x.value), d)


def atan2(y, x):
    """atan2(y, x): d = (x dy - y dx) / (x^2 + y^2); entire gradient on boxes touching the cut."""
    if not (_isg(y) or _isg(x)):
        return iv.atan2(y, x)
    yv, xv = _val(y), _val(x)
    v = iv.atan2(yv, xv)
    r2 = iv.add(iv.sqr(xv), iv.sqr(yv))
    if _isg(y) and _isg(x):
        num = iv.sub(iv.mul(_col(xv), y.grad), iv.mul(_col(yv), x.grad))
    elif _isg(y):
        num = iv.mul(_col(xv), y.grad)
    else:
        num = iv.neg(iv.mul(_col(yv), x.grad))
    g = iv.div(num, _col(r2))
    g = Gradient(v, g).grad            # broadcast to value shape + (n,)
    g = _entire_where(iv.atan2_cut(yv, xv) & np.ones(v.shape, dtype=bool), g)
    return Gradient(v, g)


def where(mask, a, b):
    """Elementwise select a where mask else b (per-element branch choice)."""
    if not (_isg(a) or _isg(b)):
        return iv.where(mask, a, b)
    n = a.nvars if _isg(a) else b.nvars
    va, vb = _val(a), _val(b)
    v = iv.where(mask, va, vb)
    ga = a.grad if _isg(a) else Interval(np.zeros(va.shape + (n,)))
    gb = b.grad if _isg(b) else Interval(np.zeros(vb.shape + (n,)))
    m = np.asarray(mask, dtype=bool)[..., None]
    return Gradient(v, Interval(np.where(m, ga.lo, gb.lo), np.where(m, ga.hi, gb.hi)))
