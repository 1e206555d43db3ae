"""Tests of the independent numpy reference (fxtgen/reference.py) against closed forms, the
exact-coupling Lyapunov identity, finite differences (tests only) and the step semantics."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from fxtgen.laws.fxt import reference as fxt
from fxtgen.model.expr import Binary, Call, Expr, Neg, Num, Var
from fxtgen.model.problem import Chain, Step
from fxtgen.model.status import STATUS_CONSTRAINT, STATUS_NEWTON, STATUS_NONFINITE, STATUS_OK
from fxtgen.numeric import expressions as num
from fxtgen.numeric import series as ser
from fxtgen.numeric.series import Series
from fxtgen.reference import Reference, ReferenceController

# --------------------------------------------------------------------------------------------
# building expressions and chains by hand
# --------------------------------------------------------------------------------------------


class E:
    """Operator sugar producing fxtgen.model.expr nodes."""

    def __init__(self, node):
        self.node = node if not isinstance(node, (int, float)) else Num(float(node))

    @staticmethod
    def _n(x) -> Expr:
        return x.node if isinstance(x, E) else Num(float(x))

    def __add__(self, o):
        return E(Binary("+", self.node, E._n(o)))

    def __radd__(self, o):
        return E(Binary("+", E._n(o), self.node))

    def __sub__(self, o):
        return E(Binary("-", self.node, E._n(o)))

    def __rsub__(self, o):
        return E(Binary("-", E._n(o), self.node))

    def __mul__(self, o):
        return E(Binary("*", self.node, E._n(o)))

    def __rmul__(self, o):
        return E(Binary("*", E._n(o), self.node))

    def __truediv__(self, o):
        return E(Binary("/", self.node, E._n(o)))

    def __pow__(self, o):
        return E(Binary("^", self.node, E._n(o)))

    def __neg__(self):
        return E(Neg(self.node))


def V(name):
    return E(Var(name))


def fn(name, *args):
    return E(Call(name, tuple(E._n(a) for a in args)))


def build_chain(
    f,
    states,
    inp,
    *,
    mode="affine",
    reference=None,
    coupling="exact",
    compensation="model",
    eps=0.05,
    ramp=0.0,
    kb=None,
    k=1.0,
    kp=1.0,
    kq=1.0,
    mu=2.0,
    rho=0.01,
    tanh_eps=0.5,
    theta0=0.0,
    width=1.0,
    nodes=3,
    robust="tanh",
    centres=None,
    p=0.6,
    q=5.0 / 3.0,
    newton_max_iter=20,
    sample_time=1e-3,
    box=(-2.0, 2.0),
    flow="nominal",
) -> Chain:
    """A Chain from fxtgen.model.problem dataclasses, as fxtgen.analysis.analyze would resolve
    it."""
    f = tuple(e.node if isinstance(e, E) else e for e in f)
    n = len(states)
    chain_states = tuple(states) + ((inp,) if mode == "extend" else ())
    N = len(chain_states)
    kb = kb or (1.0,) * N
    steps = []
    for i in range(1, N + 1):
        if i < N:
            nxt = chain_states[i]
        else:
            nxt = "v" if mode == "extend" else inp
        fi = f[i - 1] if i <= n else Var("v")
        d2 = num.diff(num.diff(fi, nxt), nxt)
        feats = tuple(chain_states[: min(i, n)]) + ("yd",)
        grid = (
            None
            if centres is not None
            else tuple(tuple(np.linspace(box[0], box[1], nodes)) for _ in feats)
        )
        steps.append(
            Step(
                index=i,
                state=chain_states[i - 1],
                next=nxt,
                f=fi,
                affine=isinstance(d2, Num) and d2.value == 0.0,
                k=k,
                kp=kp,
                kq=kq,
                kb=kb[i - 1],
                mu=mu,
                rho_p=rho,
                rho_q=rho,
                eps=tanh_eps,
                a=1.0,
                theta0=theta0,
                width=width,
                features=feats,
                grid=grid,
                centres=None if centres is None else centres[i - 1],
                robust=robust,
                patched=(compensation == "model" and eps is not None and i < N),
            )
        )
    return Chain(
        name="test",
        source="<test>",
        spec_hash="",
        plant_states=tuple(states),
        input=inp,
        chain_states=chain_states,
        mode=mode,
        steps=tuple(steps),
        p=p,
        q=q,
        coupling=coupling,
        compensation=compensation,
        nonsingular_eps=eps,
        quad_nodes=4,
        ramp=ramp,
        reference=None if reference is None else E._n(reference),
        nominal=f,
        plant=f,
        initial_state=(0.0,) * n,
        u0=0.1,
        sample_time=sample_time,
        t_final=1.0,
        newton_max_iter=newton_max_iter,
        newton_tol=1e-12,
        filter_omega=50.0,
        filter_damping=0.9,
        box={s: box for s in states},
        flow=flow,
    )


x1, x2, x3, u, t = V("x1"), V("x2"), V("x3"), V("u"), V("t")

# N = 3 nonlinear pure-feedback plant: step 1 non-affine (Newton), step 2 affine,
# step 3 non-affine in u (mode invert: Newton for u).
F_NONLIN = (
    0.5 * fn("sin", x1) + x2 + 0.2 * x2**3,
    x1 * x2 + (2.0 + fn("cos", x1)) * x3,
    x1 * x3 + (1.5 + 0.5 * fn("tanh", x2)) * u + u**3 / 7.0,
)


def f_nonlin_py(X, uu):
    a, b, c = X
    return np.array(
        [
            0.5 * math.sin(a) + b + 0.2 * b**3,
            a * b + (2.0 + math.cos(a)) * c,
            a * c + (1.5 + 0.5 * math.tanh(b)) * uu + uu**3 / 7.0,
        ]
    )


def nonlin_chain(**kw) -> Chain:
    kw.setdefault("mode", "invert")
    kw.setdefault("reference", 0.5 * fn("sin", t) + 0.2 * fn("cos", 2.0 * t))
    kw.setdefault("kb", (0.8, 2.0, 5.0))
    kw.setdefault("ramp", 1.0)
    return build_chain(F_NONLIN, ("x1", "x2", "x3"), "u", **kw)


def feasible_point(R: Reference, t, theta, rng, small=False):
    """X with z_i = kb_i tanh(zeta_i), zeta_i random (some inside the patch when small)."""
    N = R.N
    X = np.zeros(N)
    yd = R.yd_derivatives(t)[0]
    alpha_prev = yd
    for i, st in enumerate(R.chain.steps):
        zeta = rng.uniform(-0.04, 0.04) if (small and i % 2 == 0) else rng.uniform(-0.9, 0.9)
        X[i] = alpha_prev + st.kb * math.tanh(zeta)
        ev = R.evaluate(t, X, theta)
        alpha_prev = ev.alpha[i]
    return X


# --------------------------------------------------------------------------------------------
# import hygiene
# --------------------------------------------------------------------------------------------


def test_import_without_casadi():
    code = (
        "import sys; sys.modules['casadi'] = None\n"
        "import fxtgen.reference\n"
        "bad = [m for m in ('fxtgen.derive.law', 'fxtgen.derive.jets', 'fxtgen.derive.symbolic',"
        " 'fxtgen.analysis.analyze', 'scipy') if m in sys.modules]\n"
        "assert not bad, bad\n"
        "print('ok')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=str(__import__("pathlib").Path(__file__).resolve().parents[2]),
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


# --------------------------------------------------------------------------------------------
# patch polynomial
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("a", [0.6, 0.7, 1.4, 5.0 / 3.0])
def test_patch_n3_closed_form(a):
    b = fxt.patch_coefficients(a, 3)
    b5 = (a - 1) * (a - 3) / 8
    b3 = (a - 1) * (5 - a) / 4
    np.testing.assert_allclose(b, [1 - b3 - b5, b3, b5], rtol=0, atol=1e-14)


@pytest.mark.parametrize("N", [2, 3, 4, 5, 6])
@pytest.mark.parametrize("a", [0.6, 5.0 / 3.0])
def test_patch_matches_at_eps(N, a):
    e = 0.05
    b = fxt.patch_coefficients(a, N)
    coef = np.zeros(2 * N)
    coef[1::2] = b * e**a / e ** np.arange(1, 2 * N, 2)
    P = np.polynomial.Polynomial(coef)
    for j in range(N):  # value and derivatives 0..N-1 (at least 2) match s^a at s = e
        want = fxt._falling(a, j) * e ** (a - j)
        assert abs(P.deriv(j)(e) - want) <= 1e-11 * abs(want) + 1e-14
    # odd: P(-s) = -P(s), and the Series version agrees with the numpy polynomial inside
    s = Series([0.02, 0.3, -0.1])
    got = fxt.patched_spow(s, a, e, b)
    want = [
        P(0.02),
        P.deriv(1)(0.02) * 0.3,
        0.5 * P.deriv(2)(0.02) * 0.09 + P.deriv(1)(0.02) * -0.1,
    ]
    np.testing.assert_allclose(got.c, want, rtol=1e-12)
    # continuity of the Series across |s| = e: coefficients 0..N-1 (in the variable) agree
    inside = fxt.patched_spow(Series([e * (1 - 1e-13), 1.0] + [0.0] * (N - 1)), a, e, b)
    outside = fxt.patched_spow(Series([e, 1.0] + [0.0] * (N - 1)), a, e, b)
    np.testing.assert_allclose(inside.c[:N], outside.c[:N], rtol=1e-9)


# --------------------------------------------------------------------------------------------
# Series arithmetic
# --------------------------------------------------------------------------------------------

K = 8
FACT = np.array([math.factorial(k) for k in range(K + 1)], dtype=float)


def tvar(t0):
    return Series.variable(t0, K + 1)


def test_series_sin_exp():
    t0 = 0.37
    got = (ser.sin(tvar(t0)) * ser.exp(tvar(t0))).derivatives()
    want = [2 ** (k / 2) * math.exp(t0) * math.sin(t0 + k * math.pi / 4) for k in range(K + 1)]
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_series_tanh_atanh_log_pow():
    t0 = 0.43
    # tanh: d^(k+1) = (1 - y^2) d/dy of the k-th derivative as a polynomial in y
    y = math.tanh(t0)
    Pk = np.polynomial.Polynomial([0.0, 1.0])
    one_minus = np.polynomial.Polynomial([1.0, 0.0, -1.0])
    want = []
    for _ in range(K + 1):
        want.append(Pk(y))
        Pk = one_minus * Pk.deriv()
    np.testing.assert_allclose(ser.tanh(tvar(t0)).derivatives(), want, rtol=1e-12, atol=1e-12)
    # atanh: d^k = (k-1)!/2 ((1-t)^-k + (-1)^(k-1) (1+t)^-k)
    want = [math.atanh(t0)] + [
        math.factorial(k - 1) / 2 * ((1 - t0) ** -k + (-1) ** (k - 1) * (1 + t0) ** -k)
        for k in range(1, K + 1)
    ]
    np.testing.assert_allclose(ser.atanh(tvar(t0)).derivatives(), want, rtol=1e-12)
    # log: (-1)^(k-1) (k-1)! / t^k
    want = [math.log(t0)] + [
        (-1) ** (k - 1) * math.factorial(k - 1) / t0**k for k in range(1, K + 1)
    ]
    np.testing.assert_allclose(ser.log(tvar(t0)).derivatives(), want, rtol=1e-12)
    # pow, non-integer and negative integer exponents, also on a negative base
    for a in (0.6, 5.0 / 3.0, -3.0, 2.0):
        want = [fxt._falling(a, k) * t0 ** (a - k) for k in range(K + 1)]
        np.testing.assert_allclose((tvar(t0) ** a).derivatives(), want, rtol=1e-12)
    want = [fxt._falling(-3.0, k) * (-t0) ** (-3.0 - k) for k in range(K + 1)]
    np.testing.assert_allclose((tvar(-t0) ** -3.0).derivatives(), want, rtol=1e-12)
    # S_a on a negative argument: odd extension
    s = fxt.spow(tvar(-t0), 0.6).derivatives()
    want = [-fxt._falling(0.6, k) * t0 ** (0.6 - k) * (-1) ** k for k in range(K + 1)]
    np.testing.assert_allclose(s, want, rtol=1e-12)


def test_series_inverse_identities():
    # a smooth non-polynomial u(tau); forward function of inverse function = identity
    base = Series([0.3, 0.7, -0.4, 0.25, 0.1, -0.05, 0.02, 0.01, -0.003])
    pairs = [
        (ser.tan, ser.atan),
        (ser.sin, ser.asin),
        (ser.cos, ser.acos),
        (ser.sinh, ser.asinh),
        (ser.tanh, ser.atanh),
        (ser.exp, ser.log),
        (lambda v: v * v, ser.sqrt),
    ]
    for fwd, inv in pairs:
        np.testing.assert_allclose(fwd(inv(base)).c, base.c, rtol=1e-12, atol=1e-13)
    big = base + 1.5
    np.testing.assert_allclose(ser.cosh(ser.acosh(big)).c, big.c, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(
        ser.atan2(ser.sin(base), ser.cos(base)).c, base.c, rtol=1e-12, atol=1e-13
    )
    np.testing.assert_allclose(
        ser.atan2(2.0 * ser.sin(base + 2.5), 2.0 * ser.cos(base + 2.5)).c,
        (base + 2.5).c,
        rtol=1e-12,
        atol=1e-13,
    )
    np.testing.assert_allclose((base / ser.exp(base) * ser.exp(base)).c, base.c, rtol=1e-13)
    np.testing.assert_allclose(ser.abs_(-base).c, base.c)
    np.testing.assert_allclose(ser.min_(base, base + 1).c, base.c)
    np.testing.assert_allclose(ser.max_(base, base + 1).c, (base + 1).c)
    np.testing.assert_allclose((base ** (base * 0 + 2.5)).c, (base**2.5).c, rtol=1e-13)
    np.testing.assert_allclose((base ** (base + 1)).c, ser.exp((base + 1) * ser.log(base)).c)


def test_tanh_over_branches():
    for s0 in (0.5, -0.5):
        lo = fxt.tanh_over(Series([s0 * (1 - 1e-15), 1.0, 0.3, -0.2, 0.1, 0.05, 0.0]))
        hi = fxt.tanh_over(Series([s0, 1.0, 0.3, -0.2, 0.1, 0.05, 0.0]))
        np.testing.assert_allclose(lo.c, hi.c, rtol=1e-13, atol=1e-14)
    assert fxt.tanh_over(Series([0.0, 1.0])).c[0] == 1.0
    s = Series([0.2, 1.0, 0.0, 0.0])  # T(0.2 + tau) = tanh/s, derivatives vs big-branch formula
    np.testing.assert_allclose(fxt.tanh_over(s).c, (ser.tanh(s) / s).c, rtol=1e-12)


def test_symbolic_diff_against_series():
    a, b = V("a"), V("b")
    exprs = [
        fn("sin", a * b) + a**3 / (1 + b * b),
        fn("atan2", a, b) * fn("exp", -a),
        fn("sqrt", 1 + a * a) * fn("tanh", b - a) - fn("log", 2 + a),
        a**b,
        fn("asinh", a) + fn("acos", a / 3) + fn("atanh", a / 2) + fn("cosh", a * b),
        fn("min", a * a, b) + fn("max", a, b * b) + fn("abs", a - b),
    ]
    for e in exprs:
        for x in ("a", "b"):
            d = num.diff(e.node, x)
            vals = {"a": 0.6, "b": 1.3}
            env = {
                k: Series.variable(v, 2) if k == x else Series.constant(v, 2)
                for k, v in vals.items()
            }
            want = num.eval_expr(e.node, env).c[1]
            assert abs(num.eval_float(d, vals) - want) <= 1e-13 * (1 + abs(want))


def _walk(e: Expr, env: dict, length: int) -> Series:
    """Plain recursive evaluation over Series, every number its constant series (what the
    compiled closures of fxtgen.reference must reproduce exactly)."""
    if isinstance(e, Num):
        return Series.constant(e.value, length)
    if isinstance(e, Var):
        return env[e.name]
    if isinstance(e, Neg):
        return -_walk(e.operand, env, length)
    if isinstance(e, Binary):
        a, b = _walk(e.left, env, length), _walk(e.right, env, length)
        return {
            "+": lambda: a + b,
            "-": lambda: a - b,
            "*": lambda: a * b,
            "/": lambda: a / b,
            "^": lambda: a**b,
        }[e.op]()
    return ser.FUNCTIONS[e.fn](*(_walk(arg, env, length) for arg in e.args))


def _compile_cases():
    a, b = V("a"), V("b")
    return [
        (E(2.0) * 3.0) * a + (E(1.0) / 7.0) * b**3 - (E(0.5) * 9.8) * fn("sin", a),
        E(3.0) - a / 0.5 + E(2.0) / b - (-E(4.0)) * a,
        a**2 + b**3.0 + a**-2 + b**0.6,
        E(2.0) ** a + a**b + a ** (E(1.0) + 1.0) + E(0.0) ** E(0.0) * a,
        fn("tan", a) + fn("exp", b) + fn("log", b * b + 0.5) + fn("sqrt", a * a + 0.2),
        fn("sinh", a) * fn("cosh", b)
        + fn("tanh", a - b)
        + fn("asin", 0.3 * a)
        + fn("acos", 0.2 * b)
        + fn("atan", a * b),
        fn("asinh", a)
        + fn("acosh", a * a + 1.5)
        + fn("atanh", 0.4 * b)
        + fn("abs", a - b)
        + fn("sign", b) * a,
        fn("atan2", a, b)
        + fn("atan2", 1.5, a)
        + fn("atan2", b, 2.0)
        + fn("min", a, 0.5)
        + fn("max", 0.2, b)
        + fn("min", a, b)
        + fn("max", a * b, a),
        fn("sin", E(0.3) * 2.0) * a + fn("max", E(1.0), 2.0) * b,  # folded calls
    ]


def test_compiled_expressions_equal_the_tree_walk():
    rng = np.random.default_rng(3)
    for e in _compile_cases():
        for _ in range(5):
            for n in (1, 2, 4):
                env = {
                    "a": Series(np.r_[rng.uniform(0.2, 1.2), rng.normal(size=n - 1)]),
                    "b": Series(np.r_[rng.uniform(-1.5, -0.3), rng.normal(size=n - 1)]),
                }
                with np.errstate(all="ignore"):
                    want = _walk(e.node, env, n)
                    got = num.eval_expr(e.node, env)
                np.testing.assert_array_equal(got.c, want.c)
    assert num.eval_expr(Num(2.5), {"a": Series([1.0, 2.0, 3.0])}).c.tolist() == [2.5, 0, 0]


def test_values_path_equals_length_one_series():
    """Newton evaluates f on plain numbers: bitwise coefficient 0 of the Series evaluation."""
    rng = np.random.default_rng(4)
    for e in _compile_cases():
        for _ in range(20):
            vals = {"a": rng.uniform(0.2, 1.2), "b": rng.uniform(-1.5, -0.3)}
            with np.errstate(all="ignore"):
                want = _walk(e.node, {k: Series.constant(v, 1) for k, v in vals.items()}, 1)
                got = num.eval_float(e.node, vals)
            assert got == want.c[0] or (math.isnan(got) and math.isnan(want.c[0]))
    with np.errstate(all="ignore"):  # numpy's rules at 0, not ZeroDivisionError
        assert num.eval_float((E(1.0) / V("a")).node, {"a": 0.0}) == math.inf
        assert (Series([1.0, 2.0]) / 0.0).c.tolist() == [math.inf, math.inf]
        assert (
            num.eval_expr(
                (V("a") / V("b")).node, {"a": Series([1.0, 1.0]), "b": Series([0.0, 1.0])}
            ).c[0]
            == math.inf
        )


def test_batched_series_equal_row_by_row():
    """A batch (the quadrature nodes of the exact coupling, the RBF centres) gives bitwise what
    each of its rows gives alone."""
    rng = np.random.default_rng(5)
    for e in _compile_cases()[:-1]:
        batch = np.c_[rng.uniform(0.2, 1.2, 4), rng.normal(size=(4, 2))]
        b = Series([-0.7, 0.3, 0.1])
        with np.errstate(all="ignore"):
            got = num.eval_expr(e.node, {"a": Series(batch), "b": b})
            for q in range(4):
                row = num.eval_expr(e.node, {"a": Series(batch[q]), "b": b})
                np.testing.assert_array_equal(np.broadcast_to(got.c, (4, 3))[q], row.c)


# --------------------------------------------------------------------------------------------
# N = 2 linear chain: hand-derived closed form of alpha_1, alpha_1', alpha_2
# --------------------------------------------------------------------------------------------


def test_linear_chain_closed_form():
    centre = (0.3, -0.2)
    kb, k, kp, kq, p, q = 1.2, 1.1, 0.9, 0.8, 0.6, 5.0 / 3.0
    mu, rho, eps_r, b = 0.7, 0.05, 0.4, 1.5
    chain = build_chain(
        (x2, u),
        ("x1", "x2"),
        "u",
        reference=fn("sin", t),
        coupling="paper",
        eps=None,
        kb=(kb, 3.0),
        k=k,
        kp=kp,
        kq=kq,
        mu=mu,
        rho=rho,
        tanh_eps=eps_r,
        width=b,
        centres=[(centre,), ((0.1, 0.2, 0.0),)],
        p=p,
        q=q,
    )
    R = Reference(chain)
    S = lambda s, a: math.copysign(abs(s) ** a, s)  # noqa: E731
    rng = np.random.default_rng(1)
    for _ in range(5):
        tt = rng.uniform(0, 3)
        X = np.array([math.sin(tt) + rng.uniform(-0.8, 0.8), rng.uniform(-1, 1)])
        th = rng.uniform(0.0, 1.0, size=2)
        ev = R.evaluate(tt, X, th)
        assert ev.status == STATUS_OK
        X1, X2 = X
        th1 = th[0]
        yd, yd1, yd2 = math.sin(tt), math.cos(tt), -math.sin(tt)
        z = X1 - yd
        zeta = math.atanh(z / kb)
        m = kb / (kb**2 - z**2)
        P = math.exp(-2 * ((X1 - centre[0]) ** 2 + (yd - centre[1]) ** 2) / b**2)
        psi = math.sqrt(P)
        T = math.tanh(zeta * psi / eps_r)
        r = th1 * psi * T
        nu = -k * zeta - kp * S(zeta, p) - kq * S(zeta, q) - r
        alpha1 = yd1 + nu / m
        # derivative along x1' = x2, theta' = mu (phi - rho S_p(theta) - rho S_q(theta))
        dz = X2 - yd1
        dzeta = m * dz
        dm = 2 * kb * z * dz / (kb**2 - z**2) ** 2
        dP = P * (-4 / b**2) * ((X1 - centre[0]) * X2 + (yd - centre[1]) * yd1)
        dpsi = dP / (2 * psi)
        phi = zeta * psi * T
        dth = mu * (phi - rho * S(th1, p) - rho * S(th1, q))
        dT = (1 - T**2) * (dzeta * psi + zeta * dpsi) / eps_r
        dr = dth * psi * T + th1 * dpsi * T + th1 * psi * dT
        dnu = -(k + kp * p * abs(zeta) ** (p - 1) + kq * q * abs(zeta) ** (q - 1)) * dzeta - dr
        dalpha1 = yd2 + (dnu * m - nu * dm) / m**2
        assert ev.alpha_derivs[0].shape == (2,)
        np.testing.assert_allclose(ev.alpha_derivs[0], [alpha1, dalpha1], rtol=1e-12)
        assert abs(ev.theta_dot[0] - dth) <= 1e-13 * (1 + abs(dth))
        # alpha_2 = alpha_1' + nu_2/m_2 with the paper's coupling c_2 = zeta_1
        z2 = X2 - alpha1
        kb2 = 3.0
        zeta2 = math.atanh(z2 / kb2)
        m2 = kb2 / (kb2**2 - z2**2)
        c2 = (0.1, 0.2, 0.0)
        P2 = math.exp(-2 * ((X1 - c2[0]) ** 2 + (X2 - c2[1]) ** 2 + (yd - c2[2]) ** 2) / b**2)
        # step 2 features: x1, x2 (min(i, n) = 2 states) and yd
        assert chain.steps[1].features == ("x1", "x2", "yd")
        psi2 = math.sqrt(P2)
        r2 = th[1] * psi2 * math.tanh(zeta2 * psi2 / eps_r)
        nu2 = -k * zeta2 - kp * S(zeta2, p) - kq * S(zeta2, q) - zeta - r2
        assert abs(ev.control - (dalpha1 + nu2 / m2)) <= 1e-12 * (1 + abs(ev.control))


# --------------------------------------------------------------------------------------------
# exact coupling: V' = -sum zeta_i (k zeta_i + kp S_p + kq S_q + r_i) on the nominal model
# --------------------------------------------------------------------------------------------


def S_np(R: Reference, st: Step, s: float, a: float) -> float:
    e = R.chain.nonsingular_eps
    if st.patched and abs(s) < e:
        b = fxt.patch_coefficients(a, R.N)
        return e**a * sum(bm * (s / e) ** (2 * m + 1) for m, bm in enumerate(b))
    return math.copysign(abs(s) ** a, s)


def lyapunov_check(chain: Chain, f_py, seed: int, n_points: int = 6, small=False):
    R = Reference(chain)
    rng = np.random.default_rng(seed)
    N = R.N
    worst = 0.0
    for _ in range(n_points):
        tt = rng.uniform(0.2, 2.0)  # inside the ramp, so R(t) carries derivatives
        th = rng.uniform(0.0, 2.0, size=N)
        X = feasible_point(R, tt, th, rng, small=small)
        ev = R.evaluate(tt, X, th)
        assert ev.status == STATUS_OK, ev.status
        yd1 = R.yd_derivatives(tt)[1]
        # nominal closed loop: x_i' = f_i(x, x_{i+1}), x_N' = f_N(x, control) (or = v);
        # flow: compensated adds r_i / m_i to x_i' (i < N), which cancels r_i in V'
        Xdot = f_py(X, ev.control)
        Vdot = 0.0
        rhs = 0.0
        scale = 0.0
        for i, st in enumerate(chain.steps):
            dalpha_prev = yd1 if i == 0 else ev.alpha_derivs[i - 1][1]
            zeta = ev.zeta[i]
            m = st.kb / (st.kb**2 - ev.z[i] ** 2)
            cancelled = chain.flow == "compensated" and i < N - 1
            dzeta = m * (Xdot[i] + (ev.r[i] / m if cancelled else 0.0) - dalpha_prev)
            Vdot += zeta * dzeta
            term = zeta * (
                st.k * zeta
                + st.kp * S_np(R, st, zeta, chain.p)
                + st.kq * S_np(R, st, zeta, chain.q)
                + (0.0 if cancelled else ev.r[i])
            )
            rhs -= term
            scale += abs(zeta * dzeta) + abs(term)
        worst = max(worst, abs(Vdot - rhs) / scale)
    return worst


@pytest.mark.parametrize(
    "small,flow", [(False, "nominal"), (True, "nominal"), (False, "compensated")]
)
def test_lyapunov_identity_exact_coupling_invert(small, flow):
    chain = nonlin_chain(flow=flow)
    assert chain.implicit_steps == (1, 3)
    assert chain.N == 3 and [s.affine for s in chain.steps] == [False, True, False]
    worst = lyapunov_check(chain, f_nonlin_py, seed=2 + small, small=small)
    assert worst < 1e-11
    # the check discriminates: the paper's coupling does not cancel the cross terms
    paper = lyapunov_check(nonlin_chain(coupling="paper"), f_nonlin_py, seed=2, n_points=3)
    assert paper > 1e-3


def test_lyapunov_identity_extend_and_grid_factorised(monkeypatch):
    # the same plant with `input: extend` (N = 4, x4 = u, f4 = v); factorised RBF sum
    monkeypatch.setattr(fxt, "PLAIN_RBF_LIMIT", 0)
    chain = nonlin_chain(mode="extend", kb=(0.8, 2.0, 5.0, 20.0))
    assert chain.N == 4 and chain.implicit_steps == (1, 3)
    assert Reference(chain).terms._rbf[0][0] == "factorised"

    def f_py(X, v):
        return np.append(f_nonlin_py(X[:3], X[3]), v)

    assert lyapunov_check(chain, f_py, seed=5, n_points=4) < 1e-10


def test_rbf_plain_equals_factorised(monkeypatch):
    chain = nonlin_chain(nodes=4)
    R_plain = Reference(chain)
    monkeypatch.setattr(fxt, "PLAIN_RBF_LIMIT", 0)
    R_fact = Reference(chain)
    assert chain.steps[2].features == ("x1", "x2", "x3", "yd")
    Z = [
        Series([0.3, 0.2, -0.1]),
        Series([-0.7, 0.5, 0.2]),
        Series([0.1, 1.0, 0.0]),
        Series([0.4, -0.3, 0.05]),
    ]
    P1 = R_plain.terms._rbf_P(2, Z)
    P2 = R_fact.terms._rbf_P(2, Z)
    np.testing.assert_allclose(P1.c, P2.c, rtol=1e-13)
    # and against the brute-force sum (values only)
    g = np.array(chain.steps[2].grid[0])
    vals = [z.c[0] for z in Z]
    want = sum(
        math.exp(-2 * sum((v - c) ** 2 for v, c in zip(vals, cs, strict=True)))
        for cs in __import__("itertools").product(g, repeat=4)
    )
    assert abs(P1.c[0] - want) <= 1e-13 * want


def test_paper_coupling_and_filter_and_none_run():
    for kw in (
        {"coupling": "paper"},
        {"compensation": "filter", "eps": None},
        {"compensation": "none", "eps": None},
        {"robust": "young"},
    ):
        chain = nonlin_chain(**kw)
        R = Reference(chain)
        X = np.array([0.3, 0.1, -0.2])
        th = np.array([0.1, 0.2, 0.3])
        filt = np.array([0.05, 0.1, -0.3, 0.2]) if kw.get("compensation") == "filter" else None
        ev = R.evaluate(0.5, X, th, filt=filt)
        assert ev.status == STATUS_OK
        assert np.all(np.isfinite(ev.alpha))
        if kw.get("compensation") == "filter":
            om, dz = chain.filter_omega, chain.filter_damping
            want = [
                filt[1],
                om**2 * (ev.alpha[0] - filt[0]) - 2 * dz * om * filt[1],
                filt[3],
                om**2 * (ev.alpha[1] - filt[2]) - 2 * dz * om * filt[3],
            ]
            np.testing.assert_allclose(ev.filter_dot, want, rtol=1e-14)
            # w_2 = afd_2 + nu_2/m_2
            m2 = chain.steps[1].kb / (chain.steps[1].kb ** 2 - ev.z[1] ** 2)
            assert abs(ev.w[1] - (filt[1] + ev.nu[1] / m2)) < 1e-12 * (1 + abs(ev.w[1]))
        if kw.get("compensation") == "none":
            m3 = chain.steps[2].kb / (chain.steps[2].kb ** 2 - ev.z[2] ** 2)
            assert abs(ev.control - ev.nu[2] / m3) < 1e-12 * (1 + abs(ev.control))
            assert len(ev.a) == 0


# --------------------------------------------------------------------------------------------
# Newton and the implicit-function-theorem derivatives
# --------------------------------------------------------------------------------------------


def test_newton_solution_and_residual():
    chain = nonlin_chain()
    R = Reference(chain)
    rng = np.random.default_rng(7)
    for _ in range(4):
        th = rng.uniform(0, 1, 3)
        X = feasible_point(R, 0.8, th, rng)
        ev = R.evaluate(0.8, X, th)
        assert ev.status == STATUS_OK
        a1, u_sol = ev.a
        assert a1 == ev.alpha[0] and u_sol == ev.control
        f = f_nonlin_py([X[0], a1, X[2]], u_sol)
        assert abs(0.5 * math.sin(X[0]) + a1 + 0.2 * a1**3 - ev.w[0]) <= 1e-12 * (1 + abs(ev.w[0]))
        assert abs(f_nonlin_py(X, u_sol)[2] - ev.w[2]) <= 1e-12 * (1 + abs(ev.w[2]))
        assert f.shape == (3,) and ev.residual <= 1e-12 * (1 + np.max(np.abs(ev.w[[0, 2]])))
        # warm start at the solution: no iteration needed
        ev2 = R.evaluate(0.8, X, th, warm=ev.a)
        assert list(ev2.newton_iters) == [0, 0]
        np.testing.assert_allclose(ev2.alpha, ev.alpha, rtol=1e-12)


def closed_loop_rhs(R: Reference, tt, s):
    N = R.N
    X, th = s[:N], s[N:]
    ev = R.evaluate(tt, X, th)
    return np.concatenate([f_nonlin_py(X, ev.control), ev.theta_dot]), ev


def rk4(R, t0, s0, h, steps):
    s, tt = s0.copy(), t0
    for _ in range(steps):
        k1 = closed_loop_rhs(R, tt, s)[0]
        k2 = closed_loop_rhs(R, tt + h / 2, s + h / 2 * k1)[0]
        k3 = closed_loop_rhs(R, tt + h / 2, s + h / 2 * k2)[0]
        k4 = closed_loop_rhs(R, tt + h, s + h * k3)[0]
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        tt += h
    return s


def test_ift_derivatives_against_finite_differences_along_the_flow():
    chain = nonlin_chain()
    R = Reference(chain)
    rng = np.random.default_rng(11)
    t0 = 0.9
    th = np.array([0.4, 0.6, 0.2])
    X = feasible_point(R, t0, th, rng)
    s0 = np.concatenate([X, th])
    ev = R.evaluate(t0, X, th)

    def differences(H):
        sp = rk4(R, t0, s0, H / 8, 8)
        sm = rk4(R, t0, s0, -H / 8, 8)
        ap = R.evaluate(t0 + H, sp[:3], sp[3:]).alpha
        am = R.evaluate(t0 - H, sm[:3], sm[3:]).alpha
        return (ap - am) / (2 * H), (ap - 2 * ev.alpha + am) / H**2

    # central differences along the RK4 closed loop, Richardson-extrapolated (O(H^4))
    (d1a, d2a), (d1b, d2b) = differences(1e-3), differences(5e-4)
    d1, d2 = (4 * d1b - d1a) / 3, (4 * d2b - d2a) / 3
    # alpha_1 (implicit, Newton + IFT) with 2 derivatives, alpha_2 (affine) with 1
    a1 = ev.alpha_derivs[0]
    a2 = ev.alpha_derivs[1]
    assert a1.shape == (3,) and a2.shape == (2,) and ev.alpha_derivs[2].shape == (1,)
    assert abs(d1[0] - a1[1]) <= 1e-6 * (1 + abs(a1[1]))
    assert abs(d2[0] - a1[2]) <= 1e-6 * (1 + abs(a1[2]))
    assert abs(d1[1] - a2[1]) <= 1e-5 * (1 + abs(a2[1]))


# --------------------------------------------------------------------------------------------
# reference input and the discrete controller
# --------------------------------------------------------------------------------------------


def test_reference_input_matches_expression():
    expr_chain = nonlin_chain()
    input_chain = nonlin_chain(reference=None)
    Re, Ri = Reference(expr_chain), Reference(input_chain)
    tt = 1.3
    yd = Re.yd_derivatives(tt)
    s1, c1, s2, c2 = math.sin(tt), math.cos(tt), math.sin(2 * tt), math.cos(2 * tt)
    want = [0.5 * s1 + 0.2 * c2, 0.5 * c1 - 0.4 * s2, -0.5 * s1 - 0.8 * c2, -0.5 * c1 + 1.6 * s2]
    np.testing.assert_allclose(yd, want, rtol=1e-13)
    X, th = np.array([0.5, 0.2, 0.1]), np.array([0.1, 0.1, 0.1])
    e1, e2 = Re.evaluate(tt, X, th), Ri.evaluate(tt, X, th, yd=yd)
    np.testing.assert_allclose(e2.alpha, e1.alpha, rtol=1e-13)


def test_controller_status_and_hold():
    chain = nonlin_chain(theta0=0.05)
    ctl = ReferenceController(chain)
    assert ctl.last_u == 0.0 and ctl.status == STATUS_OK
    x = np.array([0.25, 0.1, 0.0])
    u0 = ctl.step(0.0, x)
    assert ctl.status == STATUS_OK and math.isfinite(u0)
    ev = ctl.last_evaluation
    np.testing.assert_allclose(ctl.theta, 0.05 + chain.sample_time * ev.theta_dot, rtol=1e-15)
    np.testing.assert_array_equal(ctl.warm, ev.a)
    u1 = ctl.step(chain.sample_time, x)
    assert ctl.status == STATUS_OK
    saved = (ctl.theta.copy(), ctl.warm.copy(), ctl.filt.copy(), ctl.u_ext)
    # NaN input: status 1, last good output, states untouched
    assert ctl.step(2 * chain.sample_time, np.array([np.nan, 0.1, 0.0])) == u1
    assert ctl.status == STATUS_NONFINITE
    # state outside the constraint: |z_1| >= kb_1
    assert ctl.step(2 * chain.sample_time, np.array([5.0, 0.1, 0.0])) == u1
    assert ctl.status == STATUS_CONSTRAINT
    assert ctl.step(math.inf, x) == u1 and ctl.status == STATUS_NONFINITE
    for a, b in zip(saved, (ctl.theta, ctl.warm, ctl.filt, ctl.u_ext), strict=True):
        np.testing.assert_array_equal(a, b)
    ctl.step(2 * chain.sample_time, x)
    assert ctl.status == STATUS_OK
    ctl.reset()
    assert ctl.last_u == 0.0 and not ctl.primed and np.all(ctl.theta == 0.05)


def test_controller_newton_failure_holds():
    chain = nonlin_chain(newton_max_iter=1)
    ctl = ReferenceController(chain)
    ctl.warm = np.array([50.0, -50.0])  # far from the solutions: one iteration cannot converge
    theta = ctl.theta.copy()
    assert ctl.step(0.0, np.array([0.25, 0.1, 0.0])) == 0.0
    assert ctl.status == STATUS_NEWTON
    np.testing.assert_array_equal(ctl.theta, theta)
    np.testing.assert_array_equal(ctl.warm, [50.0, -50.0])


def test_controller_extend_and_filter():
    chain = nonlin_chain(mode="extend", kb=(0.8, 2.0, 5.0, 50.0))
    ctl = ReferenceController(chain)
    assert ctl.last_u == chain.u0
    x = np.array([0.25, 0.1, 0.0])
    out = ctl.step(0.0, x)
    assert ctl.status == STATUS_OK and out == chain.u0  # extend: output is the state u
    v = ctl.last_evaluation.control
    assert ctl.u_ext == pytest.approx(chain.u0 + chain.sample_time * v, rel=1e-15)
    d = ctl.internal_derivative(0.001, x)
    assert d.shape == (chain.N + 1,) and d[chain.N] == ctl.last_evaluation.control

    chain = nonlin_chain(compensation="filter", eps=None)
    ctl = ReferenceController(chain)
    ctl.step(0.0, x)
    assert ctl.status == STATUS_OK and ctl.primed
    # primed: af_i = alpha_{i-1}, afd_i = 0 and then one Euler step with filter' = (0, 0, ..)
    ev = ctl.last_evaluation
    np.testing.assert_allclose(ctl.filt[0::2], ev.alpha[:-1], rtol=1e-15)
    np.testing.assert_array_equal(ctl.filt[1::2], 0.0)
    state = ctl.internal_state()
    assert state.shape == (3 + 4,)
    ctl.set_internal_state(state)
    np.testing.assert_array_equal(ctl.internal_state(), state)


# --------------------------------------------------------------------------------------------
# a batch of samples: the same Evaluations, bit for bit, as one sample at a time
# --------------------------------------------------------------------------------------------


def _batch_rows(R: Reference, rng, count: int, starts: bool = False):
    """Samples near the chain's errors' centre, with one of each kind the law branches on: z_1
    outside kb_1, a NaN measurement, a Newton start that cannot converge, zeta_i inside the
    patch, theta near its cap."""
    ch = R.chain
    rows = []
    for b in range(count):
        t = float(rng.uniform(0.0, 2.0))
        theta = rng.uniform(0.0, 1.0, ch.N)
        X = feasible_point(R, t, theta, rng, small=b % 3 == 0)
        warm = np.array(R.evaluate(t, X, theta).a, float)
        start = None
        if starts and ch.start_order:
            start = np.array(
                [
                    t - rng.uniform(0.0, 1.2 * ch.transition),
                    *rng.uniform(-1, 1, ch.start_order) * ch.steps[0].kb,
                    *rng.uniform(1, 3, ch.start_size - ch.start_order - 1) / ch.transition,
                ]
            )
        if b == 1:
            X[0] += 2.0 * ch.steps[0].kb  # CONSTRAINT (or the fallback)
        if b == 2:
            X[-1] = math.nan
        if b == 3 and warm.size:
            warm[:] = 1e300  # NEWTON
        if b == 4:
            theta[:] = 5.0  # past every theta cap
        rows.append((t, X, theta, warm, start))
    return rows


def _assert_same_evaluations(R: Reference, rows):
    t, X, theta, warm, start = (list(v) for v in zip(*rows, strict=True))
    starts = None if start[0] is None else np.array(start)
    batch = R.evaluate_batch(
        np.array(t), np.array(X), np.array(theta), warm=np.array(warm), start=starts
    )
    assert len(batch) == len(rows)
    seen = set()
    for got, (tb, Xb, thb, wb, sb) in zip(batch, rows, strict=True):
        want = R.evaluate(tb, Xb, thb, warm=wb, start=sb)
        seen.add(want.status)
        for key, value in vars(want).items():
            other = getattr(got, key)
            if key == "alpha_derivs":
                assert len(other) == len(value)
                for g, w in zip(other, value, strict=True):
                    np.testing.assert_array_equal(g, w)
            else:
                np.testing.assert_array_equal(other, value, err_msg=key)
    return seen


@pytest.mark.parametrize(
    "kw",
    [
        {},  # Newton at steps 1 and 3, exact coupling, patched S_p, S_q, the ramp R(t)
        {"coupling": "paper", "robust": "sign"},
        {"compensation": "filter", "eps": None},
        {"compensation": "none", "eps": None, "robust": "young"},
        {"mode": "extend", "kb": (0.8, 2.0, 5.0, 50.0)},
        {"flow": "compensated"},
    ],
)
def test_batch_equals_one_sample_at_a_time(kw):
    R = Reference(nonlin_chain(**kw))
    seen = _assert_same_evaluations(R, _batch_rows(R, np.random.default_rng(11), 12))
    assert {STATUS_OK, STATUS_CONSTRAINT, STATUS_NONFINITE} <= seen
    if R.implicit:
        assert STATUS_NEWTON in seen


def test_batch_equals_one_sample_at_a_time_fallback_caps_and_filter_rows():
    from dataclasses import replace

    chain = nonlin_chain()
    steps = tuple(replace(st, theta_max=0.8, dead_zone=0.05) for st in chain.steps)
    R = Reference(replace(chain, steps=steps, fallback=0.05))
    rows = _batch_rows(R, np.random.default_rng(12), 10)
    assert STATUS_CONSTRAINT in _assert_same_evaluations(R, rows)
    chain = nonlin_chain(compensation="filter", eps=None)
    R = Reference(chain)
    rows = _batch_rows(R, np.random.default_rng(13), 6)
    t, X, theta, warm, _ = (list(v) for v in zip(*rows, strict=True))
    filt = np.random.default_rng(14).uniform(-1, 1, (6, 2 * (chain.N - 1)))
    batch = R.evaluate_batch(np.array(t), np.array(X), np.array(theta), filt=filt, warm=warm)
    for b, got in enumerate(batch):
        want = R.evaluate(t[b], X[b], theta[b], filt=filt[b], warm=warm[b])
        np.testing.assert_array_equal(got.filter_dot, want.filter_dot)
        np.testing.assert_array_equal(got.alpha, want.alpha)
