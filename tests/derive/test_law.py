"""The CasADi derivation (fxtgen/law.py + jets.py) against the independent numpy reference, on
the examples and on small specs covering every option, plus the exact-coupling Lyapunov
identity evaluated on the CasADi kernels alone."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from run_cache import per_run
from specs import analyze_text, spec_text

from fxtgen.analysis.analyze import analyze
from fxtgen.derive.law import derive
from fxtgen.evaluate.verify import KEYS, admissible_points
from fxtgen.reference import Reference
from fxtgen.spec.load import load_spec

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
TOL = 1e-10


def rel(c, r) -> float:
    c, r = np.atleast_1d(np.asarray(c, float)), np.atleast_1d(np.asarray(r, float))
    assert c.shape == r.shape, (c.shape, r.shape)
    if c.size == 0:
        return 0.0
    return float(np.max(np.abs(c - r) / np.maximum(1.0, np.abs(r))))


@per_run
def example_law(name: str):
    an = analyze(load_spec(EXAMPLES / f"{name}.yaml"))
    return derive(an.chain)


@per_run  # the option laws: each derived once for all workers (tests/run_cache.py)
def text_law(text: str):
    return derive(analyze_text(text).chain)


def law_of(plant="affine2", **opts):
    return text_law(spec_text(plant, **opts))


def point_args(pt: dict) -> tuple[tuple, dict]:
    """(t, X, theta), {yd, filt, warm, start} of a point, as evaluate takes them."""
    return (pt["t"], pt["X"], pt["theta"]), {
        "yd": pt["yd"],
        "filt": pt["filt"],
        "warm": pt["warm"],
        "start": pt.get("start"),
    }


#: the keywords of the points that evaluate_batch takes one row per point of
ROWS = ("yd", "filt", "warm", "start")


def reference_rows(ref: Reference, pts: list[dict]) -> list:
    """The reference's Evaluation at every point: one :meth:`Reference.evaluate_batch` (bit for
    bit the per-point :meth:`Reference.evaluate`, tests/derive/test_reference.py) when the
    points agree on which keywords they give, else one call a point."""
    given = {k: [pt.get(k) is not None for pt in pts] for k in ROWS}
    if not all(all(g) or not any(g) for g in given.values()):
        return [ref.evaluate(*args, **kw) for args, kw in map(point_args, pts)]
    rows = {k: [pt[k] for pt in pts] if all(g) else None for k, g in given.items()}
    return ref.evaluate_batch(
        [pt["t"] for pt in pts], [pt["X"] for pt in pts], [pt["theta"] for pt in pts], **rows
    )


def compare(law, count: int, seed: int = 0, points=None) -> dict:
    """Worst relative error per output key over ``count`` admissible points."""
    ref = Reference(law.chain)
    worst = dict.fromkeys(KEYS, 0.0)
    pts = admissible_points(law, count, seed, starts=True) if points is None else points
    assert len(pts) == count
    for pt, r in zip(pts, reference_rows(ref, pts), strict=True):
        args, kw = point_args(pt)
        c = law.evaluate(*args, **kw)
        assert c["status"] == r.status == 0, (c["status"], r.status, pt)
        for key in KEYS:
            e = rel(c[key], getattr(r, key))
            assert e <= TOL, f"{key}: {e:.3g} at {pt}"
            worst[key] = max(worst[key], e)
    return worst


# -------------------------------------------------------------------------------- examples
@pytest.mark.parametrize("name", ["paper_example_a", "robot_link", "nonaffine_benchmark"])
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_examples_200_points(name):
    worst = compare(example_law(name), 200, seed=1)
    assert max(worst.values()) <= TOL


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper_example_a", "robot_link", "nonaffine_benchmark"])
def test_examples_1000_points(name):
    worst = compare(example_law(name), 1000, seed=0)
    assert max(worst.values()) <= TOL


def test_examples_chain_shapes():
    # the comparisons above exercise affine, Newton and extended chains
    a = example_law("paper_example_a").chain
    b = example_law("nonaffine_benchmark").chain
    r = example_law("robot_link").chain
    assert (a.mode, a.N, a.implicit_steps) == ("affine", 3, (1, 2))
    assert (b.mode, b.N, b.implicit_steps) == ("extend", 3, (1, 2))
    assert (r.mode, r.N, r.implicit_steps) == ("affine", 2, ())


# ------------------------------------------------------------------------- option coverage
def _point_for(law, pt: dict) -> dict:
    """``pt`` adapted to ``law``'s augmented state (filter states / yd added or dropped)."""
    ch = law.chain
    out = dict(pt)
    if ch.compensation == "filter" and pt["filt"] is None:
        out["filt"] = np.linspace(-0.5, 0.5, 2 * (ch.N - 1))
    if ch.compensation != "filter":
        out["filt"] = None
    if ch.reference is None and pt["yd"] is None:
        out["yd"] = np.array([math.sin(pt["t"] + k * math.pi / 2) for k in range(ch.N + 1)])
    if ch.reference is not None:
        out["yd"] = None
    if len(pt["warm"]) != law.na:
        out["warm"] = np.zeros(law.na)
    return out


def max_difference(law_a, law_b, key: str, count: int = 30) -> float:
    """max |a - b| of output ``key`` over points admissible for ``law_a`` where both succeed."""
    diff, both = 0.0, 0
    for pt in admissible_points(law_a, count, seed=7):
        ea = law_a.evaluate(
            pt["t"], pt["X"], pt["theta"], yd=pt["yd"], filt=pt["filt"], warm=pt["warm"]
        )
        q = _point_for(law_b, pt)
        eb = law_b.evaluate(q["t"], q["X"], q["theta"], yd=q["yd"], filt=q["filt"], warm=q["warm"])
        if ea["status"] == 0 and eb["status"] == 0:
            both += 1
            diff = max(diff, float(np.max(np.abs(np.atleast_1d(ea[key]) - np.atleast_1d(eb[key])))))
    assert both >= count // 3, f"only {both} common admissible points"
    return diff


OPTIONS = {
    # id: (plant, options)
    "coupling-paper": ("mixed3", {"coupling": "paper"}),
    "coupling-exact": ("mixed3", {"coupling": "exact"}),
    "comp-none": ("mixed3", {"compensation": "none"}),
    "comp-filter": ("mixed3", {"compensation": "filter", "filter": {"omega": 20, "damping": 0.7}}),
    "comp-model": ("mixed3", {"compensation": "model"}),
    "robust-young": ("mixed3", {"robust": "young", "adaptation": {"a": 0.7}}),
    "robust-tanh": ("mixed3", {"robust": "tanh", "adaptation": {"eps": 0.3}}),
    "robust-sign-none": ("affine2", {"robust": "sign", "compensation": "none"}),
    "robust-sign-filter": (
        "nonaffine2",
        {"robust": "sign", "compensation": "filter", "input": "invert"},
    ),
    "robust-sign-N1-model": ("scalar1", {"robust": "sign", "compensation": "model"}),
    "nonsingular-none": ("mixed3", {"nonsingular": "none", "transition": 0}),
    "nonsingular-patched": ("mixed3", {"nonsingular": {"eps": 0.3}}),
    "input-invert": ("nonaffine2", {"input": "invert"}),
    "input-extend": ("nonaffine2", {"input": "extend"}),
    "input-extend-affine": ("affine2", {"input": "extend"}),
    "reference-input": ("mixed3", {"reference": "input"}),
    "reference-input-extend": ("nonaffine2", {"reference": "input"}),
    "centres-listed": (
        "mixed3",
        {"nn": {"centres": [[0, 0, 0, 0], [0.5, -0.5, 1, 0.3], [-1, 1, -2, -0.5]], "width": 1.3}},
    ),
    "per-step-lists": (
        "mixed3",
        {
            "gains": "spec",  # the lists as written (gains: auto would raise k for damping)
            "k": [1, 2, 1.5],
            "kp": [0.5, 1, 2],
            "kq": [2, 1, 0.5],
            "nn": {"nodes": [2, 3, 4], "width": [0.8, 1.0, 1.5]},
            "adaptation": {
                "mu": [1, 2, 3],
                "rho_p": [0.1, 0.01, 0.2],
                "rho_q": [0.05, 0.2, 0.01],
                "eps": [0.1, 0.2, 0.3],
                "theta0": [0, 0.5, 1],
            },
        },
    ),
    "ramp-0": ("mixed3", {"adaptation": {"ramp": 0}}),
    "theta-max": ("mixed3", {"adaptation": {"theta_max": 0.5, "mu": 20}}),
    "ramp-2": ("mixed3", {"adaptation": {"ramp": 2}}),
    "newton-few-iterations": ("nonaffine2", {"newton": {"max_iter": 8, "tol": 1e-13}}),
    "quad-nodes-1": ("nonaffine2", {"quad_nodes": 1}),
    "p-q": ("mixed3", {"p": 0.3, "q": 2.5}),
    "sparse-constant-reference": ("integrators2", {"reference": "0.25"}),
    "sparse-extend": ("integrators2", {"input": "extend", "reference": "0.1*t"}),
    "sparse-newton": ("sparse3", {"reference": "0"}),
}


def _options_law(key):
    plant, opts = OPTIONS[key]
    opts = dict(opts)
    ref = opts.pop("reference", "sin(t)")
    return text_law(spec_text(plant, reference=ref, t_final=4.0, **opts))


@pytest.mark.parametrize("key", list(OPTIONS))
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_options_agree_with_reference(key):
    law = _options_law(key)
    worst = compare(law, 100, seed=3)
    assert max(worst.values()) <= TOL


@pytest.mark.slow  # over 6 s on a busy 2-core host (91 s)
def test_option_layouts():
    """The option specs resolve to what their names claim (so the coverage is real)."""
    ch = {k: _options_law(k).chain for k in OPTIONS}
    assert ch["coupling-paper"].coupling == "paper" and ch["coupling-exact"].coupling == "exact"
    assert ch["comp-filter"].compensation == "filter"
    assert _options_law("comp-filter").ns == 1 + 3 + 3 + 4 + 2  # + (t0, c) of the smooth start
    assert ch["comp-none"].implicit_steps == () and ch["comp-model"].implicit_steps == (2,)
    assert [s.robust for s in ch["robust-sign-N1-model"].steps] == ["sign"]
    assert ch["robust-sign-filter"].implicit_steps == (1, 2)
    assert [s.patched for s in ch["nonsingular-patched"].steps] == [True, True, False]
    assert [s.patched for s in ch["nonsingular-none"].steps] == [False] * 3
    assert ch["nonsingular-none"].nonsingular_eps is None
    plain = _options_law("nonsingular-none")  # transition: 0: no smooth start compiled in
    assert plain.start is None and plain.ns == 1 + 3 + 3
    patched = _options_law("nonsingular-patched")  # both branches of the patch are hit
    zeta = np.array(
        [
            patched.evaluate(p["t"], p["X"], p["theta"], warm=p["warm"])["zeta"]
            for p in admissible_points(patched, 100, seed=3)
        ]
    )
    inside = (np.abs(zeta[:, :2]) < 0.3).sum(axis=0)
    assert np.all(inside >= 10) and np.all(inside <= 90)
    assert (ch["input-invert"].mode, ch["input-invert"].N) == ("invert", 2)
    assert ch["input-invert"].implicit_steps == (1, 2)
    assert (ch["input-extend"].mode, ch["input-extend"].N) == ("extend", 3)
    assert (ch["input-extend-affine"].mode, ch["input-extend-affine"].N) == ("extend", 3)
    assert ch["reference-input"].reference is None
    assert _options_law("reference-input").ns == 1 + 3 + 3 + 4
    assert ch["centres-listed"].steps[1].grid is None
    assert ch["centres-listed"].steps[1].centres[1] == (0.5, -0.5, 0.3)
    st = ch["per-step-lists"].steps
    assert [s.k for s in st] == [1, 2, 1.5] and [len(s.grid[0]) for s in st] == [2, 3, 4]
    assert [s.theta0 for s in st] == [0, 0.5, 1] and [s.width for s in st] == [0.8, 1, 1.5]
    assert ch["ramp-2"].ramp == 2 and ch["ramp-0"].ramp == 0
    assert ch["newton-few-iterations"].newton_max_iter == 8
    assert ch["quad-nodes-1"].quad_nodes == 1


@pytest.mark.parametrize(
    "a, b, key",
    [
        ("coupling-paper", "coupling-exact", "control"),
        ("comp-none", "comp-model", "control"),
        ("comp-filter", "comp-model", "control"),
        ("comp-filter", "comp-none", "control"),
        ("robust-young", "robust-tanh", "theta_dot"),
        ("robust-young", "robust-tanh", "control"),
        ("nonsingular-none", "nonsingular-patched", "control"),
        ("centres-listed", "comp-model", "theta_dot"),
        ("per-step-lists", "comp-model", "control"),
        ("ramp-2", "ramp-0", "theta_dot"),
        ("reference-input", "comp-model", "control"),
        ("quad-nodes-1", "input-extend", "control"),
        ("p-q", "comp-model", "control"),
    ],
)
def test_options_change_the_result(a, b, key):
    assert max_difference(_options_law(a), _options_law(b), key) > 1e-6


def test_sign_robust_differs_from_tanh():
    sign = _options_law("robust-sign-none")
    tanh = law_of("affine2", compensation="none")
    assert max_difference(sign, tanh, "control") > 1e-6


def test_invert_and_extend_outputs():
    """invert returns u solving f_2(x, u) = w_2; extend returns v = u' (a different number)."""
    inv = _options_law("input-invert")
    pts = admissible_points(inv, 5, seed=2)
    for pt in pts:
        ev = inv.evaluate(pt["t"], pt["X"], pt["theta"], warm=pt["warm"])
        x1, x2 = pt["X"]
        u = ev["control"]
        stage_outs, _, _ = inv.symbolic(inv.state_vector(pt["t"], pt["X"], pt["theta"]), ev["a"])
        w2 = float(ca.DM(stage_outs[1])[0])
        assert abs(x1 * x2 + u + u**3 / 7 - w2) <= 1e-10 * (1 + abs(w2))
        assert ev["a"][1] == pytest.approx(u, abs=1e-12)


def test_ramp_inside_and_outside():
    law = _options_law("ramp-2")
    pts = admissible_points(law, 100, seed=3)
    ts = np.array([p["t"] for p in pts])
    assert np.any(ts < 2.0) and np.any(ts > 2.0)  # both branches of R(t) are compared
    # outside the ramp R = 1: theta' equals that of the ramp-free law; inside it is smaller
    flat = _options_law("ramp-0")
    inside = outside = 0
    for pt in pts:
        a = law.evaluate(pt["t"], pt["X"], pt["theta"], warm=pt["warm"])
        b = flat.evaluate(pt["t"], pt["X"], pt["theta"], warm=pt["warm"])
        if b["status"] != 0:
            continue
        if pt["t"] > 2.0:
            np.testing.assert_allclose(a["theta_dot"][-1], b["theta_dot"][-1], rtol=1e-12)
            outside += 1
        elif pt["t"] < 1.5 and abs(b["theta_dot"][-1]) > 1e-3:
            assert abs(a["theta_dot"][-1]) < abs(b["theta_dot"][-1])
            inside += 1
    assert inside > 5 and outside > 5
    # t = 0 exactly (t_final = 0 makes every sampled t zero): R = 0 on both sides
    at0 = derive(replace(law.chain, t_final=0.0))
    pts0 = admissible_points(at0, 10, seed=1)
    assert all(p["t"] == 0.0 for p in pts0)
    compare(at0, 10, points=pts0)
    for pt in pts0:
        np.testing.assert_array_equal(
            at0.evaluate(0.0, pt["X"], pt["theta"], warm=pt["warm"])["theta_dot"], 0.0
        )


def test_newton_failure_status_agrees():
    """max_iter = 1 from a cold start: both sides report NEWTON (3) at the same points."""
    good = _options_law("input-invert")
    law = derive(replace(good.chain, newton_max_iter=1))
    ref = Reference(law.chain)
    fails = 0
    for pt in admissible_points(good, 40, seed=4):
        c = law.evaluate(pt["t"], pt["X"], pt["theta"], warm=np.zeros(2))
        r = ref.evaluate(pt["t"], pt["X"], pt["theta"], warm=np.zeros(2))
        assert c["status"] == r.status
        fails += c["status"] == 3
    assert fails > 10


def test_nonsingular_none_away_from_zero():
    law = _options_law("nonsingular-none")
    pts = admissible_points(law, 100, seed=3)
    assert (
        min(
            float(np.min(np.abs(law.evaluate(p["t"], p["X"], p["theta"], warm=p["warm"])["zeta"])))
            for p in pts
        )
        > 0
    )


# ------------------------------------------------------------------- the Lyapunov identity
def S(st, s: float, a: float, eps, N: int) -> float:
    """S_a, patched like the law where it patches zeta_i (docs section 4): inside the step's own
    patch_eps (noise bands, gains: auto's last step) or the chain's eps at a patched step."""
    from fxtgen.laws.fxt.symbolic import patch_coefficients

    eps = st.patch_eps if st.patch_eps is not None else (eps if st.patched else None)
    if eps is not None and abs(s) < eps:
        b = patch_coefficients(a, N)
        return eps**a * sum(bm * (s / eps) ** (2 * m + 1) for m, bm in enumerate(b))
    return math.copysign(abs(s) ** a, s)


def _flow_derivatives(law):
    """Function (s, a, sdot) -> d/dt of the output kernel along sdot, Newton solutions
    differentiated by the implicit function theorem (all in CasADi)."""
    s = ca.SX.sym("s", law.ns)
    a = ca.SX.sym("a", law.na)
    sdot = ca.SX.sym("sdot", law.ns)
    stage_outs, out, m = law.symbolic(s, a)
    if law.na:
        G = ca.vertcat(
            *[res(s, a, m)[0] - st[0] for st, res in zip(stage_outs, law.residuals, strict=True)]
        )
        adot = -ca.solve(ca.jacobian(G, a), ca.jtimes(G, s, sdot))
        d = ca.jtimes(out, s, sdot) + ca.jtimes(out, a, adot)
    else:
        d = ca.jtimes(out, s, sdot)
    return ca.Function("d", [s, a, sdot], [d])


def lyapunov_residual(law, count: int, seed: int, power=S) -> float:
    """max over points of |V' - rhs| / scale with V' along the nominal closed loop, rhs with
    the fixed-time terms ``power`` (S: patched as the law's)."""
    ch = law.chain
    N = ch.N
    ref = Reference(ch)
    dfun = _flow_derivatives(law)
    fx = ca.SX.sym("x", N)
    ctl = ca.SX.sym("c")
    from fxtgen.derive.symbolic import to_sx

    env = dict(zip(ch.chain_states, [fx[j] for j in range(N)], strict=True))
    rhs_flow = []
    for j, st in enumerate(ch.steps):
        env_j = dict(env)
        env_j[st.next] = fx[j + 1] if j < N - 1 else ctl
        rhs_flow.append(ctl if st.next == "v" else to_sx(st.f, env_j))
    flow = ca.Function("flow", [fx, ctl], [ca.vertcat(*rhs_flow)])
    worst = 0.0
    for pt in admissible_points(law, count, seed):
        ev = law.evaluate(pt["t"], pt["X"], pt["theta"], warm=pt["warm"])
        assert ev["status"] == 0
        s = law.state_vector(pt["t"], pt["X"], pt["theta"])
        Xdot = np.asarray(flow(pt["X"], ev["control"]), float).ravel()
        r = ref.evaluate(pt["t"], pt["X"], pt["theta"], warm=pt["warm"]).r
        # flow: compensated: x_i' = f_i + r_i / m_i (i < N), and r_i cancels in V'
        cancelled = [ch.flow == "compensated" and i < N - 1 for i in range(N)]
        for i, st in enumerate(ch.steps):
            if cancelled[i]:
                Xdot[i] += r[i] * (st.kb**2 - ev["z"][i] ** 2) / st.kb
        sdot = np.concatenate(
            [[1.0], Xdot, ev["theta_dot"], np.zeros(law.ns - 1 - 2 * N)]
        )  # the smooth start's (t0, c)
        dout = law.split_output(np.asarray(dfun(s, ev["a"], sdot), float).ravel())
        dalpha = dout["alpha"]
        yd1 = ref.yd_derivatives(pt["t"])[1]
        Vdot = rhs = scale = 0.0
        for i, st in enumerate(ch.steps):
            z, zeta = ev["z"][i], ev["zeta"][i]
            m = st.kb / (st.kb**2 - z**2)
            dzeta = m * (Xdot[i] - (yd1 if i == 0 else dalpha[i - 1]))
            # the jacobian route agrees with the chain rule through z: zeta' = m z'
            assert abs(dout["zeta"][i] - dzeta) <= 1e-8 * (1 + abs(dzeta))
            term = zeta * (
                st.k * zeta
                + st.kp * power(st, zeta, ch.p, ch.nonsingular_eps, N)
                + st.kq * power(st, zeta, ch.q, ch.nonsingular_eps, N)
                + (0.0 if cancelled[i] else r[i])
            )
            Vdot += zeta * dzeta
            rhs -= term
            scale += abs(zeta * dzeta) + abs(term)
        worst = max(worst, abs(Vdot - rhs) / scale)
    return worst


LYAP = {
    "mixed3": ("mixed3", {"adaptation": {"ramp": 2}}),
    "mixed3-patched-wide": ("mixed3", {"nonsingular": {"eps": 0.6}}),
    "nonaffine2-extend": ("nonaffine2", {}),
    "nonaffine2-invert": ("nonaffine2", {"input": "invert", "robust": "young"}),
    "mixed3-nominal-flow": ("mixed3", {"flow": "nominal"}),
}


@pytest.mark.parametrize("key", list(LYAP))
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_lyapunov_identity_on_casadi_law(key):
    plant, opts = LYAP[key]
    law = text_law(spec_text(plant, coupling="exact", compensation="model", t_final=4.0, **opts))
    assert lyapunov_residual(law, 12, seed=5) <= 1e-9


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_lyapunov_identity_discriminates_paper_coupling():
    law = text_law(spec_text("mixed3", coupling="paper", compensation="model"))
    assert lyapunov_residual(law, 4, seed=5) > 1e-3


def test_lyapunov_identity_on_example():
    assert lyapunov_residual(example_law("paper_example_a"), 8, seed=6) <= 1e-9


@pytest.mark.slow  # 24 points of the paper example, twice
def test_lyapunov_identity_holds_with_the_last_steps_patch():
    """gains: auto patches the paper example's step N (its sensor quantum): the identity holds
    with the patched powers of zeta_N and not with the raw ones (points inside the patch)."""
    law = example_law("paper_example_a")
    assert law.chain.steps[-1].patch_eps == 0.05
    N = law.chain.N

    def raw_last(st, s, a, eps, n):
        return S(replace(st, patch_eps=None) if st.index == N else st, s, a, eps, n)

    assert lyapunov_residual(law, 24, seed=6) <= 1e-9
    assert lyapunov_residual(law, 24, seed=6, power=raw_last) > 1e-6


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_projection_keeps_theta_below_theta_max():
    """`adaptation.theta_max`: the smooth projection holds theta_i near theta_max in a closed
    loop where the unprojected theta grows past it (numpy reference step semantics)."""
    from fxtgen.reference import ReferenceController
    from fxtgen.sim.closed_loop import plant_rk4

    grown = []
    for theta_max in (None, 0.05):
        extra = {} if theta_max is None else {"theta_max": theta_max}
        chain = analyze_text(
            spec_text("affine2", adaptation={"mu": 50, **extra}, transition=0)
        ).chain  # the initial error drives theta
        ctl = ReferenceController(chain)
        rk4 = plant_rk4(chain, chain.sample_time)
        x = np.array(chain.initial_state, float)
        peak = 0.0
        for k in range(1500):
            t = k * chain.sample_time
            u = ctl.step(t, x)
            x = np.asarray(rk4(t, x, u), float).ravel()
            peak = max(peak, float(np.max(ctl.theta)))
        grown.append(peak)
    assert grown[0] > 0.1, "theta never reached the bound: the test would be vacuous"
    # continuous time stops at theta_max; the forward-Euler step (h mu phi here ~5e-3) can
    # carry theta at most one step into [theta_max, 1.1 theta_max]
    assert grown[1] <= 0.05 * 1.1
