"""fxtgen verify's pointwise check: points inside the box and admissible (checked with the
reference's own z), the mixed absolute/relative error, failure rows that name the quantity,
the point and the magnitudes; the default closed-loop window."""

from __future__ import annotations

import functools
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fxtgen.codegen.loader import build_temporary
from fxtgen.evaluate import verify as V
from fxtgen.pipeline import prepare
from fxtgen.reference import Reference
from fxtgen.targets.sim import Engine

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@functools.cache
def law_of(example: str):
    return prepare(str(EXAMPLES / f"{example}.yaml")).law


@pytest.mark.parametrize("example", ["paper_example_a", "nonaffine_benchmark"])
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_points_inside_the_box_and_admissible(example):
    law = law_of(example)
    ch = law.chain
    ref = Reference(ch)
    pts = V.admissible_points(law, 80, seed=4, starts=True)
    assert len(pts) == 80
    for pt in pts:
        for name, x in zip(ch.chain_states, pt["X"], strict=True):
            lo, hi = ch.box.get(name, (-math.inf, math.inf))
            assert lo <= x <= hi, (name, x, lo, hi)
        r = ref.evaluate(
            pt["t"], pt["X"], pt["theta"], yd=pt["yd"], filt=pt["filt"], start=pt["start"]
        )
        assert r.status == 0
        assert np.all(np.abs(r.z) <= 0.85 * np.array([s.kb for s in ch.steps]) * (1 + 1e-12))
    # the smooth start's (t0, c) is drawn too: inside the blend and after it
    t0 = np.array([p["t"] - p["start"][0] for p in pts]) / ch.transition
    assert np.all((t0 >= 0) & (t0 <= 1.2)) and 0 < np.mean(t0 < 1) < 1
    # the points explore the box, not one corner of it
    spread = np.ptp(np.array([p["X"] for p in pts]), axis=0)
    widths = np.array([np.subtract(*ch.box[n][::-1]) for n in ch.plant_states])
    assert np.all(spread[: ch.n] > 0.3 * widths)


def test_mixed_errors():
    r = np.array([1e3, 1e-20, 0.0, -2.0])
    c = r + np.array([1e-10, 1e-14, 0.0, 0.0])
    e = V.mixed_errors(c, r, scale=1e3)
    assert e == pytest.approx([1e-10 / 2e3, 1e-14 / 1e3, 0.0, 0.0])
    # a quantity that is zero at every point must be exactly zero in the C too
    assert V.mixed_errors(np.array([0.0, 1e-300]), np.zeros(2), 0.0).tolist() == [0.0, math.inf]
    assert V.mixed_errors(np.array([math.nan]), np.array([1.0]), 1.0).tolist() == [math.inf]


def test_failure_row_names_quantity_point_and_magnitude(skewed):
    law = law_of("robot_link")
    binding = build_temporary(law, "double", "robot_link.yaml")

    row = V._pointwise(law, skewed(binding), Reference(law.chain), 30, 1e-12)
    assert not row["pass"] and 1e-10 < row["max_error"] < 1e-9, row
    assert row["check"] == "pointwise (30 of 30 admissible points)"
    d = row["detail"]
    for part in (
        "control (output kernel)",
        "t=",
        "X=[",
        "theta=[",
        "|diff|",
        "scale of control on the box",
    ):
        assert part in d, d
    good = V._pointwise(law, binding, Reference(law.chain), 30, 1e-12)
    assert good["pass"] and good["max_error"] < 1e-14, good


def test_scarce_points_are_compared_and_the_shortfall_explained(monkeypatch, skewed):
    """Where the sampler finds fewer admissible points than asked (a plant whose alpha_i leaves
    the box over most of the constraint set), the row still fails, but it compares the points
    it found (a skewed C is seen on them) and says why the rest are missing."""
    law = law_of("robot_link")
    binding = build_temporary(law, "double", "robot_link.yaml")
    found = V.admissible_points(law, 12, starts=True)
    monkeypatch.setattr(V, "admissible_points", lambda law, count, **kw: found[: count // 3])

    good = V._pointwise(law, binding, Reference(law.chain), 12, 1e-12)
    assert good["check"] == "pointwise (4 of 12 admissible points)" and not good["pass"], good
    assert good["max_error"] < 1e-14 and "FAILED to find 12 admissible points" in good["detail"]
    assert "a smaller kb_i or a wider box" in good["detail"], good
    bad = V._pointwise(law, skewed(binding), Reference(law.chain), 12, 1e-12)
    assert 1e-10 < bad["max_error"] < 1e-9 and "control (output kernel)" in bad["detail"], bad
    monkeypatch.setattr(V, "admissible_points", lambda law, count, **kw: [])
    none = V._pointwise(law, binding, Reference(law.chain), 12, 1e-12)
    assert not none["pass"] and none["detail"].startswith("FAILED to find 12"), none


def test_closed_loop_window():
    ch = law_of("robot_link").chain
    assert ch.t_final == 20.0
    assert V.horizon(ch) == V.WINDOW == 1.0
    assert V.horizon(ch, full=True) == 20.0
    assert V.horizon(ch, t_final=1.5, full=True) == 1.5


@pytest.mark.slow
def test_full_length_verify_robot_link():
    """--full compares every sample of the spec's whole t_final (2 s here, twice the default
    window, so a --full that stopped at the window is caught: the robot link's 20 s cost 44 s
    CPU in the reference's loops for the same check, 4 s 11 s)."""
    law = law_of("robot_link")
    law = replace(law, chain=replace(law.chain, t_final=2.0))
    rows = V.verify(law, "robot_link.yaml", points=100, full=True)
    assert all(r["pass"] for r in rows), V.format_table(rows)
    loops = [r for r in rows if r["check"].startswith("closed loop")]
    full_length = "2001 of 2001 samples compared over 2 s"
    assert len(loops) == 4 and all(full_length in r["detail"] for r in loops)


def test_scale_ignores_non_finite_values():
    assert V._scale([np.array([1.0, -3.0]), np.array([math.inf]), np.array([])]) == 3.0
    assert V._scale([np.array([math.nan])]) == 0.0 and V._scale([]) == 0.0


def test_conditioning_probe_moves_the_measurement_by_one_ulp():
    """The ill-conditioning estimate's second probe: the wrapped controller sees x moved by
    exactly one ulp per sample, up and down in turn, and passes output and status through."""
    seen = []

    class Echo:
        status = 3

        def step(self, t, x, yd=None):
            seen.append(np.array(x))
            return 0.5

    probe = V._Jittered(Echo())
    x = np.array([1.0, -2.0, 0.0])
    assert probe.step(0.0, x) == 0.5 and probe.step(0.001, x) == 0.5 and probe.status == 3
    np.testing.assert_array_equal(seen[0], np.nextafter(x, np.inf))
    np.testing.assert_array_equal(seen[1], np.nextafter(x, -np.inf))
    assert np.all(seen[0] != x) and np.all(seen[1] != x)
    seen.clear()
    single = V._Jittered(Echo(), np.float32)  # a float C: one ulp of float, not of double
    x = np.array([1.0, -2.0, 0.1])
    single.step(0.0, x), single.step(0.001, x)
    x32 = x.astype(np.float32)
    np.testing.assert_array_equal(seen[0], np.nextafter(x32, np.float32(np.inf)).astype(float))
    np.testing.assert_array_equal(seen[1], np.nextafter(x32, np.float32(-np.inf)).astype(float))
    assert np.all(seen[0].astype(np.float32) != x32) and np.all(seen[1].astype(np.float32) != x32)


@functools.cache
def paper_sim():
    spec, _, law = prepare(str(EXAMPLES / "paper_example_a.yaml"))
    return law, build_temporary(law), Engine.build(law, spec)


def test_replayed_simulator_loop_is_the_binding_loop():
    """verify's C side in the C simulator: outputs and plant those of the binding driven from
    Python with verify's own RK4, on both plants, to rounding: the simulator's plant is the C
    print of the RK4 step and the binding's is CasADi's evaluation of the same expressions, so a
    sample can differ by an ulp (measured on the paper example's true plant: x_2 by 1 ulp from
    sample 7 on, u by 1 ulp at one sample of 1001, u = 13.9); anything larger is a real
    difference between the two."""
    law, binding, engine = paper_sim()
    ch = law.chain
    for model, chain in (("true", ch), ("nominal", replace(ch, plant=ch.nominal))):
        du, dy, compared, stop = V._closed_loop(
            chain, V._Replay(engine, model, 1.0), binding.Controller(), 1.0
        )
        ulps = 4 * np.finfo(float).eps
        assert du <= ulps and dy <= ulps and (compared, stop) == (1001, ""), (model, du, dy)


class _Scaled:
    """A deliberately wrong C: its output times (1 + error)."""

    def __init__(self, ctrl, error: float) -> None:
        self.ctrl, self.error = ctrl, error

    @property
    def status(self) -> int:
        return self.ctrl.status

    def step(self, t, x, yd=None) -> float:
        return self.ctrl.step(t, x, yd) * (1.0 + self.error)


@pytest.mark.parametrize("model, error", [("true", 1e-6), ("nominal", 1e-2)])
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_derived_tolerance_does_not_absorb_a_wrong_c(model, error):
    """The closed-loop rows against a C whose output is off by ``error`` (relative): both fail,
    also where the loop's conditioning is measured (nominal: ill-conditioned, so the tolerance
    is derived from the probes, which run on a correct C), while the correct C passes."""
    law, binding, engine = paper_sim()
    ch = law.chain
    chain = ch if model == "true" else replace(ch, plant=ch.nominal)
    lw = replace(law, chain=chain)
    tdu, tdy = (1e-8, 1e-8) if model == "true" else V.NOMINAL_TOLERANCES["double"]
    good = V._loop_rows(lw, V._Replay(engine, model, 0.5), binding.Controller, model, 0.5, tdu, tdy)
    bad = V._loop_rows(
        lw, _Scaled(binding.Controller(), error), binding.Controller, model, 0.5, tdu, tdy
    )
    assert all(r["pass"] for r in good), good
    assert not bad[0]["pass"] and bad[0]["max_error"] > 10 * bad[0]["tolerance"], bad[0]


@functools.cache
def tuned_law():
    from fxtgen.pipeline import prepare_spec
    from fxtgen.spec.load import spec_from_text

    text = (EXAMPLES / "robot_link.yaml").read_text() + "\ntunable: [k, kp, mu, kb, actuator.max]\n"
    return prepare_spec(spec_from_text(text, "tuned.yaml")).law


@pytest.mark.slow  # a float build and three 0.5 s loops
def test_float_loop_tolerance_is_derived_in_float():
    """A float C's closed loop past its fixed tolerance is judged against how far the float C
    moves itself under one ulp of float (not of double: 2^29 times smaller, under which the
    three-mass nominal du tolerance stayed at 0.1 against a measured 0.129): the correct float C
    passes, one whose output is doubled fails."""
    law, _, _ = paper_sim()
    single = build_temporary(law, "float")
    lw = replace(law, chain=replace(law.chain, plant=law.chain.nominal))
    good = V._loop_rows(lw, single.Controller(), single.Controller, "n", 0.5, 0.0, 0.0, np.float32)
    assert all(r["pass"] for r in good) and "C (float32)" in good[0]["detail"], good
    assert 1e-3 < good[0]["tolerance"] < 0.5, good[0]  # 10x the float probes' du
    bad = V._loop_rows(
        lw, _Scaled(single.Controller(), 1.0), single.Controller, "n", 0.5, 0.0, 0.0, np.float32
    )
    assert not bad[0]["pass"] and bad[0]["max_error"] > 2 * bad[0]["tolerance"], bad[0]


def test_verify_covers_moved_run_time_parameters():
    """With `tunable:`, verify checks pointwise and the closed loop again with every parameter
    at 1.25 x its default (the reference's chain holding them); a C left at its defaults
    fails that loop."""
    law = tuned_law()
    rows = V.verify(law, "tuned.yaml", points=60, t_final=1.0)
    moved = [r for r in rows if "run-time parameters at 1.25 x" in r["check"]]
    assert len(moved) == 3 and all(r["pass"] for r in rows), V.format_table(rows)
    values = V.moved_parameters(law.chain)
    assert values["k_1"] == 1.25 * law.chain.steps[0].k and values["u_max"] == 2.5
    at = replace(law, chain=law.chain.with_parameters(values))
    binding = build_temporary(law)
    wrong = V._loop_rows(at, binding.Controller(), binding.Controller, "x", 1.0, 1e-8, 1e-8)
    assert not wrong[0]["pass"] and wrong[0]["max_error"] > 1e-4


@pytest.mark.parametrize(
    "field, error, row",
    [("k", 1e-6, "max |du| / max(1, |u|)"), ("mu", 1e-5, "max |dtheta| / max(1, |theta|)")],
)
@pytest.mark.slow  # a C simulator build
def test_replayed_loop_fails_a_perturbed_c_constant(field, error, row):
    """The reference replaying the C simulator's samples of the true plant's loop against a C
    built with one constant off by ``error`` relative (k_1: the output; mu_1: theta's update,
    which the output at the same sample does not show; 1e-6 fails it by 7x): the row that sees
    it fails by more than 10x (k_1 also moves z_2, hence theta_2', by less), the correct C
    passes every row. On the
    nominal model the smooth start keeps z_1 at rounding level, where k_1 z_1 and theta_1'
    vanish: a C whose output is off by 1e-6 fails there."""
    from fxtgen.derive.law import derive

    law, _, engine = paper_sim()
    spec = prepare(str(EXAMPLES / "paper_example_a.yaml")).spec
    ch = law.chain
    first = replace(ch.steps[0], **{field: getattr(ch.steps[0], field) * (1 + error)})
    wrong = Engine.build(derive(replace(ch, steps=(first, *ch.steps[1:]))), spec)
    good = V._loop_rows(law, V._Replay(engine, "true", 0.5), None, "true", 0.5, 1e-8, 1e-8)
    assert len(good) == 3 and all(r["pass"] for r in good), good
    bad = V._loop_rows(law, V._Replay(wrong, "true", 0.5), None, "true", 0.5, 1e-8, 1e-8)
    seen = {r["check"].split(": ", 1)[1]: r for r in bad}
    assert seen[row]["max_error"] > 10 * seen[row]["tolerance"], bad
    nominal = replace(law, chain=replace(ch, plant=ch.nominal))
    good = V._loop_rows(nominal, V._Replay(engine, "nominal", 0.5), None, "n", 0.5, 1e-5, 1e-8)
    assert len(good) == 3 and all(r["pass"] for r in good), good
    off = V._Replay(engine, "nominal", 0.5)
    off.traj.u = off.traj.u * (1 + 1e-6)
    bad = V._loop_rows(nominal, off, None, "n", 0.5, 1e-5, 1e-8)
    assert bad[0]["max_error"] > 10 * bad[0]["tolerance"], bad


def test_fallback_row_reports_the_measured_difference():
    """The fallback row's error is the measured |du| / max(1, |u|) whenever both sides fall
    back (status 2, a finite u): a C off by 1e-9 there reads 1e-9, not a flat 1."""
    law = law_of("robot_link")
    ch = law.chain
    assert ch.fallback is not None
    binding = build_temporary(law, "double", "robot_link.yaml")

    class Skewed(binding.Controller):
        def step(self, *args):
            return super().step(*args) * (1 + 1e-9)

    x0 = np.array(ch.initial_state, float)
    out = x0.copy()
    out[0] = V._reference_value(ch, 5 * ch.sample_time) + 1.5 * ch.steps[0].kb
    rows = []
    for cls in (binding.Controller, Skewed):
        c = cls()
        for k in range(5):
            c.step(k * ch.sample_time, x0)
        rows.append(V._fallback_row(ch, c, out, None, 1e-12))
    assert rows[0]["pass"] and rows[0]["max_error"] <= 1e-12, rows[0]
    assert not rows[1]["pass"] and 1e-10 < rows[1]["max_error"] < 1e-8, rows[1]
