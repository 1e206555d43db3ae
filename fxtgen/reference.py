"""Independent numpy reference of the control law (docs/control-law.md).

This module is what the CasADi derivation (``fxtgen.law``) and the generated C are judged
against, so it is written to be read against docs/control-law.md line by line and shares no
code with the CasADi side: it imports only numpy and the plain-data modules
:mod:`fxtgen.problem` and :mod:`fxtgen.expr`.

How the time derivatives are obtained (docs section 3). Every time-dependent quantity q is a
truncated Taylor series in tau around the current sample t0,

    q(t0 + tau) = sum_k c_k tau^k,   c_k = q^(k)(t0) / k!     (class :class:`Series`),

with its own arithmetic (no finite differences, no CasADi). The series are built by the
Taylor method, order by order:

1. the chain states: x_j' = f_j(x_1..x_{j+1}) (j < N), so coefficient k+1 of x_j is
   coefficient k of f_j / (k+1), which needs x_1..x_{j+1} only up to order k. x_j gets
   N - j + 1 coefficients (x_N only its value: x_N' is never needed);
2. step by step, i = 1..N: z_i, zeta_i, m_i, ||Psi_i|| from x_i and alpha_{i-1}; theta_i from
   its own adaptive law theta_i' = mu_i R(t) (phi_i - ...) (again order by order, since the
   right-hand side contains S_p(theta_i)); then alpha_i, with alpha_{i-1}' the shifted series
   of alpha_{i-1}. An implicit alpha_i (Newton) gets its value from Newton and its
   coefficients from the implicit function theorem, order by order (see
   :meth:`Reference._implicit_series`).

Binary operations truncate to the shorter operand, so every series carries exactly the
coefficients that are correct: alpha_i comes out with N - i + 1 of them (alpha_i and its
derivatives 0..N-i), as the law needs.

Derivatives of the user's f_i in their last argument (the g_i of the affine closed form, the
Newton slope, the secant gbar of the exact coupling) come from a small symbolic
differentiator on the :mod:`fxtgen.expr` trees (:func:`diff`), evaluated like any expression.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np
from numpy.typing import ArrayLike

from .expr import Binary, Call, Expr, Neg, Num, Var, names
from .problem import Chain, Step

STATUS_OK = 0
STATUS_NONFINITE = 1
STATUS_CONSTRAINT = 2
STATUS_NEWTON = 3

#: A grid with more centres than this uses the factorised RBF sum (docs section 2).
PLAIN_RBF_LIMIT = 20000


# ---------------------------------------------------------------------------------------------
# Truncated Taylor series
# ---------------------------------------------------------------------------------------------


class Series:
    """Truncated Taylor series: ``c[..., k]`` is q^(k)(t0)/k!, k = 0..len-1.

    Leading axes (if any) are a batch (used for the RBF centres); the coefficient axis is last.
    Binary operations keep the shorter length of their operands.
    """

    __slots__ = ("c",)
    __array_priority__ = 1000  # ndarray (op) Series defers to Series

    def __init__(self, coeffs: ArrayLike) -> None:
        c = np.array(coeffs, dtype=float)
        self.c = c.reshape(1) if c.ndim == 0 else c

    @staticmethod
    def constant(value: float, length: int) -> Series:
        c = np.zeros(length)
        c[0] = value
        return Series(c)

    @staticmethod
    def variable(value: float, length: int) -> Series:
        """The series of the time itself: t0 + tau."""
        c = np.zeros(length)
        c[0] = value
        if length > 1:
            c[1] = 1.0
        return Series(c)

    def __len__(self) -> int:
        return self.c.shape[-1]

    @property
    def value(self) -> float:
        return self.c[..., 0]

    def derivatives(self) -> np.ndarray:
        """q, q', q'', ... (not normalised: c_k k!)."""
        k = np.arange(len(self))
        return self.c * np.array([math.factorial(int(j)) for j in k], dtype=float)

    def truncate(self, length: int) -> Series:
        return Series(self.c[..., :length])

    def deriv(self) -> Series:
        """The series of q' (one coefficient shorter)."""
        return Series(self.c[..., 1:] * np.arange(1, len(self)))

    def integral(self, value: float) -> Series:
        """The series of value + integral_0^tau q (one coefficient longer)."""
        out = np.zeros(self.c.shape[:-1] + (len(self) + 1,))
        out[..., 0] = value
        out[..., 1:] = self.c / np.arange(1, len(self) + 1)
        return Series(out)

    def is_constant(self) -> bool:
        return not np.any(self.c[..., 1:])

    def __repr__(self) -> str:
        return f"Series({self.c!r})"

    # arithmetic ------------------------------------------------------------------------------
    def __neg__(self) -> Series:
        return Series(-self.c)

    def __add__(self, other) -> Series:
        a, b, _ = _common(self, other)
        return Series(a + b)

    __radd__ = __add__

    def __sub__(self, other) -> Series:
        a, b, _ = _common(self, other)
        return Series(a - b)

    def __rsub__(self, other) -> Series:
        a, b, _ = _common(self, other)
        return Series(b - a)

    def __mul__(self, other) -> Series:
        if not isinstance(other, Series):
            return Series(self.c * float(other))
        a, b, n = _common(self, other)
        out = _zeros(n, a, b)
        for k in range(n):  # Cauchy product
            out[..., k] = sum(a[..., j] * b[..., k - j] for j in range(k + 1))
        return Series(out)

    __rmul__ = __mul__

    def __truediv__(self, other) -> Series:
        if not isinstance(other, Series):
            return Series(self.c / float(other))
        return _divide(*_common(self, other))

    def __rtruediv__(self, other) -> Series:
        b, a, n = _common(self, other)
        return _divide(a, b, n)

    def __pow__(self, other) -> Series:
        if isinstance(other, Series):
            if other.c.ndim == 1 and other.is_constant():
                return _pow_const(self, float(other.c[0]))
            return exp(other * log(self))
        return _pow_const(self, float(other))

    def __rpow__(self, other) -> Series:
        return exp(self * math.log(float(other)))


def _lift(x, like: Series) -> Series:
    return x if isinstance(x, Series) else Series.constant(float(x), len(like))


def _common(a: Series, b) -> tuple[np.ndarray, np.ndarray, int]:
    b = _lift(b, a)
    n = min(len(a), len(b))
    return a.c[..., :n], b.c[..., :n], n


def _zeros(n: int, *arrays: np.ndarray) -> np.ndarray:
    shape = np.broadcast_shapes(*(x.shape[:-1] for x in arrays))
    return np.zeros(shape + (n,))


def _divide(a: np.ndarray, b: np.ndarray, n: int) -> Series:
    # y = a / b  <=>  b y = a:  y_k = (a_k - sum_{j=1..k} b_j y_{k-j}) / b_0
    y = _zeros(n, a, b)
    for k in range(n):
        acc = a[..., k] - sum(b[..., j] * y[..., k - j] for j in range(1, k + 1))
        y[..., k] = acc / b[..., 0]
    return Series(y)


def _pow_const(u: Series, a: float) -> Series:
    """u^a for a constant exponent a."""
    if a == round(a) and abs(a) <= 64:  # integer power: repeated squaring (any sign of u)
        m = abs(int(round(a)))
        result = Series(np.ones_like(u.c) * (np.arange(len(u)) == 0))
        base = u
        while m:
            if m & 1:
                result = result * base
            m >>= 1
            if m:
                base = base * base
        return result if a >= 0 else 1.0 / result
    # y = u^a  <=>  u y' = a y u':  y_k = sum_{j=1..k} (a j - (k - j)) u_j y_{k-j} / (k u_0)
    c = u.c
    y = np.zeros_like(c)
    y[..., 0] = np.power(c[..., 0], a)
    for k in range(1, len(u)):
        acc = sum((a * j - (k - j)) * c[..., j] * y[..., k - j] for j in range(1, k + 1))
        y[..., k] = acc / (k * c[..., 0])
    return Series(y)


def _by_chain_rule(u: Series, value, gprime) -> Series:
    """y(u) from y(u0) = value and y' = g(u) u', g given as a function of the series u."""
    if len(u) == 1:
        return Series(np.asarray(value, dtype=float)[..., None])
    ut = u.truncate(len(u) - 1)  # g is multiplied by u' (one shorter)
    return (gprime(ut) * u.deriv()).integral(value)


def exp(u: Series) -> Series:
    # y' = y u':  y_k = sum_{j=1..k} j u_j y_{k-j} / k
    c = u.c
    y = np.zeros_like(c)
    y[..., 0] = np.exp(c[..., 0])
    for k in range(1, len(u)):
        y[..., k] = sum(j * c[..., j] * y[..., k - j] for j in range(1, k + 1)) / k
    return Series(y)


def _sincos(u: Series, hyperbolic: bool) -> tuple[Series, Series]:
    # s' = c u', c' = -s u' (trigonometric) or +s u' (hyperbolic)
    c = u.c
    s, co = np.zeros_like(c), np.zeros_like(c)
    s[..., 0] = np.sinh(c[..., 0]) if hyperbolic else np.sin(c[..., 0])
    co[..., 0] = np.cosh(c[..., 0]) if hyperbolic else np.cos(c[..., 0])
    sgn = 1.0 if hyperbolic else -1.0
    for k in range(1, len(u)):
        s[..., k] = sum(j * c[..., j] * co[..., k - j] for j in range(1, k + 1)) / k
        co[..., k] = sgn * sum(j * c[..., j] * s[..., k - j] for j in range(1, k + 1)) / k
    return Series(s), Series(co)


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
    c = u.c
    y = np.zeros_like(c)
    g = np.zeros_like(c)  # g = 1 - y^2
    y[..., 0] = np.tanh(c[..., 0])
    for k in range(1, len(u)):
        m = k - 1
        g[..., m] = (1.0 if m == 0 else 0.0) - sum(y[..., q] * y[..., m - q] for q in range(m + 1))
        y[..., k] = sum(j * c[..., j] * g[..., k - j] for j in range(1, k + 1)) / k
    return Series(y)


def sqrt(u: Series) -> Series:
    # y^2 = u:  y_k = (u_k - sum_{j=1..k-1} y_j y_{k-j}) / (2 y_0)
    c = u.c
    y = np.zeros_like(c)
    y[..., 0] = np.sqrt(c[..., 0])
    for k in range(1, len(u)):
        y[..., k] = (c[..., k] - sum(y[..., j] * y[..., k - j] for j in range(1, k))) / (
            2.0 * y[..., 0])
    return Series(y)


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
        return Series(np.asarray(value, dtype=float)[..., None])
    xt, yt = x.truncate(n - 1), y.truncate(n - 1)
    d = (xt * y.truncate(n).deriv() - yt * x.truncate(n).deriv()) / (xt * xt + yt * yt)
    return d.integral(value)


def abs_(u: Series) -> Series:
    """|u| = sign(u_0) u (derivative 0 where u_0 = 0, as sign(0) = 0)."""
    return Series(u.c * np.sign(u.c[..., :1]))


def sign(u: Series) -> Series:
    out = np.zeros_like(u.c)
    out[..., 0] = np.sign(u.c[..., 0])
    return Series(out)


def min_(a: Series, b: Series) -> Series:
    """The branch with the smaller value (a at a tie)."""
    ca, cb, _ = _common(a, b)
    return Series(np.where(ca[..., :1] <= cb[..., :1], ca, cb))


def max_(a: Series, b: Series) -> Series:
    ca, cb, _ = _common(a, b)
    return Series(np.where(ca[..., :1] >= cb[..., :1], ca, cb))


FUNCTIONS = {
    "sin": sin, "cos": cos, "tan": tan, "exp": exp, "log": log, "sqrt": sqrt,
    "sinh": sinh, "cosh": cosh, "tanh": tanh, "asin": asin, "acos": acos, "atan": atan,
    "asinh": asinh, "acosh": acosh, "atanh": atanh, "abs": abs_, "sign": sign,
    "atan2": atan2, "min": min_, "max": max_,
}


# ---------------------------------------------------------------------------------------------
# Expression trees: evaluation over Series, symbolic first derivative
# ---------------------------------------------------------------------------------------------


def eval_expr(e: Expr, env: dict[str, Series]) -> Series:
    """Value (as a Series) of an :mod:`fxtgen.expr` tree; constants get the longest length."""
    length = max((len(v) for v in env.values()), default=1)
    return _eval(e, env, length)


def _eval(e: Expr, env: dict[str, Series], length: int) -> Series:
    if isinstance(e, Num):
        return Series.constant(e.value, length)
    if isinstance(e, Var):
        try:
            return env[e.name]
        except KeyError:
            raise ValueError(f"reference: no value for name {e.name!r}") from None
    if isinstance(e, Neg):
        return -_eval(e.operand, env, length)
    if isinstance(e, Binary):
        a, b = _eval(e.left, env, length), _eval(e.right, env, length)
        if e.op == "+":
            return a + b
        if e.op == "-":
            return a - b
        if e.op == "*":
            return a * b
        if e.op == "/":
            return a / b
        if e.op == "^":
            return a ** b
        raise ValueError(f"reference: unknown operator {e.op!r}")
    if isinstance(e, Call):
        return FUNCTIONS[e.fn](*(_eval(arg, env, length) for arg in e.args))
    raise TypeError(f"reference: not an expression: {e!r}")


def eval_float(e: Expr, values: dict[str, float]) -> float:
    return float(eval_expr(e, {k: Series.constant(v, 1) for k, v in values.items()}).c[0])


_ZERO, _ONE = Num(0.0), Num(1.0)


def _is_num(e: Expr, v: float | None = None) -> bool:
    return isinstance(e, Num) and (v is None or e.value == v)


def _add(a: Expr, b: Expr) -> Expr:
    if _is_num(a) and _is_num(b):
        return Num(a.value + b.value)
    if _is_num(a, 0.0):
        return b
    if _is_num(b, 0.0):
        return a
    return Binary("+", a, b)


def _sub(a: Expr, b: Expr) -> Expr:
    if _is_num(a) and _is_num(b):
        return Num(a.value - b.value)
    if _is_num(b, 0.0):
        return a
    if _is_num(a, 0.0):
        return Neg(b)
    return Binary("-", a, b)


def _mul(a: Expr, b: Expr) -> Expr:
    if _is_num(a, 0.0) or _is_num(b, 0.0):
        return _ZERO
    if _is_num(a, 1.0):
        return b
    if _is_num(b, 1.0):
        return a
    return Binary("*", a, b)


def _div(a: Expr, b: Expr) -> Expr:
    if _is_num(a, 0.0):
        return _ZERO
    if _is_num(b, 1.0):
        return a
    return Binary("/", a, b)


def _call(fn: str, *args: Expr) -> Expr:
    return Call(fn, tuple(args))


def _unary_derivative(fn: str, u: Expr) -> Expr:
    """d fn(u) / du as an expression."""
    one_minus_u2 = Binary("-", _ONE, Binary("*", u, u))
    u2_plus_one = Binary("+", Binary("*", u, u), _ONE)
    table = {
        "sin": lambda: _call("cos", u),
        "cos": lambda: Neg(_call("sin", u)),
        "tan": lambda: Binary("+", _ONE, Binary("^", _call("tan", u), Num(2.0))),
        "exp": lambda: _call("exp", u),
        "log": lambda: Binary("/", _ONE, u),
        "sqrt": lambda: Binary("/", Num(0.5), _call("sqrt", u)),
        "sinh": lambda: _call("cosh", u),
        "cosh": lambda: _call("sinh", u),
        "tanh": lambda: Binary("-", _ONE, Binary("^", _call("tanh", u), Num(2.0))),
        "asin": lambda: Binary("/", _ONE, _call("sqrt", one_minus_u2)),
        "acos": lambda: Neg(Binary("/", _ONE, _call("sqrt", one_minus_u2))),
        "atan": lambda: Binary("/", _ONE, u2_plus_one),
        "asinh": lambda: Binary("/", _ONE, _call("sqrt", u2_plus_one)),
        "acosh": lambda: Binary("/", _ONE, _call("sqrt", Binary("-", Binary("*", u, u), _ONE))),
        "atanh": lambda: Binary("/", _ONE, one_minus_u2),
        "abs": lambda: _call("sign", u),
        "sign": lambda: _ZERO,
    }
    return table[fn]()


def diff(e: Expr, x: str) -> Expr:
    """Symbolic d e / d x (first derivative only; zero terms folded)."""
    if isinstance(e, Num):
        return _ZERO
    if isinstance(e, Var):
        return _ONE if e.name == x else _ZERO
    if x not in names(e):
        return _ZERO
    if isinstance(e, Neg):
        d = diff(e.operand, x)
        return _ZERO if _is_num(d, 0.0) else Neg(d)
    if isinstance(e, Binary):
        a, b = e.left, e.right
        da, db = diff(a, x), diff(b, x)
        if e.op == "+":
            return _add(da, db)
        if e.op == "-":
            return _sub(da, db)
        if e.op == "*":
            return _add(_mul(da, b), _mul(a, db))
        if e.op == "/":
            return _sub(_div(da, b), _div(_mul(a, db), _mul(b, b)))
        if e.op == "^":
            if x not in names(b):  # a^b, b constant in x: b a^(b-1) a'
                return _mul(_mul(b, Binary("^", a, _sub(b, _ONE))), da)
            # a^b (a' b / a + b' log a)
            return _mul(e, _add(_mul(db, _call("log", a)), _div(_mul(b, da), a)))
    if isinstance(e, Call):
        if e.fn == "atan2":
            y, xx = e.args
            dy, dx = diff(y, x), diff(xx, x)
            den = Binary("+", Binary("*", xx, xx), Binary("*", y, y))
            return _div(_sub(_mul(xx, dy), _mul(y, dx)), den)
        if e.fn in ("min", "max"):
            # min/max(a, b) = (a + b)/2 -/+ |a - b|/2 (the average at a tie)
            a, b = e.args
            da, db = diff(a, x), diff(b, x)
            half_sum = _mul(Num(0.5), _add(da, db))
            half_gap = _mul(_mul(Num(0.5), _call("sign", Binary("-", a, b))), _sub(da, db))
            return _sub(half_sum, half_gap) if e.fn == "min" else _add(half_sum, half_gap)
        (u,) = e.args
        return _mul(_unary_derivative(e.fn, u), diff(u, x))
    raise TypeError(f"reference: not an expression: {e!r}")


# ---------------------------------------------------------------------------------------------
# Pieces of the law (docs section 2)
# ---------------------------------------------------------------------------------------------


def _falling(x: float, j: int) -> float:
    """ff(x, j) = x (x-1) .. (x-j+1), ff(x, 0) = 1."""
    out = 1.0
    for m in range(j):
        out *= x - m
    return out


def patch_coefficients(a: float, N: int) -> np.ndarray:
    """b_0..b_{N-1} of P_a(s) = e^a sum_m b_m (s/e)^(2m+1) (docs section 2, "Fractional powers"):
    sum_m b_m ff(2m+1, j) = ff(a, j), j = 0..N-1."""
    A = np.array([[_falling(2 * m + 1, j) for m in range(N)] for j in range(N)])
    rhs = np.array([_falling(a, j) for j in range(N)])
    return np.linalg.solve(A, rhs)


def spow(s: Series, a: float) -> Series:
    """S_a(s) = sign(s) |s|^a, raw. At s_0 = 0 the value is 0 and the derivatives are NaN
    (undefined) unless s is constant."""
    s0 = float(s.c[0])
    if s0 > 0.0:
        return s ** a
    if s0 < 0.0:
        return -((-s) ** a)
    out = np.zeros(len(s))
    if not s.is_constant():
        out[1:] = np.nan
    return Series(out)


def patched_spow(s: Series, a: float, e: float, b: np.ndarray) -> Series:
    """S_a with the odd polynomial P_a inside |s| < e (raw branch at |s| = e)."""
    if not abs(float(s.c[0])) < e:
        return spow(s, a)
    u = s / e
    u2 = u * u
    poly = Series.constant(b[-1], len(s))
    for bm in b[-2::-1]:  # Horner in u^2
        poly = poly * u2 + bm
    return u * poly * (e ** a)


def _bernoulli_numbers(n: int) -> list[Fraction]:
    """B_0..B_n from sum_{k=0..m} C(m+1, k) B_k = 0 (m >= 1), B_0 = 1."""
    B = [Fraction(1)]
    for m in range(1, n + 1):
        B.append(-sum(math.comb(m + 1, k) * B[k] for k in range(m)) / (m + 1))
    return B


#: T(s) = tanh(s)/s = sum_j T_j s^(2j),  T_j = 2^(2n) (2^(2n) - 1) B_(2n) / (2n)!,  n = j + 1.
_B = _bernoulli_numbers(60)
_T_COEFFS = [float(2 ** (2 * n) * (2 ** (2 * n) - 1) * _B[2 * n] / math.factorial(2 * n))
             for n in range(1, 31)]
#: Below this |s| the series of T is used: tanh(s)/s by series division would lose ~|s|^-k
#: relative accuracy in the k-th coefficient. Truncation error at 0.5 is below 1e-16.
_T_SERIES_BELOW = 0.5


def tanh_over(s: Series) -> Series:
    """T(s) = tanh(s)/s, T(0) = 1 (the z_i/zeta_i factor of the exact coupling, / kb_i)."""
    if abs(float(s.c[0])) >= _T_SERIES_BELOW:
        return tanh(s) / s
    s2 = s * s
    out = Series.constant(_T_COEFFS[-1], len(s))
    for tj in _T_COEFFS[-2::-1]:  # Horner in s^2
        out = out * s2 + tj
    return out


def ramp_series(t: Series, ramp: float) -> Series:
    """R(t) (docs section 2, "Ramp"): 1 if ramp = 0, else E(tau)/(E(tau) + E(1-tau)),
    tau = t/ramp, E(x) = exp(-1/x), flat 0 for tau <= 0 and 1 for tau >= 1."""
    n = len(t)
    if ramp == 0.0:
        return Series.constant(1.0, n)
    tau = t / ramp
    tau0 = float(tau.c[0])
    if tau0 <= 0.0:
        return Series.constant(0.0, n)
    if tau0 >= 1.0:
        return Series.constant(1.0, n)
    e1 = exp(-1.0 / tau)
    e2 = exp(-1.0 / (1.0 - tau))
    return e1 / (e1 + e2)


# ---------------------------------------------------------------------------------------------
# The reference
# ---------------------------------------------------------------------------------------------


@dataclass
class Evaluation:
    """The law at one sample. ``alpha_derivs[i-1]`` holds alpha_i, alpha_i', ..., i.e. actual
    time derivatives (NOT normalised Taylor coefficients) along the nominal closed loop:
    N - i + 1 entries under compensation `model`, only the value otherwise."""

    status: int
    control: float                # alpha_N: u (modes affine/invert) or v (extend)
    alpha: np.ndarray             # (N,) alpha_1..alpha_N
    z: np.ndarray                 # (N,)
    zeta: np.ndarray              # (N,)
    theta_dot: np.ndarray         # (N,)
    filter_dot: np.ndarray        # (2(N-1),) ordered af_2', afd_2', af_3', ... or empty
    a: np.ndarray                 # Newton solutions, one per implicit step
    residual: float               # max |G| over the Newton solves (0 if none)
    alpha_derivs: list[np.ndarray]
    # extras (not part of the contract of the C side):
    r: np.ndarray = field(default_factory=lambda: np.zeros(0))     # robust terms r_i
    c: np.ndarray = field(default_factory=lambda: np.zeros(0))     # coupling terms c_i
    nu: np.ndarray = field(default_factory=lambda: np.zeros(0))    # nu_i
    w: np.ndarray = field(default_factory=lambda: np.zeros(0))     # w_i (NaN for `none`)
    newton_iters: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))


def _finite(*values) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(v, dtype=float)))) for v in values)


class Reference:
    """Numpy evaluation of the law of docs/control-law.md for one resolved :class:`Chain`."""

    def __init__(self, chain: Chain) -> None:
        self.chain = chain
        self.N = chain.N
        self.names = tuple(chain.chain_states)
        self.implicit = tuple(chain.implicit_steps)
        self.model = chain.compensation == "model"
        # d f_i / d next_i, symbolic (affine closed form, Newton slope, gbar of step i+1)
        self._dfdnext = [diff(st.f, st.next) for st in chain.steps]
        eps = chain.nonsingular_eps
        self._patch = ({} if eps is None else
                       {chain.p: patch_coefficients(chain.p, self.N),
                        chain.q: patch_coefficients(chain.q, self.N)})
        s, w = np.polynomial.legendre.leggauss(chain.quad_nodes)
        self._quad = ((s + 1.0) / 2.0, w / 2.0)  # Gauss-Legendre on [0, 1]
        self._rbf = [self._rbf_setup(st) for st in chain.steps]

    # reference ---------------------------------------------------------------------------------
    def _yd_series(self, t: float, yd: ArrayLike | None) -> Series:
        n = self.N + 1
        if self.chain.reference is None:
            if yd is None:
                raise ValueError("reference: `reference: input` needs yd = (y_d, .., y_d^(N))")
            yd = np.asarray(yd, dtype=float).reshape(n)
            return Series(yd / np.array([math.factorial(k) for k in range(n)], dtype=float))
        out = eval_expr(self.chain.reference, {"t": Series.variable(t, n)})
        return out if len(out) == n else Series.constant(float(out.c[0]), n)

    def yd_derivatives(self, t: float) -> np.ndarray:
        """y_d(t), y_d'(t), .., y_d^(N)(t) from the reference expression."""
        if self.chain.reference is None:
            raise ValueError("reference: the chain has `reference: input`")
        with np.errstate(all="ignore"):
            return self._yd_series(t, None).derivatives()

    # RBF -----------------------------------------------------------------------------------------
    @staticmethod
    def _rbf_setup(st: Step):
        if st.centres is not None:
            return ("plain", np.array(st.centres, dtype=float).reshape(len(st.centres), -1))
        if st.grid is not None:
            count = int(np.prod([len(g) for g in st.grid]))
            if count <= PLAIN_RBF_LIMIT:
                mesh = np.meshgrid(*[np.asarray(g, dtype=float) for g in st.grid], indexing="ij")
                return ("plain", np.stack([m.ravel() for m in mesh], axis=1))
            return ("factorised", [np.asarray(g, dtype=float) for g in st.grid])
        return None

    def _rbf_P(self, i: int, Z: list[Series]) -> Series | None:
        """P_i = sum over centres c of exp(-2 |Z_i - c|^2 / b_i^2) (= ||Psi_i||^2)."""
        setup = self._rbf[i]
        if setup is None:
            return None
        kind, data = setup
        scale = -2.0 / self.chain.steps[i].width ** 2
        n = min(len(z) for z in Z)

        def offsets(z: Series, nodes: np.ndarray) -> Series:  # z - node, batch over nodes
            c = np.broadcast_to(z.c[:n], (len(nodes), n)).copy()
            c[:, 0] -= nodes
            return Series(c)

        if kind == "plain":  # the plain sum over all centres
            sq = None
            for d, z in enumerate(Z):
                dz = offsets(z, data[:, d])
                sq = dz * dz if sq is None else sq + dz * dz
            return Series(exp(sq * scale).c.sum(axis=0))
        P = None  # factorised: prod_d sum_j exp(-2 (Z_d - g_dj)^2 / b^2)
        for d, z in enumerate(Z):
            dz = offsets(z, data[d])
            factor = Series(exp(dz * dz * scale).c.sum(axis=0))
            P = factor if P is None else P * factor
        return P

    # small pieces ------------------------------------------------------------------------------
    def _S(self, st: Step, s: Series, a: float) -> Series:
        """S_a at step st: patched at patched steps (docs section 2), raw otherwise."""
        if st.patched and self.chain.nonsingular_eps is not None:
            return patched_spow(s, a, self.chain.nonsingular_eps, self._patch[a])
        return spow(s, a)

    def _robust(self, st: Step, zeta: Series, theta: Series, psi: Series | None):
        """(r_i, phi_i) by the robust option (docs section 2)."""
        if psi is None:  # no centres: no NN term
            zero = Series.constant(0.0, len(zeta))
            return zero, zero
        if st.robust == "tanh":
            th = tanh(zeta * psi / st.eps)
            return theta * psi * th, zeta * psi * th
        if st.robust == "young":
            P = psi * psi
            return zeta * theta * P / (2.0 * st.a ** 2), zeta * zeta * P / (2.0 * st.a ** 2)
        if st.robust == "sign":
            return sign(zeta) * theta * psi, abs_(zeta) * psi
        raise ValueError(f"reference: unknown robust option {st.robust!r}")

    def _theta_rhs(self, st: Step, theta: Series, phi: Series, R: Series) -> Series:
        """theta_i' = mu_i R(t) (phi_i - rho_p,i S_p(theta_i) - rho_q,i S_q(theta_i))
        (eq. 19, 39, 58)."""
        ch = self.chain
        return st.mu * R * (phi - st.rho_p * self._S(st, theta, ch.p)
                            - st.rho_q * self._S(st, theta, ch.q))

    def _theta_series(self, st: Step, theta0: float, phi: Series, R: Series) -> Series:
        """theta_i(t0 + tau) by the Taylor method on its adaptive law."""
        th = Series([theta0])  # as many coefficients as phi_i (what r_i needs)
        for k in range(len(phi) - 1):  # coefficient k+1 = (rhs)_k / (k+1), needs th up to k
            rhs = self._theta_rhs(st, th, phi.truncate(k + 1), R)
            th = Series(np.append(th.c, rhs.c[k] / (k + 1)))
        return th

    def _state_series(self, X: np.ndarray) -> list[Series]:
        """x_1..x_N along x_j' = f_j(x_1..x_{j+1}) (Taylor method; x_j gets N - j + 1
        coefficients under `model`, only its value otherwise)."""
        N = self.N
        xs = [[float(X[j])] for j in range(N)]
        if self.model:
            for k in range(1, N):           # order k
                for j in range(N - k):      # x_{j+1} (1-based) needs x_{j+2} up to order k-1
                    env = {self.names[m]: Series(xs[m][:k]) for m in range(j + 2)}
                    xs[j].append(float(eval_expr(self.chain.steps[j].f, env).c[k - 1]) / k)
        return [Series(c) for c in xs]

    # Newton and the implicit function theorem ---------------------------------------------------
    def _newton(self, i: int, env0: dict[str, float], w: float, a: float):
        """Solve G(a) = f_i(x_1..x_i, a) - w = 0 (docs section 4). Returns (a, |G|, ok, iters)."""
        ch, st = self.chain, self.chain.steps[i]
        f, g = st.f, self._dfdnext[i]

        def G(a):
            return eval_float(f, {**env0, st.next: a}) - w

        tol = ch.newton_tol * (1.0 + abs(w))
        iters = 0
        for _ in range(ch.newton_max_iter):
            r = G(a)
            if not math.isfinite(r):
                return a, abs(r), False, iters
            if abs(r) <= tol:
                return a, abs(r), True, iters
            slope = eval_float(g, {**env0, st.next: a})
            if slope == 0.0 or not math.isfinite(slope):
                return a, abs(r), False, iters
            limit = 10.0 * (1.0 + abs(a))
            a = a - min(max(r / slope, -limit), limit)
            iters += 1
        r = G(a)
        ok = math.isfinite(r) and math.isfinite(a) and abs(r) <= 1e-8 * (1.0 + abs(w))
        return a, abs(r), ok, iters

    def _implicit_series(self, i: int, env: dict[str, Series], w: Series, a0: float) -> Series:
        """Taylor coefficients of a(t) with f_i(x_1(t)..x_i(t), a(t)) = w(t) + const, a(0) = a0.

        Coefficient k of f_i(x, a) is linear in a_k with slope df_i/da at the base point (the
        implicit function theorem, order by order): a_k = (w_k - [f_i(x, a with a_k = 0)]_k) / g.
        """
        st = self.chain.steps[i]
        own = self.names[: i + 1]  # x_1..x_i
        n = min([len(w)] + [len(env[nm]) for nm in own])
        base = {nm: float(env[nm].c[0]) for nm in own}
        slope = eval_float(self._dfdnext[i], {**base, st.next: a0})
        a = np.zeros(n)
        a[0] = a0
        for k in range(1, n):
            env_k = {nm: env[nm].truncate(k + 1) for nm in own}
            env_k[st.next] = Series(a[: k + 1])
            F = eval_expr(st.f, env_k)
            a[k] = (w.c[k] - F.c[k]) / slope
        return Series(a)

    # the law --------------------------------------------------------------------------------
    def evaluate(self, t: float, X: ArrayLike, theta: ArrayLike, *, yd: ArrayLike | None = None,
                 filt: ArrayLike | None = None, warm: ArrayLike | None = None) -> Evaluation:
        """The law at (t, X, theta): docs sections 2 and 3.

        X: chain states x_1..x_N (plant states, plus u under extend); theta: (N,);
        yd: (y_d, .., y_d^(N)) for `reference: input`; filt: (af_2, afd_2, af_3, ..) for
        compensation `filter` (default zeros); warm: Newton starts, one per implicit step
        (default zeros). Computes everything it can; status is the first failure in step
        order (CONSTRAINT when |z_i| >= kb_i, checked before the Newton solve of step i; NEWTON),
        NONFINITE for non-finite inputs or results.
        """
        ch, N = self.chain, self.N
        X = np.asarray(X, dtype=float).reshape(N)
        theta = np.asarray(theta, dtype=float).reshape(N)
        nf = 2 * (N - 1) if ch.compensation == "filter" else 0
        filt = np.zeros(nf) if filt is None or nf == 0 else np.asarray(filt, float).reshape(nf)
        nimp = len(self.implicit)
        warm = np.zeros(nimp) if warm is None else np.asarray(warm, float).reshape(nimp)
        status = STATUS_OK
        if not _finite(t, X, theta, filt, warm, [] if yd is None else yd):
            status = STATUS_NONFINITE
        with np.errstate(all="ignore"):
            return self._evaluate(t, X, theta, yd, filt, warm, status)

    def _evaluate(self, t, X, theta, yd, filt, warm, status) -> Evaluation:
        ch, N, steps = self.chain, self.N, self.chain.steps
        yds = self._yd_series(t, yd)
        R = ramp_series(Series.variable(t, N + 1), ch.ramp)
        xs = self._state_series(X)
        env = dict(zip(self.names, xs, strict=True))
        features = dict(env, yd=yds)

        alphas, zs, zetas, thdots, rs, cs, nus, ws = [], [], [], [], [], [], [], []
        a_sol, residuals, iters = [], [], []
        alpha_prev = yds                                  # alpha_0 = y_d
        zeta_prev = m_prev = None
        for i, st in enumerate(steps):
            z = xs[i] - alpha_prev                                    # eq. 4, 24, 44
            zeta = atanh(z / st.kb)                                   # eq. 5, 25, 46
            m = st.kb / (st.kb ** 2 - z * z)                          # d zeta / d z
            P = self._rbf_P(i, [features[name] for name in st.features])
            psi = None if P is None else sqrt(P)                      # ||Psi_i||
            if status == STATUS_OK and not abs(float(z.c[0])) < st.kb:
                status = STATUS_CONSTRAINT

            # adaptive law first: r_i needs the series of theta_i
            _, phi = self._robust(st, zeta, Series.constant(0.0, len(zeta)), psi)
            th = self._theta_series(st, float(theta[i]), phi, R)
            r, phi = self._robust(st, zeta, th, psi)
            thdots.append(float(self._theta_rhs(st, th.truncate(1), phi.truncate(1), R).c[0]))

            # coupling c_i
            if i == 0:
                c = Series.constant(0.0, len(z))
            elif ch.coupling == "paper":                              # eq. 31, 52
                c = zeta_prev
            elif ch.coupling == "exact":
                prev = steps[i - 1]
                s_q, w_q = self._quad
                gbar = None                                           # secant slope of f_{i-1}
                for sq, wq in zip(s_q, w_q, strict=True):
                    g = eval_expr(self._dfdnext[i - 1], {**env, prev.next: alpha_prev + sq * z})
                    gbar = g * wq if gbar is None else gbar + g * wq
                c = m_prev * gbar * zeta_prev * (st.kb * tanh_over(zeta))
            else:
                raise ValueError(f"reference: unknown coupling {ch.coupling!r}")

            nu = (-st.k * zeta - st.kp * self._S(st, zeta, ch.p) - st.kq * self._S(st, zeta, ch.q)
                  - c - r)

            # virtual control alpha_i by the compensation option
            if ch.compensation == "none":
                alpha = nu / m
                w = None
            else:
                if ch.compensation == "model" or i == 0:
                    w = alpha_prev.deriv() + nu / m                   # alpha_{i-1}' + nu_i/m_i
                elif ch.compensation == "filter":
                    w = Series([filt[2 * (i - 1) + 1]]) + nu / m      # afd_i + nu_i/m_i
                else:
                    raise ValueError(f"reference: unknown compensation {ch.compensation!r}")
                if st.affine:  # alpha = (w - f|next=0) / (df/dnext)
                    env0 = {**env, st.next: Series.constant(0.0, len(w))}
                    alpha = (w - eval_expr(st.f, env0)) / eval_expr(self._dfdnext[i], env0)
                else:
                    j = self.implicit.index(st.index)
                    base = {nm: float(env[nm].c[0]) for nm in self.names[: i + 1]}
                    w0 = float(w.c[0])
                    a, res, ok, it = self._newton(i, base, w0, float(warm[j]))
                    a_sol.append(a)
                    residuals.append(res)
                    iters.append(it)
                    if status == STATUS_OK and not ok:
                        status = STATUS_NEWTON
                    alpha = self._implicit_series(i, env, w, a)

            alphas.append(alpha)
            zs.append(float(z.c[0]))
            zetas.append(float(zeta.c[0]))
            rs.append(float(r.c[0]))
            cs.append(float(c.c[0]))
            nus.append(float(nu.c[0]))
            ws.append(np.nan if w is None else float(w.c[0]))
            alpha_prev, zeta_prev, m_prev = alpha, zeta, m

        alpha_values = np.array([float(al.c[0]) for al in alphas])
        filter_dot = np.zeros(len(filt))
        # af_i' = afd_i, afd_i' = omega^2 (alpha_{i-1} - af_i) - 2 damping omega afd_i
        for i in range(2, N + 1 if len(filt) else 2):
            af, afd = filt[2 * (i - 2)], filt[2 * (i - 2) + 1]
            om, dz = ch.filter_omega, ch.filter_damping
            filter_dot[2 * (i - 2)] = afd
            filter_dot[2 * (i - 2) + 1] = om ** 2 * (alpha_values[i - 2] - af) - 2 * dz * om * afd
        alpha_derivs = [al.derivatives() for al in alphas]
        thdots = np.array(thdots)
        if status == STATUS_OK and not _finite(alpha_values, thdots, filter_dot, *alpha_derivs):
            status = STATUS_NONFINITE
        return Evaluation(
            status=status, control=float(alpha_values[-1]), alpha=alpha_values,
            z=np.array(zs), zeta=np.array(zetas), theta_dot=thdots, filter_dot=filter_dot,
            a=np.array(a_sol, dtype=float), residual=float(max(residuals, default=0.0)),
            alpha_derivs=alpha_derivs, r=np.array(rs), c=np.array(cs), nu=np.array(nus),
            w=np.array(ws), newton_iters=np.array(iters, dtype=int))


# ---------------------------------------------------------------------------------------------
# Discrete-time controller (docs section 4)
# ---------------------------------------------------------------------------------------------


class ReferenceController:
    """The step semantics of docs/control-law.md section 4, in numpy."""

    def __init__(self, chain: Chain) -> None:
        self.chain = chain
        self.reference = Reference(chain)
        self.last_evaluation: Evaluation | None = None
        self.reset()

    def reset(self) -> None:
        ch = self.chain
        self.theta = np.array([st.theta0 for st in ch.steps], dtype=float)
        self.u_ext = float(ch.u0) if ch.extended else 0.0
        self.warm = np.zeros(len(ch.implicit_steps))
        self.filt = np.zeros(2 * (ch.N - 1) if ch.compensation == "filter" else 0)
        self.primed = False
        self.last_u = float(ch.u0) if ch.extended else 0.0
        self.status = STATUS_OK

    # internal state vector (theta, [u], [filter]) for continuous-time simulation ----------------
    def internal_state(self) -> np.ndarray:
        return np.concatenate([self.theta, [self.u_ext] if self.chain.extended else [],
                               self.filt])

    def set_internal_state(self, s: ArrayLike) -> None:
        s = np.asarray(s, dtype=float)
        N = self.chain.N
        self.theta = s[:N].copy()
        k = N
        if self.chain.extended:
            self.u_ext = float(s[k])
            k += 1
        self.filt = s[k:].copy()

    def _chain_state(self, x: ArrayLike) -> np.ndarray:
        x = np.asarray(x, dtype=float).reshape(self.chain.n)
        return np.append(x, self.u_ext) if self.chain.extended else x

    def _primed_filter(self, t, X, yd) -> tuple[np.ndarray, Evaluation | None]:
        """Filter states to use at this sample: primed (af_i = alpha_{i-1}, afd_i = 0) on the
        first sample after a reset. alpha does not depend on af, so one evaluation with af = 0
        gives the alpha_{i-1}."""
        if self.chain.compensation != "filter" or self.primed:
            return self.filt, None
        probe = self.reference.evaluate(t, X, self.theta, yd=yd, filt=np.zeros(len(self.filt)),
                                        warm=self.warm)
        filt = np.zeros(len(self.filt))
        filt[0::2] = probe.alpha[:-1]
        return filt, probe

    def step(self, t: float, x: ArrayLike, yd: ArrayLike | None = None) -> float:
        """One sample: returns the applied input u (docs section 4, items 1-5)."""
        x = np.asarray(x, dtype=float)
        if not _finite(t, x, [] if yd is None else yd):                       # 1.
            self.status = STATUS_NONFINITE
            return self.last_u
        X = self._chain_state(x)                                              # 2.
        filt, probe = self._primed_filter(t, X, yd)
        if probe is not None and probe.status != STATUS_OK:
            self.status = probe.status
            return self.last_u
        ev = self.reference.evaluate(t, X, self.theta, yd=yd, filt=filt, warm=self.warm)  # 3.
        self.last_evaluation = ev
        if ev.status != STATUS_OK:
            self.status = ev.status
            return self.last_u
        out = self.u_ext if self.chain.extended else ev.control               # 4.
        h = self.chain.sample_time                                            # 5.
        self.theta = self.theta + h * ev.theta_dot
        if self.chain.extended:
            self.u_ext = self.u_ext + h * ev.control
        self.filt = filt + h * ev.filter_dot
        self.warm = ev.a.copy()
        self.primed = True
        self.last_u = float(out)
        self.status = STATUS_OK
        return self.last_u

    def internal_derivative(self, t: float, x: ArrayLike, yd: ArrayLike | None = None
                            ) -> np.ndarray:
        """d/dt of (theta, [u], [filter]) at the current internal state, for continuous-time
        simulation. Primes the filter on first use; updates the warm starts when Newton
        succeeded. ``status`` and ``last_evaluation`` tell how it went; the applied input is
        ``last_evaluation.control`` (modes affine/invert) or ``u_ext`` (extend)."""
        X = self._chain_state(x)
        filt, _ = self._primed_filter(t, X, yd)
        if not self.primed and self.chain.compensation == "filter":
            self.filt = filt
        self.primed = True
        ev = self.reference.evaluate(t, X, self.theta, yd=yd, filt=self.filt, warm=self.warm)
        self.last_evaluation = ev
        self.status = ev.status
        if ev.status == STATUS_OK:
            self.warm = ev.a.copy()
        return np.concatenate([ev.theta_dot, [ev.control] if self.chain.extended else [],
                               ev.filter_dot])
