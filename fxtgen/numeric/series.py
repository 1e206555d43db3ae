"""Truncated Taylor series with numpy coefficients (docs/control-law.md section 3).

A :class:`Series` stands for q(t0 + tau) = sum_k c_k tau^k, c_k = q^(k)(t0) / k!, with its own
arithmetic (no finite differences, no CasADi); the functions below extend it order by order.
The numpy reference (:mod:`fxtgen.reference`) and every numpy-side check are built on it.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike


class Series:
    """Truncated Taylor series: coefficient k is q^(k)(t0)/k!, k = 0..len-1.

    A series is the list ``co`` of its coefficients c_0, c_1, ..: plain floats, or arrays over
    a batch (the RBF centres, the Gauss-Legendre nodes of the exact coupling, the samples of
    :meth:`fxtgen.reference.Reference.evaluate_batch`, which is always the last batch axis), so
    that every recurrence below is written once, order by order, for both. ``c`` is the same as
    a numpy array (batch axes first, the coefficient axis last), made when asked for. A choice
    made on the values (:func:`branch`) is made per row of the batch.

    Binary operations keep the shorter length of their operands. A plain number (or an array
    over the batch) in an operation stands for its constant series (c_0 = the number, the other
    coefficients 0): + and - with a number change c_0 only, * and / scale every coefficient,
    which is exactly what the constant series would give.
    """

    __slots__ = ("co", "_c")
    __array_priority__ = 1000  # ndarray (op) Series defers to Series

    def __init__(self, coeffs: ArrayLike) -> None:
        c = np.array(coeffs, dtype=float)
        c = c.reshape(1) if c.ndim == 0 else c
        self.co: list = c.tolist() if c.ndim == 1 else list(np.moveaxis(c, -1, 0))
        self._c: np.ndarray | None = c

    @classmethod
    def _of(cls, co: list) -> Series:
        """The series with coefficient list ``co`` (taken as it is; internal)."""
        s = object.__new__(cls)
        s.co = co
        s._c = None
        return s

    @property
    def c(self) -> np.ndarray:
        """The coefficients as an array, ``c[..., k]`` = c_k."""
        if self._c is None:
            shape = self._batch_shape()
            if shape is None:
                self._c = np.array(self.co, dtype=float)
            else:
                self._c = np.empty(shape + (len(self.co),))
                for k, x in enumerate(self.co):
                    self._c[..., k] = x  # a number is the same for the whole batch
        return self._c

    def _batch_shape(self) -> tuple | None:
        return next((x.shape for x in self.co if isinstance(x, np.ndarray) and x.ndim), None)

    @property
    def batched(self) -> bool:
        return self._batch_shape() is not None

    @staticmethod
    def constant(value: float, length: int) -> Series:
        return Series._of([_number(value)] + [0.0] * (length - 1))

    @staticmethod
    def variable(value: float, length: int) -> Series:
        """The series of the time itself: t0 + tau."""
        return Series._of(([_number(value), 1.0] + [0.0] * (length - 2))[:length])

    def __len__(self) -> int:
        return len(self.co)

    @property
    def value(self):
        return self.co[0]

    def derivatives(self) -> np.ndarray:
        """q, q', q'', ... (not normalised: c_k k!)."""
        return self.c * _factorials(len(self))

    def truncate(self, length: int) -> Series:
        return Series._of(self.co[:length])

    def deriv(self) -> Series:
        """The series of q' (one coefficient shorter)."""
        return Series._of([x * k for k, x in enumerate(self.co[1:], start=1)])

    def integral(self, value: float) -> Series:
        """The series of value + integral_0^tau q (one coefficient longer)."""
        return Series._of([value] + [x / k for k, x in enumerate(self.co, start=1)])

    def is_constant(self) -> bool:
        return not any(np.any(x) for x in self.co[1:])

    def __repr__(self) -> str:
        return f"Series({self.c!r})"

    # arithmetic ------------------------------------------------------------------------------
    def __neg__(self) -> Series:
        return Series._of([-x for x in self.co])

    def __add__(self, other) -> Series:
        if isinstance(other, Series):
            return Series._of([x + y for x, y in zip(self.co, other.co, strict=False)])
        co = self.co.copy()
        co[0] = co[0] + _number(other)
        return Series._of(co)

    __radd__ = __add__

    def __sub__(self, other) -> Series:
        if isinstance(other, Series):
            return Series._of([x - y for x, y in zip(self.co, other.co, strict=False)])
        co = self.co.copy()
        co[0] = co[0] - _number(other)
        return Series._of(co)

    def __rsub__(self, other) -> Series:  # other - self, other a number
        co = [-x for x in self.co]
        co[0] = co[0] + _number(other)
        return Series._of(co)

    def __mul__(self, other) -> Series:
        if isinstance(other, Series):
            return Series._of(cauchy(self.co, other.co, min(len(self.co), len(other.co))))
        v = _number(other)
        return Series._of([x * v for x in self.co])

    __rmul__ = __mul__

    def __truediv__(self, other) -> Series:
        if isinstance(other, Series):
            return _divide(self, other)
        v = _number(other)
        return Series._of([numpy_div(x, v) for x in self.co])

    def __rtruediv__(self, other) -> Series:  # other / self, other a number
        return _divide(Series.constant(_number(other), len(self)), self)

    def __pow__(self, other) -> Series:
        if isinstance(other, Series):
            if not other.batched and other.is_constant():
                return _pow_const(self, float(other.co[0]))
            return exp(other * log(self))
        return _pow_const(self, float(other))

    def __rpow__(self, other) -> Series:
        return exp(self * math.log(float(other)))


@functools.cache
def _factorials(n: int) -> np.ndarray:
    return np.array([math.factorial(k) for k in range(n)], dtype=float)


def numpy_div(x, d):
    """x / d by numpy's rules: inf or nan for d = 0, where Python floats would raise."""
    try:
        return x / d
    except ZeroDivisionError:
        return np.float64(x) / d


def plain(x):
    """A numpy scalar as the Python float of the same value (cheaper arithmetic); arrays and
    floats as they are."""
    return float(x) if isinstance(x, np.floating) else x


def _number(x):
    """A number operand: a Python float, or an array over the batch as it is."""
    return x if isinstance(x, np.ndarray) and x.ndim else float(x)


def select(cond, a: Series, b: Series) -> Series:
    """a in the rows where ``cond``, else b (of the shorter length): the same values, row by
    row, as evaluating each row alone."""
    n = min(len(a), len(b))
    return Series._of([np.where(cond, x, y) for x, y in zip(a.co[:n], b.co[:n], strict=True)])


def branch(cond, then: Callable[[], Series], other: Callable[[], Series]) -> Series:
    """``then()`` where ``cond`` holds, else ``other()``: ``cond`` is a bool, or an array of
    bools over the batch (then each branch is computed where some row takes it, and the rows
    are put together by :func:`select`)."""
    if np.ndim(cond) == 0:
        return then() if cond else other()
    if cond.all():
        return then()
    if not cond.any():
        return other()
    return select(cond, then(), other())


def constant_rows(s: Series):
    """Whether s is constant (every coefficient k >= 1 zero): a bool, or per row of the batch."""
    if not s.batched:
        return s.is_constant()
    return functools.reduce(np.logical_and, [np.equal(x, 0.0) for x in s.co[1:]], True)


def cauchy(a: list, b: list, n: int) -> list:
    """Coefficients 0..n-1 of the product: sum_{j=0..k} a_j b_{k-j}."""
    out = []
    for k in range(n):
        acc = 0.0
        for j in range(k + 1):
            acc = acc + a[j] * b[k - j]
        out.append(acc)
    return out


def horner(coeffs, x: Series) -> Series:
    """sum_m coeffs[m] x^m by Horner's rule, as ``p = p * x + coeffs[m]`` from the constant
    series of the last coefficient (coefficient lists only, no intermediate Series)."""
    n = len(x)
    p = [float(coeffs[-1])] + [0.0] * (n - 1)
    for cm in coeffs[-2::-1]:
        p = cauchy(p, x.co, n)
        p[0] = p[0] + float(cm)
    return Series._of(p)


def _divide(a: Series, b: Series) -> Series:
    # y = a / b  <=>  b y = a:  y_k = (a_k - sum_{j=1..k} b_j y_{k-j}) / b_0
    n = min(len(a), len(b))
    ac, bc = a.co, b.co
    b0 = bc[0]
    y: list = []
    for k in range(n):
        acc = 0.0
        for j in range(1, k + 1):
            acc = acc + bc[j] * y[k - j]
        y.append(numpy_div(ac[k] - acc, b0))
    return Series._of(y)


def int_power(base, m: int):
    """base^m for an integer m >= 1 by repeated squaring (Series or plain numbers)."""
    result = None
    while True:
        if m & 1:
            result = base if result is None else result * base
        m >>= 1
        if not m:
            return result
        base = base * base


def is_small_integer(a: float) -> bool:
    return a == round(a) and abs(a) <= 64


def _pow_const(u: Series, a: float) -> Series:
    """u^a for a constant exponent a."""
    if is_small_integer(a):  # integer power: repeated squaring (any sign of u)
        m = abs(int(round(a)))
        result = int_power(u, m) if m else Series.constant(1.0, len(u))
        return result if a >= 0 else 1.0 / result
    # y = u^a  <=>  u y' = a y u':  y_k = sum_{j=1..k} (a j - (k - j)) u_j y_{k-j} / (k u_0)
    c = u.co
    y = [plain(np.power(c[0], a))]
    for k in range(1, len(u)):
        acc = 0.0
        for j in range(1, k + 1):
            acc = acc + (a * j - (k - j)) * c[j] * y[k - j]
        y.append(numpy_div(acc, k * c[0]))
    return Series._of(y)


def _by_chain_rule(u: Series, value, gprime) -> Series:
    """y(u) from y(u0) = value and y' = g(u) u', g given as a function of the series u."""
    if len(u) == 1:
        return Series._of([value])
    ut = u.truncate(len(u) - 1)  # g is multiplied by u' (one shorter)
    return (gprime(ut) * u.deriv()).integral(value)


def exp(u: Series) -> Series:
    # y' = y u':  y_k = sum_{j=1..k} j u_j y_{k-j} / k
    c = u.co
    y = [plain(np.exp(c[0]))]
    for k in range(1, len(u)):
        acc = 0.0
        for j in range(1, k + 1):
            acc = acc + j * c[j] * y[k - j]
        y.append(acc / k)
    return Series._of(y)


def _sincos(u: Series, hyperbolic: bool) -> tuple[Series, Series]:
    # s' = c u', c' = -s u' (trigonometric) or +s u' (hyperbolic)
    c = u.co
    s = [plain(np.sinh(c[0]) if hyperbolic else np.sin(c[0]))]
    co = [plain(np.cosh(c[0]) if hyperbolic else np.cos(c[0]))]
    sgn = 1.0 if hyperbolic else -1.0
    for k in range(1, len(u)):
        acc_s = acc_c = 0.0
        for j in range(1, k + 1):
            acc_s = acc_s + j * c[j] * co[k - j]
        s.append(acc_s / k)
        for j in range(1, k + 1):
            acc_c = acc_c + j * c[j] * s[k - j]
        co.append(sgn * acc_c / k)
    return Series._of(s), Series._of(co)


def sin(u: Series) -> Series:
    return _sincos(u, False)[0]


def cos(u: Series) -> Series:
    return _sincos(u, False)[1]


def tan(u: Series) -> Series:
    s, c = _sincos(u, False)
    return s / c


def sinh(u: Series) -> Series:
    return _sincos(u, True)[0]


def cosh(u: Series) -> Series:
    return _sincos(u, True)[1]


def tanh(u: Series) -> Series:
    # y' = (1 - y^2) u', built order by order (no overflow for large |u|)
    c = u.co
    y = [plain(np.tanh(c[0]))]
    g = []  # g = 1 - y^2
    for k in range(1, len(u)):
        m = k - 1
        acc = 0.0
        for q in range(m + 1):
            acc = acc + y[q] * y[m - q]
        g.append((1.0 if m == 0 else 0.0) - acc)
        acc = 0.0
        for j in range(1, k + 1):
            acc = acc + j * c[j] * g[k - j]
        y.append(acc / k)
    return Series._of(y)


def sqrt(u: Series) -> Series:
    # y^2 = u:  y_k = (u_k - sum_{j=1..k-1} y_j y_{k-j}) / (2 y_0)
    c = u.co
    y = [plain(np.sqrt(c[0]))]
    for k in range(1, len(u)):
        acc = 0.0
        for j in range(1, k):
            acc = acc + y[j] * y[k - j]
        y.append(numpy_div(c[k] - acc, 2.0 * y[0]))
    return Series._of(y)


def log(u: Series) -> Series:
    return _by_chain_rule(u, np.log(u.value), lambda v: 1.0 / v)


def atanh(u: Series) -> Series:
    return _by_chain_rule(u, np.arctanh(u.value), lambda v: 1.0 / (1.0 - v * v))


def asin(u: Series) -> Series:
    return _by_chain_rule(u, np.arcsin(u.value), lambda v: 1.0 / sqrt(1.0 - v * v))


def acos(u: Series) -> Series:
    return _by_chain_rule(u, np.arccos(u.value), lambda v: -1.0 / sqrt(1.0 - v * v))


def atan(u: Series) -> Series:
    return _by_chain_rule(u, np.arctan(u.value), lambda v: 1.0 / (1.0 + v * v))


def asinh(u: Series) -> Series:
    return _by_chain_rule(u, np.arcsinh(u.value), lambda v: 1.0 / sqrt(v * v + 1.0))


def acosh(u: Series) -> Series:
    return _by_chain_rule(u, np.arccosh(u.value), lambda v: 1.0 / sqrt(v * v - 1.0))


def atan2(y: Series, x: Series) -> Series:
    # d atan2(y, x) = (x dy - y dx) / (x^2 + y^2)
    n = min(len(x), len(y))
    value = np.arctan2(y.value, x.value)
    if n == 1:
        return Series._of([value])
    xt, yt = x.truncate(n - 1), y.truncate(n - 1)
    d = (xt * y.truncate(n).deriv() - yt * x.truncate(n).deriv()) / (xt * xt + yt * yt)
    return d.integral(value)


def abs_(u: Series) -> Series:
    """|u| = sign(u_0) u (derivative 0 where u_0 = 0, as sign(0) = 0)."""
    s = plain(np.sign(u.co[0]))
    return Series._of([x * s for x in u.co])


def sign(u: Series) -> Series:
    return Series._of([np.sign(u.co[0])] + [0.0] * (len(u) - 1))


def _branch(take_a, a: Series, b: Series) -> Series:
    """a where take_a (decided on the values), else b; of the shorter length."""
    n = min(len(a), len(b))
    if np.ndim(take_a) == 0:
        return (a if take_a else b).truncate(n)
    return Series._of([np.where(take_a, x, y) for x, y in zip(a.co[:n], b.co[:n], strict=True)])


def min_(a: Series, b: Series) -> Series:
    """The branch with the smaller value (a at a tie)."""
    return _branch(a.value <= b.value, a, b)


def max_(a: Series, b: Series) -> Series:
    return _branch(a.value >= b.value, a, b)


FUNCTIONS: dict[str, Callable[..., Any]] = {
    "sin": sin,
    "cos": cos,
    "tan": tan,
    "exp": exp,
    "log": log,
    "sqrt": sqrt,
    "sinh": sinh,
    "cosh": cosh,
    "tanh": tanh,
    "asin": asin,
    "acos": acos,
    "atan": atan,
    "asinh": asinh,
    "acosh": acosh,
    "atanh": atanh,
    "abs": abs_,
    "sign": sign,
    "atan2": atan2,
    "min": min_,
    "max": max_,
}
