"""Less work per step: shared RBF Gaussians with the grid recurrence, the powers of
one base from one log, the a_i-free parts of f_i hoisted out of Newton's residual. Each is
checked against the direct computation (the numpy reference stays the independent check of the
whole law: tests/derive/test_law.py, fxtgen verify)."""

from __future__ import annotations

import functools
import math
import re
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from fxtgen.codegen.build import Codegen
from fxtgen.codegen.printer import count_flops
from fxtgen.derive import jets as J
from fxtgen.derive.symbolic import to_sx
from fxtgen.laws.fxt import symbolic as fxt
from fxtgen.model.expr import Binary, Num, Var, hoist, names, to_text
from fxtgen.model.problem import Where
from fxtgen.pipeline import prepare
from fxtgen.spec.parser import parse_expr

ROOT = Path(__file__).resolve().parents[2]

#: (nodes, width) of the examples' grids and two more; recurrence: whether it qualifies
GRIDS = [
    (tuple(np.linspace(-2, 2, 5)), 1.0, True),  # paper x1, x2, yd
    (tuple(np.linspace(-6, 6, 5)), 1.0, False),  # paper x3: 3 widths apart, too wide
    (tuple(np.linspace(-0.5, 0.5, 5)), 0.5, True),  # robot x1
    (tuple(np.linspace(-1, 1, 5)), 0.5, True),  # robot x2
    (tuple(np.linspace(-3, 3, 5)), 1.0, False),  # nonaffine x2
    (tuple(np.linspace(-1, 1, 9)), 0.5, True),
    (tuple(np.linspace(-1, 1, 9)), 0.4, False),  # 2.5 widths from the middle: too wide
    ((-1.0, 0.0, 0.5, 1.0), 1.0, False),  # not equally spaced
]
X = np.concatenate([np.linspace(-12, 12, 241), [-1e3, -40.0, 40.0, 1e3, 1e300]])


def _series(x: ca.SX, v: ca.SX) -> J.Series:
    """x + v tau + v^2/2 tau^2 (a feature moving along the flow)."""
    return J.Series(lambda k: x if k == 0 else (v if k == 1 else (0.5 * v * v if k == 2 else 0.0)))


@functools.cache
def _gaussians(nodes, width, recurrence: bool) -> ca.Function:
    x, v = ca.SX.sym("x"), ca.SX.sym("v")
    g = -2.0 / width**2
    if recurrence:
        es = fxt.grid_gaussians(_series(x, v), nodes, g)
    else:
        es = []
        for c in nodes:
            d = _series(x, v) - c
            es.append(J.exp(g * (d * d)))
    return ca.Function("e", [x, v], [ca.vertcat(*[e[k] for e in es for k in range(4)])])


@pytest.mark.parametrize("nodes, width, qualifies", GRIDS)
def test_grid_gaussians_match_the_direct_exponentials(nodes, width, qualifies):
    fast, direct = _gaussians(nodes, width, True), _gaussians(nodes, width, False)
    n_exp = sum(fast.instruction_id(k) == ca.OP_EXP for k in range(fast.n_instructions()))
    assert n_exp == (2 if qualifies else len(nodes))
    for x in X:
        a = np.asarray(fast(x, 0.7)).ravel().reshape(len(nodes), 4)
        b = np.asarray(direct(x, 0.7)).ravel().reshape(len(nodes), 4)
        assert np.all(np.isfinite(a)), x
        scale = np.max(np.abs(b), axis=0)  # per Taylor order, over the grid
        # beyond the clamp radius every Gaussian is below exp(-NEGLIGIBLE) = 1e-46 (0 in float),
        # its Taylor coefficients below 1e-40 here
        assert np.all(np.abs(a - b) <= 1e-12 * scale + 1e-40), (x, a - b)


@pytest.mark.parametrize("nodes, width, qualifies", [gr for gr in GRIDS if gr[2]])
def test_grid_recurrence_is_safe_in_float(nodes, width, qualifies):
    """The value recurrence in float32 (as a float build computes it): finite for any state and
    within float precision of the Gaussians wherever they count."""
    f32 = np.float32
    g = -2.0 / width**2
    n = len(nodes)
    h = (nodes[-1] - nodes[0]) / (n - 1)
    m = (n - 1) // 2
    reach = (nodes[-1] - nodes[0]) / 2 + math.sqrt(fxt.NEGLIGIBLE / -g)
    xs = np.concatenate([np.linspace(-30, 30, 6001), [-1e30, -1e4, 1e4, 3e38]])
    with np.errstate(over="ignore", under="ignore"):
        for x in xs.astype(f32):
            d = f32(x) - f32(nodes[m])
            d = d if abs(d) < f32(reach) else f32(reach) * np.sign(d)
            up, e = np.exp(f32(-2.0 * g * h) * d), [None] * n
            down = f32(1) / up
            e[m] = np.exp(f32(g) * (d * d))
            for j in range(n - 1 - m):
                e[m + j + 1] = e[m + j] * (up * f32(math.exp(g * h * h * (2 * j + 1))))
            for j in range(m):
                e[m - j - 1] = e[m - j] * (down * f32(math.exp(g * h * h * (2 * j + 1))))
            e = np.array(e, dtype=f32)
            want = np.exp(g * (float(x) - np.array(nodes)) ** 2)
            assert np.all(np.isfinite(e)), x
            assert np.max(np.abs(e - want)) <= 2e-5 * max(want.max(), 1e-12) + 1e-12, x


def test_paper_example_call_counts():
    """47 exp and 12 pow per step in a plain derivation; now the Gaussians are shared and three of
    the four grids recur, and each S_p, S_q pair is one log and two exp."""
    law = prepare(str(ROOT / "examples" / "paper_example_a.yaml")).law
    c = Codegen(law, "double", "paper_example_a.yaml").render()["paper_example_a.c"]
    kernels = c[: c.index("static void start_offset")]  # per step (not the first step's c)
    assert re.findall(r"\bpow\(", kernels) == []
    # Gaussians: x1, x2, y_d by recurrence (2 each), x3 directly (5); the adaptation ramp 2;
    # the smooth start's blend (skipped after t0 + T) 4: its ramp and its fade; 6 pairs of
    # powers 2 each
    assert len(re.findall(r"\bexp\(", kernels)) == 3 * 2 + 5 + 2 + 4 + 6 * 2
    residuals = re.findall(r"static void residual\d\(.*?\n\}", kernels, flags=re.S)
    assert len(residuals) == 2 and not any(re.search(r"\b(sin|cos)\(", r) for r in residuals)


@pytest.mark.parametrize("a", [0.6, 5 / 3, 0.25])
def test_powers_by_log(a):
    """|s|^a as exp(a log|s|): within a few ulp of pow, 0 at 0, and the derivatives of pow."""
    x, v = ca.SX.sym("x"), ca.SX.sym("v")
    s = J.fabs(_series(x, v))
    f = ca.Function("p", [x, v], [ca.vertcat(*[J.powc(s, a, by_log=True)[k] for k in range(3)])])
    ref = ca.Function("q", [x, v], [ca.vertcat(*[J.powc(s, a)[k] for k in range(3)])])
    for xv in [1e-12, 0.01, 0.3, 1.0, 7.5, 1e6]:
        got, want = np.asarray(f(xv, 0.4)).ravel(), np.asarray(ref(xv, 0.4)).ravel()
        np.testing.assert_allclose(got, want, rtol=4e-15 * max(1.0, abs(a * math.log(xv))))
    assert float(f(0.0, 0.4)[0]) == 0.0


def test_hoist_splits_off_what_does_not_depend_on_the_variable():
    e = parse_expr(
        "2*x1*x2*(sin(x1) + x2^2) + x3 + x3^3/7 + 0.5*x3*cos(x1)",
        {"x1", "x2", "x3"},
        Where("t.yaml"),
    )
    body, parts = hoist(e, "x3")
    assert [to_text(p) for p in parts] == [
        "(((2.0 * x1) * x2) * (sin(x1) + (x2 ^ 2.0)))",
        "cos(x1)",
    ]
    assert "x3" not in set().union(*(names(p) for p in parts))
    env = {"x1": 0.3, "x2": -1.2, "x3": 0.7}
    sym = {k: ca.SX(v) for k, v in env.items()}
    held = {f"#{k}": to_sx(p, sym) for k, p in enumerate(parts)}
    assert float(to_sx(body, {**sym, **held})) == float(to_sx(e, sym))
    # a number or a bare name is not worth a memo slot; nothing free: nothing hoisted
    assert hoist(Binary("+", Var("x3"), Num(2.0)), "x3") == (Binary("+", Var("x3"), Num(2.0)), [])
    assert hoist(Binary("*", Var("x1"), Var("x3")), "x3")[1] == []


def test_values_shared_across_kernels_bit_identical(monkeypatch):
    """fxtgen.derive.share: a value a later kernel computes again (sin(x1), cos(x1) of f_2 at
    alpha_2,
    the RBF sums, ..) is read from the memo; the law's values are bit-identical to the kernels
    without sharing, and each sin and cos is evaluated once per step."""
    from fxtgen.derive import law as law_module

    spec = str(ROOT / "examples" / "paper_example_a.yaml")
    shared = prepare(spec).law
    monkeypatch.setattr(law_module, "share", lambda s, a, head, st, res, out: (st, res, out))
    plain = prepare(spec).law
    assert shared.nm > plain.nm
    rng = np.random.default_rng(3)
    for _ in range(20):
        X = rng.uniform([-1, -2, -5], [1, 2, 5])
        theta = rng.uniform(0, 2, 3)
        t = rng.uniform(0, 4)
        start = shared.start_at(rng.uniform(0, 1), rng.uniform([-1, -2, -5], [1, 2, 5]))
        a = shared.evaluate(t, X, theta, start=start)
        b = plain.evaluate(t, X, theta, start=start)
        assert a["status"] == b["status"]
        if a["complete"]:
            for key in ("control", "theta_dot", "z", "zeta", "alpha"):
                assert np.array_equal(a[key], b[key]), key
    c = Codegen(shared, "double", "paper_example_a.yaml").render()["paper_example_a.c"]
    kernels = c[: c.index("static void start_offset")]  # the first step's c: sin(t) too
    # sin(x1), sin(t), cos(t) in stage 1, cos(x1) (first needed by x1'') in stage 2, once each
    assert len(re.findall(r"\b(sin|cos)\(", kernels)) == 4
    ops = sum(sum(count_flops(f).values()) for f in [*shared.stages, shared.output])
    plain_ops = sum(sum(count_flops(f).values()) for f in [*plain.stages, plain.output])
    assert ops <= plain_ops - 40


def test_smooth_start_blend_is_its_own_kernel_and_zero_after_the_start():
    """The smooth start's offset (1 - R_T(t - t0)) P(t - t0) is computed by its own kernel (the
    first memo entries), which the C skips from t0 + T on: there the kernel gives exactly 0 in
    every Taylor coefficient, so the skip changes nothing; before, it is the blend."""
    law = prepare(str(ROOT / "examples" / "paper_example_a.yaml")).law
    T = law.chain.transition
    assert law.blend is not None and law.nb == law.memo_offsets[0] >= 2
    X, theta = [0.3, -0.2, 0.1], [0.1, 0.2, 0.3]
    start = law.start_at(0.25, [-0.5, 0.8, 1.0])
    for t in [start[0] + T, start[0] + T + 1e-9, start[0] + T + 7.0]:
        b = np.asarray(law.blend(law.state_vector(t, X, theta, start=start))).ravel()
        assert np.all(b == 0.0), t
    b = np.asarray(law.blend(law.state_vector(start[0], X, theta, start=start))).ravel()
    assert b[0] == start[1] and np.any(b[1:] != 0.0)  # at t0: the offset itself
    c = Codegen(law, "double", "paper_example_a.yaml").render()["paper_example_a.c"]
    assert "blend(s, m);" in c
    stages = re.findall(r"static void stage\d\(.*?\n\}", c, flags=re.S)
    t0 = rf"\bs\[{law.ns - law.chain.start_size}\]"  # t0 is read by the blend only
    assert len(stages) == 2 and not any(re.search(t0, st) for st in stages)
