"""The robustness battery (`fxtgen robustness`), its metrics and the sample-time margin.

Every row kind runs on a tiny plant over 1 s; each is checked against an independent
construction: the same loop written by hand as a spec (parameters, disturbance), the existing
ideal simulate() (true, nominal), a bound the row must respect (saturation), closed forms
(input activity), and the CasADi-kernel controller for the margin (not the generated C).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from run_cache import per_run
from specs import spec_text, write_spec

from fxtgen.analysis.analyze import analyze
from fxtgen.cli import main
from fxtgen.codegen.loader import build_temporary
from fxtgen.derive.law import derive
from fxtgen.errors import FxtError, SpecError
from fxtgen.evaluate.margin import sample_time_margin, warning
from fxtgen.evaluate.robustness import (
    Run,
    battery,
    expand_cases,
    format_table,
    law_spec,
    loop_row,
    margin_agreement,
    rest_state,
    scenario_fields,
    sweep_starts,
)
from fxtgen.model.cases import DEFAULT_CASES, DEPLOY_CASES, PRESETS
from fxtgen.model.trajectory import RunContext, Trajectory
from fxtgen.report.metrics import input_activity, rms_above
from fxtgen.sim.closed_loop import Conditions, plant_rk4, simulate
from fxtgen.spec.load import spec_from_text

T_FINAL = 1.0


def tiny_doc(**robustness) -> dict:
    """affine2 with a parameter the true plant changes, 1 s, every default case by name."""
    doc = yaml.safe_load(spec_text("affine2", t_final=T_FINAL))
    doc["parameters"] = {"a": 0.3}
    doc["dynamics"]["x1"] = "x2 + a*sin(x1)"
    doc["plant"] = {"parameters": {"a": 0.4}}
    doc["robustness"] = {"window": 0.5, **robustness}
    return doc


def tiny_text(**robustness) -> str:
    return yaml.safe_dump(tiny_doc(**robustness), sort_keys=False)


@per_run  # shared by the workers (tests/run_cache.py)
def tiny_battery():
    """The default battery (x0-sweep with 3 starts) on the tiny spec, trajectories kept."""
    cases = [
        *[c for c in DEFAULT_CASES if c != "x0-sweep"],
        {"name": "x0-sweep", "x0_sweep": {"count": 3}},
    ]
    spec = spec_from_text(tiny_text(cases=cases), "tiny.yaml")
    trajs = {}
    result = battery(
        spec,
        ["fxt"],
        "tiny.yaml",
        keep=lambda law, label, tr: trajs.__setitem__(label, tr),
        margin=False,
    )
    return spec, result, {r["case"]: r for r in result["laws"]["fxt"]["rows"]}, trajs


def ideal(text: str, nominal: bool = False, h: float | None = None) -> Trajectory:
    """The plain loop of fxtgen simulate (generated C, no conditions) of a spec text."""
    an = analyze(spec_from_text(text, "tiny.yaml"))
    chain = an.chain
    if nominal:
        chain = replace(chain, plant=chain.nominal)
    law = derive(chain)
    return simulate(law, controller=build_temporary(law).Controller())


@pytest.mark.slow  # battery rows through C builds
def test_every_row_kind_runs():
    _, result, rows, _ = tiny_battery()
    assert list(rows) == list(DEFAULT_CASES)
    for row in rows.values():
        for key in (
            "completed",
            "constraint_held",
            "first_fault",
            "max_error_late",
            "peak_u",
            "peak_u_late",
            "tv_u_late",
            "freq_u_late",
        ):
            assert key in row
    assert rows["h5"]["sample_time"] == 0.005 and rows["h20"]["sample_time"] == 0.02
    assert rows["nominal"]["completed"] and rows["nominal"]["constraint_held"]
    text = format_table(result)
    assert all(name in text for name in DEFAULT_CASES)


@pytest.mark.slow  # battery rows through C builds
def test_true_and_nominal_rows_are_the_plain_loops():
    """Holding through faults changes nothing in a loop without faults: the rows' numbers are
    those of the ordinary simulate() of the spec (true plant) and of its model."""
    _, _, rows, trajs = tiny_battery()
    for case, nominal in (("true", False), ("nominal", True)):
        ref = ideal(tiny_text(), nominal)
        assert ref.message is None
        np.testing.assert_array_equal(trajs[case].u, ref.u)
        np.testing.assert_array_equal(trajs[case].x, ref.x)
        assert rows[case]["peak_u"] == np.max(np.abs(ref.u))
        late = ref.t >= 0.5
        assert rows[case]["max_error_late"] == np.max(np.abs(ref.y - ref.yd)[late])


@pytest.mark.slow  # battery rows through C builds
def test_params_and_disturbance_rows_are_the_hand_written_plants():
    _, _, _, trajs = tiny_battery()
    for case, value in (("params+50", 1.5), ("params-50", 0.5)):
        doc = tiny_doc()
        doc["plant"] = {"parameters": {"a": 0.4 * value}}
        ref = ideal(yaml.safe_dump(doc, sort_keys=False))
        np.testing.assert_allclose(trajs[case].x, ref.x, rtol=0, atol=1e-12)
    doc = tiny_doc()
    doc["plant"] = {
        "parameters": {"a": 0.4},
        "dynamics": {"x2": "(2 + cos(x1))*u + x1*x2 + 0.5*sin(3*t)"},
    }
    ref = ideal(yaml.safe_dump(doc, sort_keys=False))
    np.testing.assert_allclose(trajs["disturbance"].x, ref.x, rtol=0, atol=1e-12)


@pytest.mark.slow  # battery rows through C builds
def test_noise_and_saturation_rows():
    _, result, rows, trajs = tiny_battery()
    ref = result["sat_reference"]
    nominal = trajs["nominal"]
    assert ref == np.max(np.abs(nominal.u[nominal.t >= 0.5]))
    for case, factor in (("sat-hi", 10), ("sat-lo", 3)):
        assert rows[case]["u_limit"] == pytest.approx(factor * ref, rel=1e-15)
        assert np.max(np.abs(trajs[case].u)) <= rows[case]["u_limit"]
    # noise reaches the controller, not the plant's record: same start, different inputs
    assert trajs["noise1e-2"].x[0].tolist() == trajs["true"].x[0].tolist()
    assert not np.array_equal(trajs["noise1e-2"].u, trajs["true"].u)
    spec = spec_from_text(tiny_text(cases=[{"name": "silent", "noise": [0, 0]}]), "t.yaml")
    kept = {}
    battery(
        spec, ["fxt"], "t.yaml", keep=lambda law, lab, tr: kept.__setitem__(lab, tr), margin=False
    )
    np.testing.assert_array_equal(kept["silent"].u, trajs["true"].u)


@pytest.mark.slow  # battery rows through C builds
def test_saturation_from_actuator_max():
    doc = tiny_doc(cases=["sat-hi", "sat-lo", {"name": "half", "actuator_factor": 0.5}])
    doc["actuator"] = {"max": 2.0}
    spec = spec_from_text(yaml.safe_dump(doc, sort_keys=False), "a.yaml")
    result = battery(spec, ["fxt"], "a.yaml", margin=False)
    assert result["sat_reference"] is None  # no nominal run needed
    rows = result["laws"]["fxt"]["rows"]
    assert [r["u_limit"] for r in rows] == [2.0, 0.6, 1.0]
    assert [r["actuator_max"] for r in rows] == [2.0, 0.6, 1.0]  # declared: the C rebuilt
    nolimit = spec_from_text(tiny_text(cases=[{"name": "half", "actuator_factor": 0.5}]), "b")
    with pytest.raises(FxtError, match="case half: actuator_factor needs actuator"):
        battery(nolimit, ["fxt"], "b", margin=False)


@pytest.mark.slow  # battery rows through C builds
def test_saturation_rows_skipped_when_the_nominal_loop_diverges():
    doc = tiny_doc(cases=["sat-hi", "true"])
    doc["box"]["x2"] = [-0.05, 0.05]  # the loop needs |x2| ~ 1: it leaves 10x this box
    spec = spec_from_text(yaml.safe_dump(doc, sort_keys=False), "d.yaml")
    result = battery(spec, ["fxt"], "d.yaml", margin=False)
    sat, true = result["laws"]["fxt"]["rows"]
    assert result["sat_reference"] is None and sat["completed"] is None
    assert sat["skipped"] == "the nominal loop diverged: no peak |u| to scale the clip by"
    assert not true["completed"] and "diverged" in true["message"]


@pytest.mark.slow  # battery rows through C builds
def test_sweep_starts_and_rows():
    spec, _, rows, _ = tiny_battery()
    chain = analyze(spec).chain
    kb1 = chain.steps[0].kb
    assert sweep_starts(chain, 3, 0.95) == pytest.approx([-0.95 * kb1, 0.0, 0.95 * kb1])
    sweep = rows["x0-sweep"]
    assert [s["x1_0"] for s in sweep["starts"]] == pytest.approx([-0.95 * kb1, 0, 0.95 * kb1])
    assert sweep["completed"] == all(s["completed"] for s in sweep["starts"])
    assert sweep["peak_u"] == max(s["peak_u"] for s in sweep["starts"])
    # each start is the plain loop of the spec's controller started there, at rest (x2 from the
    # model's x2 + a sin(x1) = 0, a = 0.3; kb and T as chosen at the spec's x(0); the smooth
    # start blends from the state the C measures first, so one build serves every start)
    _, _, _, trajs = tiny_battery()
    x1 = float(sweep["starts"][0]["x1_0"])
    x0 = rest_state(chain, x1)
    assert x0 == pytest.approx((x1, -0.3 * math.sin(x1)), abs=1e-11)
    law = derive(replace(chain, initial_state=x0))
    ref = simulate(law, controller=build_temporary(law).Controller())
    np.testing.assert_array_equal(trajs["x0-sweep_01"].u, ref.u)


@pytest.mark.slow  # battery rows through C builds
def test_fault_rows_hold_the_last_output():
    """A loop clipped far below what it needs faults (CONSTRAINT); the row names the first
    faulty sample, and from there the C keeps returning its last good output."""
    doc = tiny_doc(t_final=3.0, cases=[{"name": "choke", "saturation": 0.05}])
    doc["controller"]["transition"] = 0  # y_d from t = 0: the start's error needs far more
    spec = spec_from_text(yaml.safe_dump(doc, sort_keys=False), "t.yaml")
    kept = {}
    result = battery(
        spec, ["fxt"], "t.yaml", keep=lambda law, lab, tr: kept.__setitem__(lab, tr), margin=False
    )
    row = result["laws"]["fxt"]["rows"][0]
    traj = kept["choke"]
    k = int(np.flatnonzero(traj.status != 0)[0])
    assert row["first_fault"] == {"t": traj.t[k], "kind": "CONSTRAINT"}
    assert not row["constraint_held"] and np.max(np.abs(traj.u)) == 0.05
    ok = np.flatnonzero(traj.status == 0)
    for j in np.flatnonzero(traj.status != 0):
        assert traj.u[j] == traj.u[ok[ok < j][-1]]  # the last good output, held
    assert row["fault_samples"] == np.count_nonzero(traj.status) > 1
    assert row["completed"] and traj.t[-1] == pytest.approx(3.0)  # ran on through the faults


@pytest.mark.slow  # battery rows through C builds
def test_escape_stops_a_diverging_run():
    law = derive(analyze(spec_from_text(tiny_text(), "t.yaml")).chain)
    traj = simulate(
        law,
        controller=build_temporary(law).Controller(),
        conditions=Conditions(escape=(0.25, 10.0)),
    )
    assert traj.message is not None and "diverged, |x1| > 0.25" in traj.message
    assert np.all(np.abs(traj.x[:, 0]) <= 0.25)
    assert loop_row(traj, 0.5)["first_fault"]["kind"] == "diverged"


def _one_state_run(t, x, **fields) -> Trajectory:
    """A synthetic one-state run at t (x the plant's x1 per sample): y_d = 0, u = 0, z_1 = 0.1,
    zeta = theta = 0, kb_1 = 0.5, unless ``fields`` says otherwise."""
    n = t.size
    base = dict(
        u=np.zeros(n),
        yd=np.zeros(n),
        z=np.full((n, 1), 0.1),
        zeta=np.zeros((n, 1)),
        theta=np.zeros((n, 1)),
        kb=np.array([0.5]),
        settle_eps=0.05,
    )
    return Trajectory(
        name="s", state_names=("x1",), t=t, x=np.asarray(x, float), **{**base, **fields}
    )


def test_loop_row_verdicts_from_a_synthetic_run():
    t = np.arange(6) * 0.1
    tr = _one_state_run(
        t, [[0], [0.1], [0.2], [0.9], [0.2], [0.1]], status=np.array([0, 0, 0, 0, 2, 0])
    )
    row = loop_row(tr, 0.3)
    assert row["completed"] and not row["constraint_held"]  # the plant's z_1 reached 0.9
    assert row["first_fault"] == {"t": 0.4, "kind": "CONSTRAINT"}
    assert row["max_error_late"] == 0.9
    clean = replace(tr, status=np.zeros(6, int), x=np.full((6, 1), 0.2))
    assert loop_row(clean, 0.3)["constraint_held"]
    gone = replace(clean, message="stopped at t = 0.5 s: diverged")
    row = loop_row(gone, 0.3)
    assert not row["completed"] and not row["constraint_held"]
    assert row["first_fault"] == {"t": 0.5, "kind": "diverged"}


def test_loop_row_judges_the_plant_against_y_d_after_the_smooth_start():
    """Over the smooth start [0, T) the loop tracks y_d blended from the plant's output, so the
    plant's |y - y_d| may reach kb_1 there (docs/spec.md `constraints`); the controller's
    reported |z_i| < kb_i and the box are judged from t = 0."""
    t = np.arange(6) * 0.1
    tr = _one_state_run(
        t,
        [[0.6], [0.55], [0.3], [0.2], [0.1], [0.1]],
        status=np.zeros(6, int),
        box={"x1": (-1.0, 1.0)},
        context=RunContext(transition=0.25),
    )
    assert loop_row(tr, 0.3)["constraint_held"]  # |y - y_d| = 0.6 > kb_1 only before T
    assert not loop_row(replace(tr, context=RunContext()), 0.3)["constraint_held"]  # no blend
    late = tr.x.copy()
    late[3] = 0.5  # |y - y_d| = kb_1 at t = 0.3 >= T
    assert not loop_row(replace(tr, x=late), 0.3)["constraint_held"]
    z = tr.z.copy()
    z[0] = 0.5  # the controller's own |z_1| = kb_1 at t = 0, inside the blend
    assert not loop_row(replace(tr, z=z), 0.3)["constraint_held"]
    out = tr.x.copy()
    out[1] = 1.2  # outside the box at t = 0.1, inside the blend
    row = loop_row(replace(tr, x=out), 0.3)
    assert row["constraint_held"] and not row["box_held"]


def test_input_activity_closed_forms():
    h, f, amp = 1e-3, 7.0, 2.0
    t = np.arange(20001) * h
    u = 3.0 + amp * np.sin(2 * math.pi * f * t)
    tr = _one_state_run(t, np.zeros((t.size, 1)), u=u, z=np.zeros((t.size, 1)), kb=np.ones(1))
    act = input_activity(tr, 10.0)
    assert act["freq_u_hz"] == pytest.approx(f, abs=0.1)
    assert act["tv_u_per_s"] == pytest.approx(4 * amp * f, rel=1e-3)  # TV of A sin: 4 A f /s
    assert act["peak_abs_u"] == pytest.approx(np.max(np.abs(u[t >= 10])))
    assert input_activity(replace(tr, u=np.full(t.size, np.nan)), 10.0)["tv_u_per_s"] is None
    flat = input_activity(replace(tr, u=np.full(t.size, 2.0)), 10.0)
    assert flat["tv_u_per_s"] == 0 and flat["freq_u_hz"] == 0


def test_rms_above_2hz_closed_form():
    """A 5 Hz and a 25 Hz part count, the slow part (0.16 Hz, a window of no whole period)
    does not: sqrt(a^2/2 + b^2/2) to the Hann window's leakage."""
    t = 10.0 + np.arange(10001) * 1e-3
    slow = 0.9 * np.sin(t + 0.3)
    u = 3.0 + slow + 0.1 * np.sin(2 * math.pi * 5 * t) + 0.05 * np.cos(2 * math.pi * 25 * t)
    assert rms_above(u, 1e-3, 2.0) == pytest.approx(math.sqrt(0.1**2 / 2 + 0.05**2 / 2), rel=1e-4)
    assert rms_above(3.0 + slow, 1e-3, 2.0) <= 1e-4 * 0.9


def test_deploy_rows_map_to_the_simulator_scenario():
    """The faults' levels follow each state's box: ADC step = box width / 2^bits, bias 1 % of
    the width, undeclared noise a fraction of the half-width; gain drift over the run."""
    spec = spec_from_text(tiny_text(), "tiny.yaml")
    chain = analyze(spec).chain
    run = Run(t_final=2.0, window=1.0, plant_step=1e-3, seed=3)
    width = np.array([4.0, 6.0])  # affine2's box: x1 [-2, 2], x2 [-3, 3]

    def fields(name):
        return scenario_fields(PRESETS[name], spec, chain, run, None, 0.001)

    assert fields("adc12")["quant"] == pytest.approx(list(width / 4096), rel=1e-15)
    assert fields("adc16")["quant"] == pytest.approx(list(width / 65536), rel=1e-15)
    assert fields("bias")["bias"] == pytest.approx(list(0.01 * width), rel=1e-15)
    assert fields("undeclared1e-2")["noise"] == pytest.approx(list(0.01 * width / 2))
    col = fields("coloured1e-2")
    assert col["noise"] == pytest.approx(list(0.01 * width / 2)) and col["noise_hz"] == 5.0
    assert fields("gain-drift")["gain_rate"] == pytest.approx(0.5 / 2.0)
    step = fields("gain-step")
    assert step["gain_step"] == -0.4 and step["gain_step_t"] == 0.5
    assert fields("delay8")["delay"] == 8 and fields("lag20ms")["lag"] == 0.02
    assert fields("jitter")["jitter"] == 0.5
    quiet = fields("true")
    assert quiet["noise"] == [0, 0] and quiet["delay"] == 0 and quiet["gain_step_t"] == 0
    assert quiet["hold"] == 1 and quiet["escape"] == [20.0, 30.0]


def test_case_groups_expand_to_the_spec_battery_and_deploy():
    mine = ("true", "board")
    assert expand_cases(["default"], mine) == ["true", "board"]
    assert expand_cases(["delay1", "all", "true"], mine) == ["delay1", "true", "board"] + [
        c for c in DEPLOY_CASES if c != "delay1"
    ]
    with pytest.raises(FxtError, match="unknown case nope; cases of this spec: "):
        battery(spec_from_text(tiny_text(), "t.yaml"), ["fxt"], "t.yaml", cases=["nope"])


@per_run  # shared by the workers (tests/run_cache.py)
def deploy_battery():
    spec = spec_from_text(tiny_text(), "tiny.yaml")
    trajs = {}
    result = battery(
        spec,
        ["fxt", "blf"],
        "tiny.yaml",
        cases=["deploy"],
        keep=lambda law, label, tr: trajs.__setitem__((law, label), tr),
        margin=False,
    )
    return spec, result, trajs


@pytest.mark.slow  # battery rows through C builds
def test_deploy_rows_run_for_both_laws():
    spec, result, trajs = deploy_battery()
    for law in ("fxt", "blf"):
        rows = {r["case"]: r for r in result["laws"][law]["rows"]}
        assert list(rows) == list(DEPLOY_CASES)
        for row in rows.values():
            for key in (
                "completed",
                "constraint_held",
                "box_held",
                "max_error_late",
                "peak_u",
                "peak_u_late",
                "rms_u_hf_late",
                "theta_over_cap",
            ):
                assert key in row
        assert rows["h10+delay1"]["sample_time"] == 0.01
    text = format_table(result)
    assert all(name in text for name in DEPLOY_CASES)
    # undeclared noise: the controller is the spec's (no sensors.noise declared)
    fxt = {r["case"]: r for r in result["laws"]["fxt"]["rows"]}
    assert fxt["undeclared1e-2"]["sensors_noise"] is None


@pytest.mark.slow  # battery rows through C builds
def test_rows_on_dask_workers_are_the_rows_in_process():
    """--workers: the same loops on a local Dask cluster give the same numbers."""
    spec = spec_from_text(tiny_text(), "tiny.yaml")
    cases = ["true", "delay2", "undeclared1e-2", "x0-sweep"]
    here = battery(spec, ["fxt"], "tiny.yaml", cases=cases, margin=False)
    there = battery(spec, ["fxt"], "tiny.yaml", cases=cases, margin=False, workers=2)
    assert json.dumps(there, sort_keys=True) == json.dumps(here, sort_keys=True)


@pytest.mark.slow  # battery rows through C builds
def test_reference_rows_track_their_scaled_shapes():
    """ref-*: the law rebuilt for y0 + A sin(3t), a smoothed step of A and a set point A/2 away,
    y0 the spec's y_d(0), A the half-range of its y_d (sin(t) over the 1 s run; x_1(0) = 0.2
    above y0 = 0: both head up)."""
    spec, result, trajs = deploy_battery()
    t = np.linspace(0.0, T_FINAL, 1001)
    a = np.sin(t).max() / 2  # the spec's reference (tests/specs.py) from 0 to sin(1)
    tr = trajs[("fxt", "ref-sin3t")]
    np.testing.assert_allclose(tr.yd, a * np.sin(3 * tr.t), rtol=0, atol=1e-12)
    tr = trajs[("fxt", "ref-step")]
    want = a / 2 * (1 + np.tanh((tr.t - T_FINAL / 4) / (T_FINAL / 40)))
    np.testing.assert_allclose(tr.yd, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(trajs[("blf", "ref-setpoint")].yd, a / 2, rtol=1e-12)


@pytest.mark.slow  # battery rows through C builds
def test_plant_substeps_compose():
    ch = analyze(spec_from_text(tiny_text(), "t.yaml")).chain
    x = np.array([0.3, -0.2])
    fine = plant_rk4(ch, 0.002)
    y = x
    for j in range(5):
        y = np.asarray(fine(0.1 + 0.002 * j, y, 0.7), float).ravel()
    np.testing.assert_allclose(
        np.asarray(plant_rk4(ch, 0.01, 5)(0.1, x, 0.7)).ravel(), y, rtol=0, atol=1e-15
    )


@per_run  # shared by the workers (tests/run_cache.py)
def margin_case():
    """scalar1 with stiff gains at h = 20 ms: the margin lies inside the searched range."""
    text = spec_text("scalar1", t_final=2.0, k=20, kp=10, kq=10, sample_time=0.02)
    law = derive(analyze(spec_from_text(text, "m.yaml")).chain)
    return law, sample_time_margin(law, "m.yaml")


@pytest.mark.slow  # battery rows through C builds
def test_margin_agrees_with_an_independent_sampled_loop():
    """The margin (C builds) against the CasADi-kernel controller: stable below, unstable
    above."""
    law, m = margin_case()
    assert m["stable"] is not None and m["unstable"] is not None
    assert m["stable"] < m["unstable"] <= m["stable"] * 2 ** (1 / 8) * 1.0001
    for h, stable in (
        (0.5 * m["stable"], True),
        (0.95 * m["stable"], True),
        (1.1 * m["unstable"], False),
        (1.5 * m["unstable"], False),
    ):
        ch = replace(law.chain, plant=law.chain.nominal, sample_time=h)
        traj = simulate(replace(law, chain=ch))
        assert (traj.message is None) == stable, (h, traj.message)
    assert warning(m) is None if m["stable"] >= 0.04 else warning(m) is not None


@pytest.mark.slow  # battery rows through C builds
def test_margin_agreement_of_the_h_rows():
    margins = [
        {"plant": "nominal", "stable": 0.03, "unstable": 0.032},
        {"plant": "true", "stable": 0.006, "unstable": 0.007},
    ]
    rows = [
        {"case": "true", "sample_time": 0.001, "constraint_held": True},
        {"case": "h5", "sample_time": 0.005, "constraint_held": True},
        {"case": "h10", "sample_time": 0.01, "constraint_held": True},
        {"case": "h20", "sample_time": 0.02, "constraint_held": False},
        {"case": "h10+delay1", "sample_time": 0.01, "constraint_held": False},  # not by h alone
    ]
    assert (
        margin_agreement({"rows": rows, "margins": margins})
        == "h5 held (agrees), h10 held (DISAGREES), h20 not held (agrees)"
    )
    assert margin_agreement({"rows": rows}) is None


@pytest.mark.slow  # battery rows through C builds
def test_margin_warning():
    runs = [{"h": 0.01 / 2**j, "stable": False, "why": "diverged"} for j in range(5)]
    m = {"method": "", "plant": "nominal", "horizon": 2.0, "trials": runs}
    assert "above half" in warning({**m, "spec_h": 0.02, "stable": 0.03, "unstable": 0.032})
    assert warning({**m, "spec_h": 0.01, "stable": 0.03, "unstable": 0.032}) is None
    assert warning({**m, "spec_h": 0.01, "stable": 0.1, "unstable": None}) is None
    assert "unstable at the spec's" in warning(
        {**m, "spec_h": 0.01, "stable": None, "unstable": 0.01 / 16}
    )


@pytest.mark.slow  # battery rows through C builds
def test_both_laws_side_by_side():
    """--law both: the same cases for fxt and blf, each law through its own generated C; the
    blf rows are the plain loops of the spec with controller.law: blf."""
    spec = spec_from_text(tiny_text(cases=["true", "h5"]), "t.yaml")
    kept = {}
    result = battery(
        spec,
        ["fxt", "blf"],
        "t.yaml",
        margin=False,
        keep=lambda law, lab, tr: kept.__setitem__((law, lab), tr),
    )
    assert list(result["laws"]) == ["fxt", "blf"]
    doc = tiny_doc()
    doc["controller"] = {"law": "blf", "kb": doc["controller"]["kb"]}  # nn, adaptation: fxt's
    ref = ideal(yaml.safe_dump(doc, sort_keys=False))
    np.testing.assert_array_equal(kept[("blf", "true")].u, ref.u)
    assert not np.array_equal(kept[("fxt", "true")].u, ref.u)
    header = format_table(result).splitlines()[0]
    assert header.endswith("laws: fxt | blf")


def test_params_rows_without_parameters_are_skipped():
    text = spec_text("scalar1", t_final=0.2)
    spec = spec_from_text(
        text.replace("controller:", 'robustness: {cases: [params+50, "true"]}\ncontroller:'),
        "s.yaml",
    )
    rows = battery(spec, ["fxt"], "s.yaml", margin=False)["laws"]["fxt"]["rows"]
    assert rows[0]["skipped"] == "the spec has no parameters to scale"
    assert rows[0]["completed"] is None and rows[1]["completed"]


def test_a_row_whose_rebuild_the_spec_refuses_is_na_with_the_reason():
    """The ship of tests/plants (kb_2 = 0.1 rad/s, a value-only start): the deploy row
    ref-sin3t (over 10 s) starts turning at 0.64 rad/s, which that kb_2 cannot start (the rebuilt
    spec's own error); the row is n/a saying so, and the other rows run (it stopped the whole
    battery with the error before)."""
    text = (Path(__file__).resolve().parents[1] / "plants" / "ship.yaml").read_text()
    text = (
        text[: text.index("robustness:")]
        + 'robustness: {t_final: 10, cases: [ref-sin3t, "true"]}\n'
    )
    result = battery(spec_from_text(text, "ship.yaml"), ["fxt"], "ship.yaml", margin=False)
    na, true = result["laws"]["fxt"]["rows"]
    assert na["skipped"].startswith("the spec as written does not build for this row: ship.yaml:")
    assert "controller.kb: infeasible start: |z_2(0)| = 0.637" in na["skipped"]
    assert na["completed"] is None and true["completed"] and true["constraint_held"]
    assert f"n/a: ref-sin3t (fxt): {na['skipped']}" in format_table(result).splitlines()


@pytest.mark.slow  # battery rows through C builds
def test_cli_check_reports_the_margin(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("FXTGEN_PROGRESS", "1")  # the trial lines are progress (stderr)
    text = spec_text("scalar1", t_final=2.0, k=20, kp=10, kq=10, sample_time=0.02)
    assert main(["check", str(write_spec(tmp_path, text))]) == 0
    out = capsys.readouterr()
    _, m = margin_case()
    assert f"sample-time margin, nominal loop: stable up to {m['stable'] * 1e3:.4g} ms" in out.out
    assert "margin (nominal loop): h = 20 ms: stable" in out.err


def test_law_selection():
    spec = spec_from_text(tiny_text(), "t.yaml")
    assert law_spec(spec, "fxt") is spec
    assert law_spec(spec, "blf").controller.law == "blf"
    with pytest.raises(FxtError, match="law 'nonexistent' is not available"):
        law_spec(spec, "nonexistent")


def test_robustness_section_errors():
    text = tiny_text(
        window=-1,
        cases=[
            "tru",
            {"name": "n", "noise": [1, 2, 3]},
            {"name": "s", "saturation": 1, "saturation_factor": 2},
        ],
    )
    with pytest.raises(SpecError) as err:
        spec_from_text(text, "t.yaml")
    msg = str(err.value)
    lines = text.splitlines()
    row = next(i for i, s in enumerate(lines, 1) if "window" in s)
    assert f"t.yaml:{row}:" in msg and "robustness.window: -1 is not >= 0" in msg
    assert "robustness.cases[1]: unknown case 'tru' (did you mean 'true'?)" in msg
    assert "robustness.cases[2].noise: expected one sigma per state (x1, x2), got 3" in msg
    assert (
        "robustness.cases[3]: give saturation (a level) or a factor, not both "
        "(saturation, saturation_factor)" in msg
    )
    assert spec_from_text(spec_text("affine2"), "t.yaml").robustness is None
    assert spec_from_text(tiny_text(cases=["true", "h5"]), "t.yaml").robustness.cases == (
        PRESETS["true"],
        PRESETS["h5"],
    )
    # the keys of a real loop's faults: named presets, or mappings checked where they stand
    ok = spec_from_text(
        tiny_text(
            cases=[
                "lag10ms",
                {
                    "name": "board",
                    "delay": 2,
                    "adc_bits": 12,
                    "reference": "0.2*cos(t)",
                    "jitter": 0.25,
                },
            ]
        ),
        "t.yaml",
    ).robustness.cases
    assert ok[0] == PRESETS["lag10ms"] and (ok[1].delay, ok[1].adc_bits) == (2, 12)
    from fxtgen.numeric.expressions import eval_float

    assert eval_float(ok[1].reference, {"t": 0.7}) == pytest.approx(0.2 * math.cos(0.7))
    bad = tiny_text(cases=[{"name": "b", "delay": 65, "jitter": 1, "reference": "x1*t"}])
    with pytest.raises(SpecError) as err:
        spec_from_text(bad, "t.yaml")
    msg = str(err.value)
    assert "robustness.cases[1].delay: 65 is not <= 64 (delay must be an integer in 0..64)" in msg
    assert "robustness.cases[1].jitter: 1 is not < 1" in msg
    assert "robustness.cases[1].reference: 'x1' is not allowed here" in msg


@pytest.mark.slow  # battery rows through C builds
def test_cli_robustness_files(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("FXTGEN_PROGRESS", "1")  # the per-case lines are progress (stderr)
    path = write_spec(tmp_path, tiny_text(), "tiny.yaml")
    assert (
        main(
            [
                "robustness",
                str(path),
                "--cases",
                "true,sat-lo",
                "--no-margin",
                "--json",
                str(tmp_path / "r.json"),
                "--markdown",
                str(tmp_path / "r.md"),
                "--csv-dir",
                str(tmp_path / "csv"),
                "--plot",
                str(tmp_path / "png"),
            ]
        )
        == 0
    )
    assert "robustness: fxt true (1/2)" in capsys.readouterr().err
    data = json.loads((tmp_path / "r.json").read_text())
    assert [r["case"] for r in data["laws"]["fxt"]["rows"]] == ["true", "sat-lo"]
    mark, table = (tmp_path / "r.md").read_text().split("\n", 1)
    assert mark.startswith("<!-- generated by fxtgen ") and mark.endswith(" -->")  # fxtgen's
    assert table.startswith("| case | done | held |")
    assert sorted(p.name for p in (tmp_path / "csv").iterdir()) == [
        "fxt_sat-lo.csv",
        "fxt_true.csv",
    ]
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == ["sat-lo.png", "true.png"]
    assert main(["robustness", str(path), "--cases", "nope"]) == 1
    err = capsys.readouterr().err
    assert "error: unknown case nope" in err and "Traceback" not in err


@pytest.mark.slow  # battery rows through C builds
def test_saturation_row_declares_the_limit_and_holds():
    """The robot link's saturation row: actuator.max = 2 (the example's), sat-lo clips at 0.6 and
    the C is rebuilt with that limit declared: the row holds every constraint with a late error
    within 1e-2 and below the blf law's in the same row, |u| never above 0.6."""
    examples = Path(__file__).resolve().parents[2] / "examples"
    text = (examples / "robot_link.yaml").read_text() + "robustness: {t_final: 12}\n"
    spec = spec_from_text(text, "robot_link.yaml")
    kept = {}
    result = battery(
        spec,
        ["fxt", "blf"],
        "robot_link.yaml",
        cases=["sat-lo"],
        margin=False,
        keep=lambda law, label, tr: kept.__setitem__(law, tr),
    )
    fxt, blf = (result["laws"][law]["rows"][0] for law in ("fxt", "blf"))
    assert fxt["u_limit"] == fxt["actuator_max"] == pytest.approx(0.6)
    assert fxt["completed"] and fxt["constraint_held"] and blf["constraint_held"]
    assert fxt["max_error_late"] <= min(1e-2, blf["max_error_late"])
    assert np.max(np.abs(kept["fxt"].u)) <= 0.6


def test_the_sweep_row_folds_its_starts_warnings_one_line_per_kind():
    """13 starts with the same cap warning printed 13 lines; now one line per kind naming the
    starts (ranges) and the first one's text; a warning of one start stays as it was."""
    from fxtgen.evaluate.robustness import sweep_row

    def start(warnings):
        return {
            "completed": True,
            "constraint_held": True,
            "box_held": True,
            "first_fault": None,
            "fault_samples": 0,
            "t_end": 20.0,
            **dict.fromkeys(
                ("max_error_late", "peak_u", "peak_u_late", "tv_u_late", "freq_u_late"), 1.0
            ),
            **dict.fromkeys(("rms_u_hf_late", "theta_over_cap", "u_chatter"), 0.0),
            "warnings": warnings,
        }

    cap = "adaptation at its cap: theta_1 at 0.07 for {} % of the run"
    rows = [start([cap.format(90 + k)]) for k in range(1, 6)]
    rows[3]["warnings"] = []
    rows[4]["warnings"].append("u chatters: 7 % of its RMS")
    assert sweep_row(rows)["warnings"] == [
        "starts 1-3, 5 (4 of 5), the first: adaptation at its cap: theta_1 at 0.07 for 91 % of "
        "the run",
        "start 5: u chatters: 7 % of its RMS",
    ]


def test_a_case_rounds_each_measurement_to_its_own_quantum():
    """`resolution:` in a case: the sensors a spec declares (a 12-bit encoder on a 0.1 rad box
    is no number of bits over the box) run as the simulator's rounding step, one quantum per
    state or one for all; with adc_bits too, or of the wrong length, an error at the case."""
    from fxtgen.model.cases import Case

    spec = spec_from_text(tiny_text(), "tiny.yaml")
    chain = analyze(spec).chain
    run = Run(t_final=2.0, window=1.0, plant_step=1e-3, seed=3)

    def quant(case):
        return scenario_fields(case, spec, chain, run, None, 0.001)["quant"]

    assert quant(Case("q", resolution=(0.001534, 0.01))) == [0.001534, 0.01]
    assert quant(Case("q", resolution=0.002)) == [0.002, 0.002]
    assert quant(Case("q")) == [0.0, 0.0]
    parsed = spec_from_text(
        tiny_text(cases=[{"name": "board", "delay": 1, "lag": 0.01, "resolution": [1e-3, 2e-3]}]),
        "t.yaml",
    ).robustness.cases[0]
    assert parsed.resolution == (1e-3, 2e-3) and parsed.delay == 1
    bad = tiny_text(
        cases=[
            {"name": "a", "resolution": [1e-3]},
            {"name": "b", "resolution": 1e-3, "adc_bits": 12},
        ]
    )
    with pytest.raises(SpecError) as err:
        spec_from_text(bad, "t.yaml")
    msg = str(err.value)
    assert "robustness.cases[1].resolution: expected one quantum per state (x1, x2), got 1" in msg
    assert "robustness.cases[2]: give adc_bits (over the box) or resolution (a quantum)" in msg
