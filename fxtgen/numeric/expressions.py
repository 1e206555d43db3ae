"""Expression trees evaluated with numpy: compiled once into closures, and differentiated.

:func:`compile_expr` turns a :mod:`fxtgen.model.expr` tree into a closure over
:class:`~fxtgen.numeric.series.Series` (Taylor coefficients) or plain numbers (values);
:func:`diff` is a small symbolic differentiator on the trees.
"""

from __future__ import annotations

import operator
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from fxtgen.model.expr import Binary, Call, Expr, Neg, Num, Var, names
from fxtgen.numeric.series import FUNCTIONS, Series, int_power, is_small_integer

# Values only: what each function above gives as coefficient 0, computed on plain numbers (a
# Series of length 1, operation for operation: tan = sin / cos, |u| = u sign(u), ...). Newton
# and constant folding use these.


def _pow_value(u, a):
    """u^a on numbers, as :func:`_pow_const` computes c_0 (also for a Series exponent, which
    is constant at length 1)."""
    u, a = np.float64(u), float(a)
    if is_small_integer(a):
        m = abs(int(round(a)))
        result = int_power(u, m) if m else np.float64(1.0)
        return result if a >= 0 else 1.0 / result
    return np.power(u, a)


def _pick(take_a, a, b):
    """a where take_a else b: on numbers, or per row of a batch of values."""
    if np.ndim(take_a):
        return np.where(take_a, a, b)
    return a if take_a else b


VALUE_FUNCTIONS: dict[str, Callable[..., Any]] = {
    "sin": np.sin,
    "cos": np.cos,
    "tan": lambda u: np.sin(u) / np.cos(u),
    "exp": np.exp,
    "log": np.log,
    "sqrt": np.sqrt,
    "sinh": np.sinh,
    "cosh": np.cosh,
    "tanh": np.tanh,
    "asin": np.arcsin,
    "acos": np.arccos,
    "atan": np.arctan,
    "asinh": np.arcsinh,
    "acosh": np.arccosh,
    "atanh": np.arctanh,
    "abs": lambda u: u * np.sign(u),
    "sign": np.sign,
    "atan2": np.arctan2,
    "min": lambda a, b: _pick(a <= b, a, b),
    "max": lambda a, b: _pick(a >= b, a, b),
}


# ---------------------------------------------------------------------------------------------
# Expression trees: compiled once into Python closures; symbolic first derivative
# ---------------------------------------------------------------------------------------------


def _series_power(a, b):
    """a^b over Series. A number base is lifted to its constant series first (number ** Series
    would take the exp/log route even for a constant exponent)."""
    return a**b if isinstance(a, Series) else Series.constant(float(a), len(b)) ** b


@dataclass(frozen=True)
class Numbers:
    """What a compiled expression computes with: Series (Taylor) or plain numbers (values)."""

    functions: dict[str, Callable[..., Any]]
    power: Callable[[Any, Any], Any]  # (base, exponent) -> base^exponent
    lift: Callable[[Any, Any], Any]  # (number, like) -> the number as an operand next to ``like``


SERIES = Numbers(FUNCTIONS, _series_power, lambda v, like: Series.constant(float(v), len(like)))
VALUES = Numbers(VALUE_FUNCTIONS, _pow_value, lambda v, like: v)

_OPERATORS = {"+": operator.add, "-": operator.sub, "*": operator.mul, "/": operator.truediv}


def compile_expr(e: Expr, numbers: Numbers = SERIES):
    """``e`` as a Python function of an environment {name: Series} (or {name: number} for
    ``numbers=VALUES``), so that evaluating it does not walk the tree again.

    A subtree without variables is folded to its value at compile time, computed on numbers:
    that is coefficient 0 of its constant series, whose other coefficients are 0. The function
    may therefore return a plain number (a constant expression); see :func:`as_series`.
    """
    with np.errstate(all="ignore"):
        value, fn = _compile(e, numbers)
    return fn if fn is not None else (lambda env: value)


def _compile(e: Expr, nb: Numbers) -> tuple[Any, Callable[[Any], Any] | None]:
    """(value, None) for a subtree without variables, else (None, function of env)."""
    if isinstance(e, Num):
        return np.float64(e.value), None
    if isinstance(e, Var):
        name = e.name

        def var(env):
            try:
                return env[name]
            except KeyError:
                raise ValueError(f"reference: no value for name {name!r}") from None

        return None, var
    if isinstance(e, Neg):
        v, f = _compile(e.operand, nb)
        if f is None:
            return -v, None
        g = f
        return None, lambda env: -g(env)
    if isinstance(e, Binary):
        if e.op not in _OPERATORS and e.op != "^":
            raise ValueError(f"reference: unknown operator {e.op!r}")
        va, fa = _compile(e.left, nb)
        vb, fb = _compile(e.right, nb)
        if fa is None and fb is None:
            return (_pow_value if e.op == "^" else _OPERATORS[e.op])(va, vb), None
        op = nb.power if e.op == "^" else _OPERATORS[e.op]
        return None, _lifted(op, va, fa, vb, fb, None)
    if isinstance(e, Call):
        parts = [_compile(arg, nb) for arg in e.args]
        if all(f is None for _, f in parts):
            return VALUE_FUNCTIONS[e.fn](*(v for v, _ in parts)), None
        fn = nb.functions[e.fn]
        if len(parts) == 1:
            f = parts[0][1]
            assert f is not None
            return None, lambda env: fn(f(env))
        (va, fa), (vb, fb) = parts  # atan2, min, max: a number argument is lifted
        return None, _lifted(fn, va, fa, vb, fb, nb.lift)
    raise TypeError(f"reference: not an expression: {e!r}")


def _lifted(
    op: Callable[[Any, Any], Any],
    va: Any,
    fa: Callable[[Any], Any] | None,
    vb: Any,
    fb: Callable[[Any], Any] | None,
    lift: Callable[[Any, Any], Any] | None,
) -> Callable[[Any], Any]:
    """op(a, b) of two compiled operands, at least one of them a function of env; a number
    operand is ``lift(number, other operand)`` (None: as it is, as the operators take it)."""
    if fa is None:
        assert fb is not None
        a, g = float(va), fb
        if lift is None:
            return lambda env: op(a, g(env))
        up = lift
        return lambda env: (lambda b: op(up(a, b), b))(g(env))
    f = fa
    if fb is None:
        b = float(vb)
        if lift is None:
            return lambda env: op(f(env), b)
        up = lift
        return lambda env: (lambda x: op(x, up(b, x)))(f(env))
    g = fb
    return lambda env: op(f(env), g(env))


def as_series(x, env: dict[str, Series]) -> Series:
    """A compiled expression's result as a Series (a number: constant, longest length in env)."""
    if isinstance(x, Series):
        return x
    return Series.constant(float(x), max((len(v) for v in env.values()), default=1))


def eval_expr(e: Expr, env: dict[str, Series]) -> Series:
    """Value (as a Series) of an :mod:`fxtgen.model.expr` tree; constants get the longest length."""
    return as_series(compile_expr(e)(env), env)


def eval_float(e: Expr, values: dict[str, float]) -> float:
    return float(compile_expr(e, VALUES)({k: np.float64(v) for k, v in values.items()}))


_ZERO, _ONE = Num(0.0), Num(1.0)


def _is_num(e: Expr, v: float | None = None) -> bool:
    return isinstance(e, Num) and (v is None or e.value == v)


def _add(a: Expr, b: Expr) -> Expr:
    if isinstance(a, Num) and isinstance(b, Num):
        return Num(a.value + b.value)
    if _is_num(a, 0.0):
        return b
    if _is_num(b, 0.0):
        return a
    return Binary("+", a, b)


def _sub(a: Expr, b: Expr) -> Expr:
    if isinstance(a, Num) and isinstance(b, Num):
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
