"""`controller.gains: auto` (fxtgen/laws/fxt/gains.py): the closed-form
sample-time limits against independent computations, the spec option, the header, and a
sampled loop in C that the limits make stable."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from specs import analyze_text, spec_text

from fxtgen.errors import SpecError
from fxtgen.laws.fxt import gains as S

ROOT = Path(__file__).resolve().parents[2]


def test_feature_peak_is_the_maximum_of_P_over_the_feature_box():
    an = analyze_text(spec_text("mixed3", kb="auto"))
    rng = np.random.default_rng(1)
    for st in an.chain.steps:
        nodes = [np.asarray(g) for g in st.grid]
        pts = [rng.uniform(g.min(), g.max(), 20000) for g in nodes]
        pts = [np.concatenate([p, g]) for p, g in zip(pts, nodes, strict=True)]  # the nodes too
        # P by its definition: sum over the tensor grid of exp(-2 |Z - c|^2 / b^2)
        P = np.ones(pts[0].size)
        for p, g in zip(pts, nodes, strict=True):
            P *= np.exp(-2 * (p[:, None] - g) ** 2 / st.width**2).sum(axis=1)
        peak = S.feature_peak(st)
        assert P.max() <= peak * (1 + 1e-9)
        assert P.max() >= 0.97 * peak


@pytest.mark.parametrize("flow", ["nominal", "compensated"])
def test_the_robust_term_slope_at_the_cap_is_its_share_of_the_budget(flow):
    from fxtgen.laws.fxt.symbolic import patch_coefficients  # the CasADi side's own

    h = 0.01
    spec = analyze_text(spec_text("affine2", kb="auto", sample_time=h, flow=flow, gains="spec"))
    an = analyze_text(spec_text("affine2", kb="auto", sample_time=h, flow=flow))
    N, ch = len(an.chain.steps), an.chain
    # the default budget: one sample of delay, a lag of h, h / 2 of the hold
    assert ch.budget.delay == ch.budget.lag == h
    tau = 2.5 * h
    e = ch.nonsingular_eps
    for st, raw in zip(ch.steps, spec.chain.steps, strict=True):
        # slope at 0 of k zeta + kp S_p + kq S_q (patched): k + kp e^(p-1) b_0(p) + ...
        rest = st.k + sum(
            g * e ** (a - 1) * patch_coefficients(a, N)[0]
            for g, a in ((st.kp, ch.p), (st.kq, ch.q))
        )
        # slope of theta ||Psi|| tanh(zeta ||Psi|| / eps) in zeta at 0 is theta P / eps; under
        # flow: compensated a step i < N acts twice (v_i and the estimate): lowered
        twice = S.ESTIMATE_CAP if flow == "compensated" and st.index < N else 1.0
        # the adaptation's share of a gain of 10 x the headroom the law leaves at rest, within
        # the delay budget for the whole step
        growth = S.ADAPT_GAIN * ch.budget.headroom
        room = 1 / (twice * S.AUTO_TARGET * tau) - rest
        share = max(min((growth ** (1 / N) - 1) * rest, room), 0.05 * rest)
        assert st.theta_cap * S.feature_peak(st) / st.eps == pytest.approx(share, rel=1e-5)
        # check prints the factor applied (share / rest), not the growth's share alone
        note = next(n for n in ch.gains_auto if n.startswith(f"theta_{st.index} <="))
        assert f"{share / rest:.3g} x the step's {rest:.4g}/s" in note, note
        # the bias theta ||Psi|| the spec's eps gives at the delay budget
        assert st.theta_cap * S.feature_peak(st) / raw.eps == pytest.approx(
            1 / (twice * S.AUTO_TARGET * tau), rel=1e-5
        )
        assert st.eps >= raw.eps and st.theta_max is None
    # a declared loop: the delays add up, the lag replaces the default's
    loop = analyze_text(
        spec_text("affine2", kb="auto", sample_time=0.01, flow=flow)
        + "actuator: {lag: 0.02, delay: 0.003}\n"
        + "sensors: {delay: 0.002, resolution: [0.001, 0.002]}\n"
    ).chain.budget
    assert (loop.delay, loop.lag, loop.resolution) == (0.005, 0.02, (1e-3, 2e-3))
    assert loop.tau(0.01) == pytest.approx(0.03)
    own = analyze_text(
        spec_text("affine2", kb="auto", sample_time=0.01, adaptation={"theta_max": 1e-3})
    )
    assert [s.theta_cap for s in own.chain.steps] == [None, None]  # the spec's lower bound
    off = analyze_text(spec_text("affine2", kb="auto", sample_time=0.01, gains="spec"))
    assert [s.theta_cap for s in off.chain.steps] == [None, None] and not off.chain.gains_auto


def test_the_cap_clips_the_update_in_c_as_in_the_reference():
    """A loop whose theta runs into the cap: the generated C, the numpy reference and the
    CasADi driver clip it alike (and it does reach the cap)."""
    from fxtgen.codegen.loader import build_temporary
    from fxtgen.reference import ReferenceController
    from fxtgen.sim.closed_loop import Conditions, LawController, simulate

    an = analyze_text(
        spec_text(
            "affine2",
            kb="auto",
            sample_time=0.01,
            t_final=3.0,
            adaptation={"mu": 200},
            nn={"nodes": 3, "width": 0.3},
        )
    )
    law = an.law
    law = replace(law, chain=replace(law.chain, plant=law.chain.nominal))
    cond = Conditions(noise=(0.05, 0.05), seed=3)
    runs = {
        name: simulate(law, controller=ctrl, conditions=cond)
        for name, ctrl in (
            ("c", build_temporary(law, "double", "tiny.yaml").Controller()),
            ("casadi", LawController(law)),
        )
    }
    cap = S.caps(law.chain.steps)
    c = runs["c"]
    assert np.all(c.theta <= cap * (1 + 1e-12)) and np.all(runs["casadi"].theta <= cap)
    assert np.any(np.isclose(c.theta, cap, rtol=1e-12))  # the clip was active
    np.testing.assert_allclose(runs["casadi"].theta, c.theta, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(runs["casadi"].u, c.u, rtol=1e-6, atol=1e-8)
    # the numpy reference stepped on the C run's samples (its own clip) gives the same theta
    ref = ReferenceController(law.chain)
    noise = np.random.default_rng(3).standard_normal((c.t.size, 2)) * 0.05
    for k, (t, x) in enumerate(zip(c.t, c.x, strict=True)):
        np.testing.assert_allclose(ref.theta, c.theta[k], rtol=1e-7, atol=1e-9)
        assert ref.step(t, x + noise[k]) == pytest.approx(c.u[k], rel=1e-6, abs=1e-8)


def test_k_required_is_the_unit_circle_of_the_euler_map():
    h, w = 0.02, 20.0
    k = S.k_required(w, h)

    def radius(kk):
        A = np.array([[-kk, w], [-w, -kk]])
        return max(abs(np.linalg.eigvals(np.eye(2) + h * A)))

    assert radius(k) == pytest.approx(1.0, abs=1e-12)
    assert radius(1.01 * k) < 1 < radius(0.99 * k)
    assert S.k_required(60.0, h) == 1 / h  # w h >= 1: the best k there is


def test_auto_k_raises_k_where_the_coupling_rate_needs_it():
    an = analyze_text(spec_text("affine2", kb="auto", gains="spec"))
    steps, ch = an.chain.steps, an.chain
    shape = (ch.p, ch.q, ch.nonsingular_eps)
    # h = 10 ms, tau = 10 ms: the damping floor k = w / sqrt(3) (eigenvalues -k +- i w of the
    # rotation at damping ratio 1/2) is above the forward-Euler bound and within the budget
    raised, notes = S.auto_k(steps, [20.0], 0.01, 0.01, shape)
    k = raised[0].k
    lam = np.linalg.eigvals(np.array([[-k, 20.0], [-20.0, -k]]))
    assert -lam[0].real / abs(lam[0]) == pytest.approx(0.5, rel=1e-5)
    assert k > S.k_required(20.0, S.AUTO_TARGET * 0.01)
    assert [s.k for s in raised] == pytest.approx([k, k], rel=1e-9)
    assert len(notes) == 2 and "k_1 = " in notes[0] and "damping ratio 0.5" in notes[0]
    # tau = 25 ms: the chain's slopes at rest would sum to more than 1 / (2 tau) with that
    # floor: the raise is shared down to that sum, still above the forward-Euler bound
    shared, notes = S.auto_k(steps, [20.0], 0.01, 0.025, shape)
    total = sum(S.slope_at_rest(s, 2, shape) for s in shared)
    assert total == pytest.approx(1 / (S.AUTO_TARGET * 0.025), rel=1e-5)
    assert S.k_required(20.0, S.AUTO_TARGET * 0.01) < shared[0].k < k
    assert "of that raise" in notes[0]
    # tau = 50 ms: no room for the floor at all: the forward-Euler bound alone
    tight, _ = S.auto_k(steps, [20.0], 0.01, 0.05, shape)
    euler = S.k_required(20.0, S.AUTO_TARGET * 0.01)
    assert [s.k for s in tight] == pytest.approx([euler, euler], rel=1e-5)
    kept, notes = S.auto_k(steps, [1.0], 0.001, 0.0025, shape)
    assert kept == steps and notes == []


def test_spec_errors_are_located():
    text = spec_text("affine2", gains="fixed")
    with pytest.raises(SpecError) as info:
        analyze_text(text)
    msg = str(info.value)
    assert "controller.gains" in msg and "'fixed' is not one of auto, spec" in msg
    blf = spec_text("affine2", law="blf", gains="auto", nn=None, adaptation=None)
    with pytest.raises(SpecError, match="controller.gains: does not apply to law blf"):
        analyze_text(blf)


def test_the_choice_is_stated_in_the_header():
    from fxtgen.codegen.build import Codegen

    an = analyze_text(spec_text("affine2", kb="auto", sample_time=0.01))
    header = Codegen(an.law, "double").render()["tiny.h"]
    for st in an.chain.steps:
        assert f"step {st.index}: k {st.k:.6g}" in header
        assert f"theta cap {st.theta_cap:.6g}" in header
    assert "gains: auto, for this SAMPLE_TIME" in header
    assert an.chain.gains_auto[0] in header


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_the_limits_make_the_robot_link_stable_at_20_ms():
    """Robot link, true plant, h = 20 ms, 20 s in C: the spec's gains lose the constraint
    (measured: CONSTRAINT at 4.3 s), gains: auto holds it (docs/robustness.md)."""
    from fxtgen.analysis.analyze import analyze
    from fxtgen.evaluate.margin import fresh_controllers, trial
    from fxtgen.spec.load import load_spec

    spec = load_spec(str(ROOT / "examples" / "robot_link.yaml"))
    held = {}
    for gains in ("spec", "auto"):
        sp = replace(spec, controller=replace(spec.controller, sample_time=0.02, gains=gains))
        law = analyze(sp).law
        held[gains] = trial(law, 0.02, fresh_controllers(law, "robot_link.yaml"), 20.0, 1e-3)[
            "stable"
        ]
    assert held == {"spec": False, "auto": True}


def test_the_gains_for_10_ms_keep_the_robot_link_stable_at_twice_that():
    """The margin asked for: the C built with the gains `gains: auto` chooses for h = 10 ms,
    run at 2 h = 20 ms (true plant, 20 s), completes without a fault; the spec's own gains
    run at 20 ms do not (CONSTRAINT, the test above)."""
    from fxtgen.analysis.analyze import analyze
    from fxtgen.evaluate.margin import fresh_controllers, trial
    from fxtgen.spec.load import load_spec

    spec = load_spec(str(ROOT / "examples" / "robot_link.yaml"))
    sp = replace(spec, controller=replace(spec.controller, sample_time=0.01))
    law = analyze(sp).law
    assert law.chain.gains_auto  # the 10 ms limits are in
    assert trial(law, 0.02, fresh_controllers(law, "robot_link.yaml"), 20.0, 1e-3)["stable"]


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_battery_h_rows_get_the_gains_of_their_own_h():
    """`fxtgen robustness`: a row at another sample time re-analyses the spec at that h (its
    own caps and k), and is then not judged against the margin of the spec's h."""
    from fxtgen.evaluate.robustness import Run, margin_agreement, prepare_law, run_case
    from fxtgen.model.cases import Case
    from fxtgen.spec.load import spec_from_text

    spec = spec_from_text(spec_text("affine2", kb="auto", t_final=1.0), "tiny.yaml")
    lut = prepare_law(spec, "fxt", "tiny.yaml")
    run = Run(t_final=1.0, window=0.5, plant_step=1e-3, seed=0)
    own = run_case(lut, Case("h20", sample_time=0.02), run)
    same = run_case(lut, Case("true"), run)
    want = analyze_text(spec_text("affine2", kb="auto", t_final=1.0, sample_time=0.02))
    assert own["own_gains"] and own["gains_auto"] == list(want.chain.gains_auto)
    assert not same["own_gains"] and same["gains_auto"] == list(lut.law.chain.gains_auto)
    assert own["gains_auto"] != same["gains_auto"]
    margins = [{"plant": "true", "stable": 0.003, "unstable": 0.004}]
    assert (
        margin_agreement({"rows": [own], "margins": margins})
        == "h20 not judged (gains: auto for its h)"
    )


@pytest.mark.slow
def test_the_paper_example_at_20_ms_holds_and_beats_blf():
    """The paper example's h20 row (each law rebuilt for 20 ms): fxt holds every constraint and
    the box, and its max |y - y_d| on [10, 20] s is at most the classical law's on the same row
    (the battery's criterion, docs/robustness.md). Measured with the budget-designed gains:
    fxt 0.0288, blf 0.0422 (before the budget, fxt was 0.0100 with the ZOH-only cap; the budget
    trades it for the delay, lag and sensor rows, docs/control-law.md section 4)."""
    from fxtgen.evaluate.robustness import Run, prepare_law, run_case
    from fxtgen.model.cases import Case
    from fxtgen.spec.load import load_spec

    path = ROOT / "examples" / "paper_example_a.yaml"
    rows = {}
    for law in ("fxt", "blf"):
        lut = prepare_law(load_spec(path), law, str(path))
        rows[law] = run_case(
            lut,
            Case("h20", sample_time=0.02),
            Run(t_final=20.0, window=10.0, plant_step=1e-3, seed=0),
        )
    fxt, blf = rows["fxt"], rows["blf"]
    assert fxt["own_gains"] and fxt["constraint_held"] and fxt["box_held"]
    assert blf["constraint_held"] and blf["box_held"]
    assert fxt["max_error_late"] <= blf["max_error_late"]


def _gain_in_x1(ctrl, t: float, x, theta) -> float:
    """d u / d x_1 of one step of the compiled C at its current state with theta replaced,
    by a central difference on copies of the state struct (the state is restored)."""
    import ctypes

    saved = bytes(ctrl.state)
    out = []
    for sign in (1.0, -1.0):
        ctypes.memmove(ctypes.addressof(ctrl.state), saved, len(saved))
        for k, v in enumerate(theta):
            ctrl.state.theta[k] = v
        xs = np.array(x, dtype=float)
        xs[0] += sign * 1e-6
        out.append(ctrl.step(t, xs))
    ctypes.memmove(ctypes.addressof(ctrl.state), saved, len(saved))
    return (out[0] - out[1]) / 2e-6


def test_the_adapted_theta_raises_the_gain_of_u_in_x1_at_most_adapt_gain_times():
    """The loop-gain budget in the compiled C: after 10 s of the true plant's loop (theta
    adapted), |du/dx_1| of the next step, by finite differences on the C's state, is at most
    ADAPT_GAIN times its value at theta = 0 at the same state, and more than that with the
    spec's own gains and the cap for h alone (1/(2 h), the rule this replaced): the bound is the
    budget's doing (the issue measured 1390x on the paper example)."""
    from fxtgen.codegen.loader import build_temporary
    from fxtgen.pipeline import prepare_spec
    from fxtgen.sim.closed_loop import simulate
    from fxtgen.spec.load import load_spec

    example = "paper_example_a"
    spec = load_spec(str(ROOT / "examples" / f"{example}.yaml"))
    h = spec.controller.sample_time
    own = prepare_spec(replace(spec, controller=replace(spec.controller, gains="spec"))).law
    former = tuple(replace(s, theta_cap=S.theta_cap(s, S.AUTO_TARGET * h)) for s in own.chain.steps)
    laws = {
        "budget": prepare_spec(spec).law,
        "h only": replace(own, chain=replace(own.chain, steps=former)),  # the cap is C only
    }
    ratios = {}
    for name, lw in laws.items():
        ctrl = build_temporary(lw, "double", f"{example}.yaml").Controller()
        tr = simulate(lw, t_final=10.0, controller=ctrl)
        assert tr.message is None
        t, x = tr.t[-1] + h, tr.x[-1]
        adapted = _gain_in_x1(ctrl, t, x, ctrl.theta)
        rest = _gain_in_x1(ctrl, t, x, np.zeros(lw.chain.N))
        ratios[name] = abs(adapted / rest)
    assert 1.0 < ratios["budget"] <= S.ADAPT_GAIN < ratios["h only"], ratios


def test_the_leakage_holds_theta_below_half_its_cap_near_the_reference():
    """The sigma-modification `gains: auto` sizes (docs/control-law.md section 4): at theta_i =
    cap_i / 2 and any |zeta_i| up to a third of the robust term's width eps_i / ||Psi_i|| (the
    largest ||Psi_i|| on the box), the adaptation rate mu (phi - rho_p S_p - rho_q S_q) is <= 0,
    so drift on small errors (the Rohrs effect of an unmodelled lag) stops below half the cap;
    with the spec's leakage alone it would not."""
    raw = analyze_text(spec_text("affine2", kb="auto", gains="spec")).chain
    ch = analyze_text(spec_text("affine2", kb="auto")).chain
    for st, own in zip(ch.steps, raw.steps, strict=True):
        norm = np.sqrt(np.linspace(0.05, 1.0, 40) * S.feature_peak(st))  # ||Psi|| on the box
        zeta = np.linspace(0.0, 1.0, 60)[:, None] * st.eps / np.sqrt(S.feature_peak(st)) / 3
        phi = zeta * norm * np.tanh(zeta * norm / st.eps)  # by its definition (section 2)
        half = st.theta_cap / 2
        rate = phi - st.rho_p * half**ch.p - st.rho_q * half**ch.q
        assert rate.max() <= 1e-12 and rate.max() >= -1e-4 * st.rho_p  # tight at the edge
        assert (phi - own.rho_p * half**ch.p - own.rho_q * half**ch.q).max() > 0


@pytest.mark.slow  # two builds of the three-mass rig at 10 ms and two 20 s loops in C
def test_the_three_mass_rig_holds_10_ms_with_one_sample_of_delay():
    """The damping floor within the chain's delay budget (gains.damping_share): at h = 10 ms
    (tau = 25 ms) the three-mass rig keeps the spec's k_i, and the loop tolerates h = 10 ms plus
    one sample of delay (with the whole floor, k_5 = k_6 = 13.9, it diverged at 0.56 s); the late
    error within max(1e-2, 2 x the h = 10 ms row's) (issue's target), and below blf's 0.0055."""
    from fxtgen.evaluate.robustness import Run, prepare_law, run_case
    from fxtgen.model.cases import PRESETS
    from fxtgen.spec.load import load_spec

    spec = load_spec(str(ROOT / "examples" / "three_mass.yaml"))
    lut = prepare_law(spec, "fxt", "three_mass.yaml")
    run = Run(t_final=20.0, window=10.0, plant_step=1e-3, seed=0)
    h10 = run_case(lut, PRESETS["h10"], run)
    delayed = run_case(lut, PRESETS["h10+delay1"], run)
    assert delayed["completed"] and delayed["constraint_held"] and delayed["box_held"]
    assert delayed["max_error_late"] <= max(1e-2, 2.0 * h10["max_error_late"])
    assert delayed["max_error_late"] < 0.0055
    # the spec's k_i already take the chain's 1 / (2 tau) = 20 /s: none is raised
    assert not any(note.startswith("k_") for note in delayed["gains_auto"])


@pytest.mark.slow  # two analyses and a derivation of the paper example, the robot link's
def test_the_last_step_is_patched_where_one_sensor_quantum_swings_u():
    """gains.quantum_swing is how far step N's unpatched fixed-time terms move the law's u over
    one sensor quantum q of x_N on the reference path: the CasADi laws without and with the
    patch differ there by m_inv(q) (kp (S_p - P_p) + kq (S_q - P_q))(atanh(q / kb_N)); gains:
    auto patches step N where the swing is above 1 % of the reference's |u| (paper example:
    3.4 %), not on the robot link (0.47 %)."""
    from fxtgen.analysis.analyze import analyze
    from fxtgen.analysis.path import steady_state_path
    from fxtgen.derive.law import derive
    from fxtgen.spec.load import load_spec

    spec = load_spec(str(ROOT / "examples" / "paper_example_a.yaml"))
    plain = analyze(replace(spec, controller=replace(spec.controller, gains="spec"))).law
    ch = plain.chain
    st, N, q, e = ch.steps[-1], ch.N, ch.budget.resolution[-1], 0.05
    patched = derive(replace(ch, steps=ch.steps[:-1] + (replace(st, patch_eps=e),)))

    def kick(law):
        ((X, u0),) = steady_state_path(law, [5.0])
        up = X.copy()
        up[N - 1] += q
        return law.alpha_before(5.0, up, np.zeros(N), None, None, N + 1) - u0

    zeta = np.arctanh(q / st.kb)
    raw = st.kp * zeta**ch.p + st.kq * zeta**ch.q
    poly = (st.kp * S.patch_slope(ch.p, N, e) + st.kq * S.patch_slope(ch.q, N, e)) * zeta
    m_inv = (st.kb**2 - q**2) / st.kb
    assert kick(plain) - kick(patched) == pytest.approx(-m_inv * (raw - poly), rel=1e-6)
    assert S.quantum_swing(st, ch.p, ch.q, q) == pytest.approx(m_inv * raw, rel=1e-6)
    auto = analyze(spec).law.chain
    assert auto.steps[-1].patch_eps == e
    assert any(f"zeta_{N} patched at 0.05" in note for note in auto.gains_auto)
    robot = analyze(load_spec(str(ROOT / "examples" / "robot_link.yaml"))).law.chain
    assert robot.steps[-1].patch_eps is None


def test_a_reference_that_needs_no_u_patches_the_last_step():
    """patch_last at the rule's limit: against a reference |u| of 0 (a set point at an
    equilibrium) any swing of the quantum is more than 1 % of it, so step N is patched; a zero
    quantum (an ideal sensor) swings nothing and leaves it unpatched."""
    st = analyze_text(spec_text("mixed3", kb="auto", gains="spec")).chain.steps[-1]
    shape, q = (0.6, 5.0 / 3.0, 0.05), 1e-4
    assert S.quantum_swing(st, 0.6, 5.0 / 3.0, q) > 0.0
    patched, note = S.patch_last(st, shape, q, 0.0)
    assert patched.patch_eps == 0.05 and "more than 1 % of the reference's |u| 0" in note
    assert S.patch_last(st, shape, 0.0, 0.0) is None
    # the finite case states the share: swing / need
    swing = S.quantum_swing(st, 0.6, 5.0 / 3.0, q)
    assert f"{100 * swing / (10 * swing):.2g} % of" in S.patch_last(st, shape, q, 10 * swing)[1]
    assert S.patch_last(st, shape, q, 200 * swing) is None  # 0.5 %: not patched


def test_check_prints_the_robust_slope_factor_applied():
    """Sensors coarser than 10 x the headroom x the default quantum (10 bit: A = 10 x 3 / 64 <
    1, so A^(1/N) - 1 is negative) hold each robust slope at its floor: the note says 0.05 x,
    and why."""
    import yaml

    doc = yaml.safe_load(spec_text("affine2", kb="auto"))
    doc["sensors"] = {
        "resolution": [(hi - lo) / 2**10 for lo, hi in (doc["box"][x] for x in doc["states"])]
    }
    ch = analyze_text(yaml.safe_dump(doc, sort_keys=False)).chain
    growth = S.adapt_gain(ch.budget)
    assert growth == pytest.approx(10 / 64 * ch.budget.headroom) and growth < 1.0
    for st in ch.steps:
        note = next(n for n in ch.gains_auto if n.startswith(f"theta_{st.index} <="))
        assert f": {S.ROBUST_FLOOR:g} x the step's" in note, note
        assert f"floor: A = {growth:.3g}" in note, note
