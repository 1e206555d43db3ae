"""fxtgen/jets.py: lazy Taylor series over SX against CasADi's own nested derivatives."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from fxtgen.derive import jets as J

ORDER = 6
TOL = 1e-12
T = ca.SX.sym("t")
V = ca.SX.sym("v", 2)


def inner_sx(t):
    """Inner functions of time: a in [0.1, 0.5], b in [0.9, 1.5]."""
    return 0.3 + 0.2 * ca.sin(t), 1.2 + 0.3 * ca.cos(2 * t)


def inner_series():
    ts = J.time(T)
    return [0.3 + 0.2 * J.sin(ts), 1.2 + 0.3 * J.cos(2.0 * ts)]


def nested_coefficients(expr: ca.SX, order: int = ORDER) -> ca.Function:
    """d^k expr/dt^k / k!, k = 0..order, by nested CasADi jacobians."""
    out, d = [], expr
    for k in range(order + 1):
        out.append(d / math.factorial(k))
        d = ca.jacobian(d, T)
    return ca.Function("nested", [T], [ca.vertcat(*out)])


def series_coefficients(s: J.Series, order: int = ORDER) -> ca.Function:
    return ca.Function("series", [T], [ca.vertcat(*[ca.SX(s[k]) for k in range(order + 1)])])


def rel(a, b) -> float:
    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))))


def ops_of(f: ca.Function) -> set[int]:
    return {f.instruction_id(k) for k in range(f.n_instructions())}


a, b = V[0], V[1]
CASES = {
    "sin-cos-tan": ca.sin(a) * ca.cos(b) + ca.tan(a * b),
    "exp-log-sqrt": ca.exp(a) * ca.log(b) / ca.sqrt(b + a),
    "sinh-cosh-tanh": ca.sinh(a * b) + ca.cosh(b) * ca.tanh(3 * a),
    "asin-acos-atan": ca.asin(a) + ca.acos(a * b) * ca.atan(b - 2),
    "asinh-acosh-atanh": ca.asinh(b - 1) + ca.acosh(1 + b) * ca.atanh(a),
    "atan2": ca.atan2(a, b - 1.2) + ca.atan2(-b, a),
    "pow-integer": a**3 + b**5 - 2 * a**2,
    "pow-negative": a**-2 + (b + a) ** -3,
    "pow-fractional": a**0.5 + b**1.7 + a**-0.3 + b**-2.5,
    "pow-variable": a**b + b ** (a * a),
    "division": (a + 1) / (b * b - a) + 1 / a,
    "abs": ca.fabs(a - 1) * b + ca.fabs(b) * ca.sin(a),
    "min-max": ca.fmin(a, 0.35) * b + ca.fmax(b, 1.25) + ca.fmin(a, b),
    "sign": ca.sign(a - 0.35) * b**2 + ca.sign(b) * a,
    "if_else": ca.if_else(a < 0.35, ca.sin(b), ca.exp(a)) + ca.if_else(b > a, a * b, b),
    "erf-sq-twice": ca.erf(a) + ca.sin(b) ** 2 + 2 * a,
    "deep": ca.exp(ca.sin(ca.log(b) * ca.sqrt(a))) / (1 + ca.tanh(a * b) ** 2),
}


@pytest.mark.parametrize("t0", [0.1, 0.4, 2.1])
@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_interpret_matches_nested_jacobians(name, t0):
    check_case(name, t0)


def check_case(name, t0):
    expr = CASES[name]
    f = ca.Function("f", [V], [expr])
    s = J.interpret(f, inner_series())[0]
    truth = nested_coefficients(ca.substitute(expr, V, ca.vertcat(*inner_sx(T))))
    got = np.asarray(series_coefficients(s)(t0), float).ravel()
    want = np.asarray(truth(t0), float).ravel()
    assert np.all(np.isfinite(want))
    assert rel(got, want) <= TOL, (got, want)
    # not vacuous: the higher coefficients are there
    assert np.max(np.abs(want[1:])) > 1e-3


def test_kinks_chosen_away_and_both_branches_hit():
    av = [0.3 + 0.2 * math.sin(t0) for t0 in (0.1, 0.4, 2.1)]
    assert av[0] < 0.35 < av[1] < av[2]


def test_cases_cover_the_operations():
    seen = set().union(*(ops_of(ca.Function("f", [V], [e])) for e in CASES.values()))
    needed = {
        ca.OP_SIN,
        ca.OP_COS,
        ca.OP_TAN,
        ca.OP_EXP,
        ca.OP_LOG,
        ca.OP_SQRT,
        ca.OP_SINH,
        ca.OP_COSH,
        ca.OP_TANH,
        ca.OP_ASIN,
        ca.OP_ACOS,
        ca.OP_ATAN,
        ca.OP_ASINH,
        ca.OP_ACOSH,
        ca.OP_ATANH,
        ca.OP_ATAN2,
        ca.OP_POW,
        ca.OP_CONSTPOW,
        ca.OP_DIV,
        ca.OP_INV,
        ca.OP_SQ,
        ca.OP_TWICE,
        ca.OP_FABS,
        ca.OP_FMIN,
        ca.OP_FMAX,
        ca.OP_SIGN,
        ca.OP_IF_ELSE_ZERO,
        ca.OP_LT,
        ca.OP_NOT,
        ca.OP_ERF,
        ca.OP_MUL,
        ca.OP_ADD,
        ca.OP_SUB,
        ca.OP_NEG,
    }
    assert needed <= seen, needed - seen


def test_constpow_and_pow_of_nonconstant_exponent():
    """A CONSTPOW (a^1.7), a POW with a time-constant symbolic exponent (a^p, p an input
    marked constant) and a POW with a time-varying exponent (a^b)."""
    p = ca.SX.sym("p")
    w = ca.SX.sym("w", 3)
    f = ca.Function("f", [w], [ca.vertcat(w[0] ** 1.7, w[0] ** w[2], w[0] ** w[1])])
    assert {ca.OP_CONSTPOW, ca.OP_POW} <= ops_of(f)
    av, bv = inner_series()
    outs = J.interpret(f, [av, bv, J.constant(p)])
    a_sx, b_sx = inner_sx(T)
    truths = [a_sx**1.7, a_sx**p, a_sx**b_sx]
    for s, truth in zip([outs[0], outs[1], outs[2]], truths, strict=True):
        got = ca.Function("g", [T, p], [ca.vertcat(*[ca.SX(s[k]) for k in range(ORDER + 1)])])
        d, cols = truth, []
        for k in range(ORDER + 1):
            cols.append(d / math.factorial(k))
            d = ca.jacobian(d, T)
        want = ca.Function("w", [T, p], [ca.vertcat(*cols)])
        for t0, p0 in [(0.4, -1.3), (2.0, 2.6)]:
            assert rel(got(t0, p0), want(t0, p0)) <= TOL


@pytest.mark.parametrize("n", [3, 5, -1, -3, 16, -16])
def test_powc_integer_exponents_on_negative_base(n):
    ts = J.time(T)
    base = -1.5 + 0.4 * J.sin(ts)  # negative: the recurrence would need a_0 != 0
    s = J.powc(base, n)
    truth = nested_coefficients((-1.5 + 0.4 * ca.sin(T)) ** n)
    assert rel(series_coefficients(s)(0.7), truth(0.7)) <= TOL
    s_sx = J.powc(base, ca.SX(float(n)))  # constant SX exponent takes the same route
    assert rel(series_coefficients(s_sx)(0.7), truth(0.7)) <= TOL


def test_powc_fractional_recurrence():
    ts = J.time(T)
    s = J.powc(2.0 + J.cos(ts), 0.6)
    truth = nested_coefficients((2.0 + ca.cos(T)) ** 0.6, 8)
    assert rel(series_coefficients(s, 8)(1.1), truth(1.1)) <= TOL


# -------------------------------------------------------------------------- flows, derivative
def test_flow_linear_decay():
    x0 = ca.SX.sym("x0")
    x = J.Flow(x0, "x")
    x.rhs = -x
    got = ca.Function("c", [x0], [ca.vertcat(*[ca.SX(x[k]) for k in range(10)])])(1.7)
    want = [(-1) ** k * 1.7 / math.factorial(k) for k in range(10)]
    np.testing.assert_allclose(np.asarray(got).ravel(), want, rtol=1e-15, atol=0)


def test_flow_quadratic_closed_form():
    """x' = x^2, x(0) = x0: x(t) = x0 / (1 - x0 t), coefficients x0^(k+1)."""
    x0 = ca.SX.sym("x0")
    x = J.Flow(x0, "x")
    sq = ca.Function("sq", [V[0]], [V[0] ** 2])
    x.rhs = J.interpret(sq, [x])[0]
    got = np.asarray(
        ca.Function("c", [x0], [ca.vertcat(*[ca.SX(x[k]) for k in range(9)])])(-0.8)
    ).ravel()
    np.testing.assert_allclose(got, [(-0.8) ** (k + 1) for k in range(9)], rtol=1e-14, atol=0)


def test_flow_coupled_oscillator_and_time():
    """x' = y, y' = -x: x = cos(t), y = -sin(t) from (1, 0); time series t + tau."""
    x, y = J.Flow(ca.SX(1.0), "x"), J.Flow(ca.SX(0.0), "y")
    x.rhs, y.rhs = y, -x
    got = np.array([float(ca.evalf(ca.SX(x[k]))) for k in range(8)])
    np.testing.assert_allclose(
        got, [math.cos(k * math.pi / 2) / math.factorial(k) for k in range(8)], atol=1e-16
    )
    ts = J.time(T)
    assert [float(ca.evalf(ca.substitute(ca.SX(ts[k]), T, 3.0))) for k in range(3)] == [
        3.0,
        1.0,
        0.0,
    ]


def test_flow_without_rhs_raises():
    x = J.Flow(ca.SX.sym("x0"), "lonely")
    assert x[0] is not None
    with pytest.raises(RuntimeError, match="derivative of lonely requested but undefined"):
        x[1]


def test_derivative_is_shifted_series():
    ts = J.time(T)
    d = J.derivative(J.sin(ts))
    c = J.cos(ts)
    got = series_coefficients(d)(0.9)
    assert rel(got, series_coefficients(c)(0.9)) <= 1e-15
    dd = J.derivative(J.derivative(J.exp(2.0 * ts)))  # 4 exp(2t)
    want = [4 * math.exp(1.8) * 2**k / math.factorial(k) for k in range(ORDER + 1)]
    assert rel(series_coefficients(dd)(0.9), want) <= TOL


def test_memoised_coefficients():
    ts = J.time(T)
    calls = []
    s = J.Series(lambda k: calls.append(k) or ts[k] * 2.0)
    s[4]
    s[2]
    s[4]
    assert calls == [0, 1, 2, 3, 4]


def test_constant_and_select():
    c = J.constant(2.5)
    assert c.const and c[0] == 2.5 and c[3] == 0.0
    ts = J.time(T)
    sel = J.select(T < 1.0, J.sin(ts), J.exp(ts))
    f = series_coefficients(sel, 3)
    assert rel(f(0.5), series_coefficients(J.sin(ts), 3)(0.5)) == 0.0
    assert rel(f(1.5), series_coefficients(J.exp(ts), 3)(1.5)) == 0.0


def test_unsupported_operation_is_reported():
    f = ca.Function("odd", [V], [ca.fmod(V[0], V[1])])
    with pytest.raises(NotImplementedError, match="has no Taylor rule"):
        J.interpret(f, inner_series())


def test_interpret_multiple_outputs_and_zero_output():
    f = ca.Function("m", [V], [ca.vertcat(V[0] * V[1], ca.SX(0), V[1])])
    outs = J.interpret(f, inner_series())
    assert len(outs) == 3
    zero = series_coefficients(outs[1])(0.3)
    np.testing.assert_array_equal(np.asarray(zero).ravel(), 0.0)


def test_zero_numbers_left_out_give_the_same_graph():
    """sum_/_cauchy skip the number 0.0 (constants' higher coefficients, time's t^2..): the
    coefficients are the very graph the plain sum of products builds (CasADi drops x*0, 0+x)."""
    ts = J.time(T)
    x = J.Flow(V[0], "x")
    x.rhs = J.sin(x) * ts + J.constant(V[1])
    for a, b in ((x, ts * x), (ts, x), (J.constant(V[1]), x), (x, x)):
        for k in range(5):
            plain = 0.0
            for j in range(k + 1):
                plain = plain + a[j] * b[k - j]
            fast = J._cauchy(a, b, k)
            assert ca.is_equal(ca.SX(fast), ca.SX(plain), 1000), (k, fast, plain)
    assert J.sum_([0.0, 0.0]) == 0.0 and J.sum_([]) == 0.0
    assert J._product(0.0, V[0]) == 0.0 and ca.is_equal(J._product(2.0, V[0]), 2.0 * V[0], 10)
