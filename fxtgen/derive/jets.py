"""Lazy truncated Taylor series over CasADi SX (docs/control-law.md section 3).

A :class:`Series` stands for q(t0 + tau) = sum_k q_k tau^k along the nominal closed loop. Its
coefficient k is an SX expression built the first time it is asked for and memoised, so every
coefficient exists once in the final graph: the derivation costs O(K^2) per operation for K
time derivatives, instead of the exponential growth of nesting forward-mode products.

User expressions enter through :func:`interpret`, which runs a CasADi SX Function's instruction
list with Taylor arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import casadi as ca

Coef = ca.SX | float

#: Series created while a :class:`Tape` is recording (so their memos can be cut, see freeze).
_recording: list[list[Series]] = []

_BINARY_OP = ca.SX.binary
_NUMBER = (int, float)


def _op(op: int, x: Coef, y: Coef) -> ca.SX:
    """``x op y`` as CasADi's operators build it (the same node, operands in the same order),
    through ``SX.binary`` directly: the generic operators' overload dispatch costs 3-10x the
    operation itself (measured: x * y 20 us, SX.binary 2.3 us on this host's loaded cores)."""
    return _BINARY_OP(op, x, y)


def add(x: Coef, y: Coef) -> Coef:
    return x + y if isinstance(x, _NUMBER) and isinstance(y, _NUMBER) else _op(ca.OP_ADD, x, y)


def sub(x: Coef, y: Coef) -> Coef:
    return x - y if isinstance(x, _NUMBER) and isinstance(y, _NUMBER) else _op(ca.OP_SUB, x, y)


def mul(x: Coef, y: Coef) -> Coef:
    return x * y if isinstance(x, _NUMBER) and isinstance(y, _NUMBER) else _op(ca.OP_MUL, x, y)


def div(x: Coef, y: Coef) -> Coef:
    return x / y if isinstance(x, _NUMBER) and isinstance(y, _NUMBER) else _op(ca.OP_DIV, x, y)


def neg(x: Coef) -> Coef:
    return -x if isinstance(x, _NUMBER) else ca.SX.unary(ca.OP_NEG, x)


class Series:
    """A lazily expanded Taylor series; ``s[k]`` is the k-th normalised coefficient."""

    def __init__(self, rule: Callable[[int], Coef], const: bool = False):
        self._c: list[Coef] = []
        self._rule = rule
        self.const = const  # known to be constant in time (exact, not detected)
        if _recording:
            _recording[-1].append(self)

    def __getitem__(self, k: int) -> Coef:
        while len(self._c) <= k:
            self._c.append(self._rule(len(self._c)))
        return self._c[k]

    # arithmetic ---------------------------------------------------------------------------
    def __add__(self, o: Series | Coef) -> Series:
        o = lift(o)
        return Series(lambda k: add(self[k], o[k]))

    __radd__ = __add__

    def __sub__(self, o: Series | Coef) -> Series:
        o = lift(o)
        return Series(lambda k: sub(self[k], o[k]))

    def __rsub__(self, o: float) -> Series:
        return lift(o) - self

    def __neg__(self) -> Series:
        return Series(lambda k: neg(self[k]))

    def __mul__(self, o: Series | Coef) -> Series:
        if not isinstance(o, Series):  # a time-constant factor (a number, an SX scalar)
            return Series(lambda k: mul(self[k], o))
        return Series(lambda k: _cauchy(self, o, k))

    __rmul__ = __mul__

    def __truediv__(self, o: Series | Coef) -> Series:
        if not isinstance(o, Series):
            return self * (1.0 / o)
        out = Series(
            lambda k: div(sub(self[k], sum_(mul(o[j], out[k - j]) for j in range(1, k + 1))), o[0])
        )
        return out

    def __rtruediv__(self, o: float) -> Series:
        return lift(o) / self


def sum_(terms) -> Coef:
    """The sum, leaving out terms that are the number 0.0 (an SX operation with a Python number
    costs ~2x one between SX; CasADi drops the zero anyway: the same graph)."""
    total: Coef = 0.0
    for t in terms:
        if not (isinstance(t, float) and t == 0.0):
            total = t if isinstance(total, float) and total == 0.0 else add(total, t)
    return total


def _cauchy(a: Series, b: Series, k: int) -> Coef:
    return sum_(_product(a[j], b[k - j]) for j in range(k + 1))


def _product(x: Coef, y: Coef) -> Coef:
    """x y, 0.0 without an operation when either is the number 0.0."""
    if (isinstance(x, float) and x == 0.0) or (isinstance(y, float) and y == 0.0):
        return 0.0
    return mul(x, y)


def constant(value: Coef) -> Series:
    """A time-constant series."""
    return Series(lambda k: value if k == 0 else 0.0, const=True)


def lift(v: Series | Coef) -> Series:
    return v if isinstance(v, Series) else constant(v)


def time(t: ca.SX) -> Series:
    """The series of t itself: t + tau."""
    return Series(lambda k: t if k == 0 else (1.0 if k == 1 else 0.0))


class Flow(Series):
    """A state of the flow: value given, q_{k+1} = rhs_k / (k + 1) once ``rhs`` is set."""

    def __init__(self, value: Coef, label: str):
        self.rhs: Series | None = None
        self.label = label
        self._value = value
        super().__init__(self._coef)

    def _coef(self, k: int) -> Coef:
        if k == 0:
            return self._value
        return div(self.slope()[k - 1], k)

    def slope(self) -> Series:
        """rhs, the state's derivative (an error while it is not set)."""
        if self.rhs is None:
            raise RuntimeError(f"internal: derivative of {self.label} requested but undefined")
        return self.rhs


def derivative(s: Series) -> Series:
    """d/dt of a series: (s')_k = (k + 1) s_{k+1}."""
    return Series(lambda k: mul(k + 1, s[k + 1]))


# elementary functions ---------------------------------------------------------------------
def _integral(fn0: Callable[[Coef], Coef], a: Series, slope: Callable[[], Series]) -> Series:
    """y = F(a) from y_0 = F(a_0) and y' = F'(a) a'."""
    g: list[Series] = []

    def rule(k: int) -> Coef:
        if k == 0:
            return fn0(a[0])
        if not g:
            g.append(slope())
        return div(sum_(mul(mul(j, a[j]), g[0][k - j]) for j in range(1, k + 1)), k)

    return Series(rule)


def exp(a: Series) -> Series:
    out = Series(
        lambda k: (
            ca.exp(a[0])
            if k == 0
            else div(sum_(mul(mul(j, a[j]), out[k - j]) for j in range(1, k + 1)), k)
        )
    )
    return out


def _sincos(a: Series, hyperbolic: bool) -> tuple[Series, Series]:
    """(sin, cos) of ``a``, or (sinh, cosh): s' = c a', c' = -s a' (trigonometric) or +s a'
    (hyperbolic), coefficient by coefficient."""
    f, g = (ca.sinh, ca.cosh) if hyperbolic else (ca.sin, ca.cos)

    def times_da(k: int, b: Series) -> Coef:  # k x coefficient k of the integral of b a'
        return sum_(mul(mul(j, a[j]), b[k - j]) for j in range(1, k + 1))

    s = Series(lambda k: f(a[0]) if k == 0 else div(times_da(k, c), k))
    c = Series(
        lambda k: (
            g(a[0]) if k == 0 else div(times_da(k, s) if hyperbolic else neg(times_da(k, s)), k)
        )
    )
    return s, c


def sin(a: Series) -> Series:
    return _sincos(a, False)[0]


def cos(a: Series) -> Series:
    return _sincos(a, False)[1]


def sinh(a: Series) -> Series:
    return _sincos(a, True)[0]


def cosh(a: Series) -> Series:
    return _sincos(a, True)[1]


def tan(a: Series) -> Series:
    out = _integral(ca.tan, a, lambda: 1.0 + out * out)
    return out


def tanh_value(x: Coef) -> Coef:
    """tanh(x) = -e / (e + 2), e = expm1(-2|x|), with the sign of x: one expm1 (the argument is
    <= 0, nothing overflows), within a few ulp of tanh everywhere, and cheaper than libm's
    tanh, which calls expm1 itself."""
    e = ca.expm1(-2.0 * ca.fabs(x))
    return ca.copysign(-e / (e + 2.0), x)


def atanh_value(x: Coef) -> Coef:
    """atanh(x) = log1p(2|x| / (1 - |x|)) / 2 with the sign of x: one log1p, within a few ulp
    of atanh (libm's atanh computes the same log1p behind a wrapper)."""
    ax = ca.fabs(x)
    return ca.copysign(0.5 * ca.log1p((2.0 * ax) / (1.0 - ax)), x)


def tanh(a: Series) -> Series:
    out = _integral(tanh_value, a, lambda: 1.0 - out * out)
    return out


def log(a: Series) -> Series:
    return _integral(ca.log, a, lambda: 1.0 / a)


def atanh(a: Series) -> Series:
    return _integral(atanh_value, a, lambda: 1.0 / (1.0 - a * a))


def asin(a: Series) -> Series:
    return _integral(ca.asin, a, lambda: 1.0 / sqrt(1.0 - a * a))


def acos(a: Series) -> Series:
    return _integral(ca.acos, a, lambda: -1.0 / sqrt(1.0 - a * a))


def atan(a: Series) -> Series:
    return _integral(ca.atan, a, lambda: 1.0 / (1.0 + a * a))


def asinh(a: Series) -> Series:
    return _integral(ca.asinh, a, lambda: 1.0 / sqrt(1.0 + a * a))


def acosh(a: Series) -> Series:
    return _integral(ca.acosh, a, lambda: 1.0 / sqrt(a * a - 1.0))


def erf(a: Series) -> Series:
    return _integral(ca.erf, a, lambda: (2.0 / math.sqrt(math.pi)) * exp(-(a * a)))


def atan2(y: Series, x: Series) -> Series:
    g: list[Series] = []

    def rule(k: int) -> Coef:
        if k == 0:
            return ca.atan2(y[0], x[0])
        if not g:
            g.append((x * derivative(y) - y * derivative(x)) / (x * x + y * y))
        return g[0][k - 1] / k

    return Series(rule)


def sqrt(a: Series) -> Series:
    out = Series(
        lambda k: (
            ca.sqrt(a[0])
            if k == 0
            else (a[k] - sum_(out[j] * out[k - j] for j in range(1, k))) / (2.0 * out[0])
        )
    )
    return out


def powc(a: Series, r: Coef, by_log: bool = False) -> Series:
    """a^r for a time-constant exponent r (recurrence a y' = r a' y; needs a_0 != 0). With
    ``by_log`` the value is exp(r log a_0): powers of one base then share the log (CSE), two
    exp and one log instead of two pow."""
    if isinstance(r, (int, float)) or (isinstance(r, ca.SX) and r.is_constant()):
        rv = float(r)
        if rv.is_integer() and abs(rv) <= 16:
            return _ipow(a, int(rv))
    out = Series(
        lambda k: (
            (ca.exp(r * ca.log(a[0])) if by_log else a[0] ** r)
            if k == 0
            else sum_((r * j - (k - j)) * a[j] * out[k - j] for j in range(1, k + 1)) / (k * a[0])
        )
    )
    return out


def _ipow(a: Series, n: int) -> Series:
    if n < 0:
        return 1.0 / _ipow(a, -n)
    result: Series = constant(1.0)
    base = a
    first = True
    while n:
        if n & 1:
            result = base if first else result * base
            first = False
        n >>= 1
        if n:
            base = base * base
    return result


def select(cond: Series, a: Series, b: Series) -> Series:
    """Series of ``a`` where ``cond`` (a value-only series, true at tau = 0) holds, else ``b``."""
    return Series(lambda k: ca.if_else(cond[0], a[k], b[k]))


def fabs(a: Series) -> Series:
    return Series(lambda k: ca.sign(a[0]) * a[k])


def step_const(fn: Callable[..., Coef], *args: Series) -> Series:
    """Piecewise-constant functions (sign, floor, comparisons): value only."""
    return constant(fn(*(x[0] for x in args)))


def ramp(ts: Series, duration: float) -> Series:
    """R(t): C-infinity rise from 0 at t = 0 to 1 at t = duration (section 2)."""
    if duration == 0:
        return constant(1.0)
    return rise(ts * (1.0 / duration))


def rise(tau: Series) -> Series:
    """R = E(tau) / (E(tau) + E(1 - tau)), E(x) = exp(-1/x): 0 for tau <= 0, 1 for tau >= 1."""
    inside = step_const(lambda v: ca.logic_and(v > 0, v < 1), tau)
    safe = select(inside, tau, constant(0.5))
    e0 = exp(-1.0 / safe)
    e1 = exp(-1.0 / (1.0 - safe))
    outside = step_const(lambda v: ca.if_else(v >= 1, 1.0, 0.0), tau)
    return select(inside, e0 / (e0 + e1), outside)


def minmax(a: Series, b: Series, use_min: bool) -> Series:
    return select(step_const(lambda x, y: x <= y if use_min else x >= y, a, b), a, b)


class Tape:
    """Records every Series built inside ``with Tape() as tape:`` so that :meth:`freeze` can cut
    the graph: each coefficient built so far becomes a fresh SX symbol for what is built next
    (one kernel's outputs become the next kernel's inputs, nothing is recomputed)."""

    def __init__(self) -> None:
        self.series: list[Series] = []

    def __enter__(self) -> Tape:
        _recording.append(self.series)
        return self

    def __exit__(self, *exc) -> None:
        _recording.pop()

    def freeze(self, name: str) -> tuple[ca.SX, ca.SX]:
        """(symbols, values): every memoised non-constant, non-leaf coefficient is replaced by
        a symbol; ``values`` are the expressions they stand for."""
        syms: list[ca.SX] = []
        vals: list[ca.SX] = []
        seen: dict[int, ca.SX] = {}
        for s in self.series:
            for k, c in enumerate(s._c):
                if not isinstance(c, ca.SX) or c.is_constant() or c.is_symbolic():
                    continue
                key = id(c)
                if key not in seen:
                    seen[key] = ca.SX.sym(f"{name}_{len(syms)}")
                    syms.append(seen[key])
                    vals.append(c)
                s._c[k] = seen[key]
        return ca.vertcat(*syms), ca.vertcat(*vals)


# SX interpreter ---------------------------------------------------------------------------
_UNARY: dict[int, Callable[[Series], Series]] = {
    ca.OP_EXP: exp,
    ca.OP_LOG: log,
    ca.OP_SQRT: sqrt,
    ca.OP_SIN: sin,
    ca.OP_COS: cos,
    ca.OP_TAN: tan,
    ca.OP_ASIN: asin,
    ca.OP_ACOS: acos,
    ca.OP_ATAN: atan,
    ca.OP_SINH: sinh,
    ca.OP_COSH: cosh,
    ca.OP_TANH: tanh,
    ca.OP_ASINH: asinh,
    ca.OP_ACOSH: acosh,
    ca.OP_ATANH: atanh,
    ca.OP_ERF: erf,
    ca.OP_FABS: fabs,
    ca.OP_NEG: lambda a: -a,
    ca.OP_SQ: lambda a: a * a,
    ca.OP_TWICE: lambda a: 2.0 * a,
    ca.OP_INV: lambda a: 1.0 / a,
    ca.OP_ASSIGN: lambda a: a,
    ca.OP_SIGN: lambda a: step_const(ca.sign, a),
    ca.OP_FLOOR: lambda a: step_const(ca.floor, a),
    ca.OP_CEIL: lambda a: step_const(ca.ceil, a),
    ca.OP_NOT: lambda a: step_const(ca.logic_not, a),
}
_BINARY: dict[int, Callable[[Series, Series], Series]] = {
    ca.OP_ADD: lambda a, b: a + b,
    ca.OP_SUB: lambda a, b: a - b,
    ca.OP_MUL: lambda a, b: a * b,
    ca.OP_DIV: lambda a, b: a / b,
    ca.OP_ATAN2: atan2,
    ca.OP_FMIN: lambda a, b: minmax(a, b, True),
    ca.OP_FMAX: lambda a, b: minmax(a, b, False),
    ca.OP_IF_ELSE_ZERO: lambda c, x: Series(lambda k: ca.if_else(c[0], x[k], 0.0)),
    ca.OP_LT: lambda a, b: step_const(lambda x, y: x < y, a, b),
    ca.OP_LE: lambda a, b: step_const(lambda x, y: x <= y, a, b),
    ca.OP_EQ: lambda a, b: step_const(lambda x, y: x == y, a, b),
    ca.OP_NE: lambda a, b: step_const(lambda x, y: x != y, a, b),
    ca.OP_AND: lambda a, b: step_const(ca.logic_and, a, b),
    ca.OP_OR: lambda a, b: step_const(ca.logic_or, a, b),
    ca.OP_COPYSIGN: lambda a, b: Series(lambda k: ca.sign(a[0]) * ca.sign(b[0]) * a[k]),
}


def _pow(a: Series, b: Series) -> Series:
    return powc(a, b[0]) if b.const else exp(b * log(a))


def interpret(f: ca.Function, args: Sequence[Series]) -> list[Series]:
    """Evaluate the scalar-input, scalar-output SX Function ``f`` on series.

    ``f`` must have one vector input and one vector output (dense); ``args`` gives one series
    per input entry; one series per output entry is returned.
    """
    work: dict[int, Series] = {}
    out: list[Series | None] = [None] * f.nnz_out(0)
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        i = f.instruction_input(k)
        o = f.instruction_output(k)
        if op == ca.OP_INPUT:
            work[o[0]] = args[i[1]]
        elif op == ca.OP_OUTPUT:
            out[o[1]] = work[i[0]]
        elif op == ca.OP_CONST:
            work[o[0]] = constant(float(f.instruction_constant(k)))
        elif op in (ca.OP_POW, ca.OP_CONSTPOW):
            work[o[0]] = _pow(work[i[0]], work[i[1]])
        elif op in _UNARY:
            work[o[0]] = _UNARY[op](work[i[0]])
        elif op in _BINARY:
            work[o[0]] = _BINARY[op](work[i[0]], work[i[1]])
        else:
            raise NotImplementedError(f"operation {op} of {f.name()} has no Taylor rule")
    return [s if s is not None else constant(0.0) for s in out]
