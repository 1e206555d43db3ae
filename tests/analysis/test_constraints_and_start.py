"""`constraints:` mapped to kb (with check's explanation), the smooth start checked against the
box and kb_1, the value-only blend, and the defaults that follow the box (docs/spec.md), on the
magnetic levitation ball of tests/plants (a 16 mm box in metres)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fxtgen.analysis.analyze import analyze
from fxtgen.analysis.kb import initial_point
from fxtgen.analysis.start import excursions
from fxtgen.codegen.loader import build_temporary
from fxtgen.errors import SpecError
from fxtgen.model import scale
from fxtgen.reference import Reference
from fxtgen.report.metrics import metrics
from fxtgen.sim.closed_loop import simulate
from fxtgen.spec.load import spec_from_text

ROOT = Path(__file__).resolve().parent.parent.parent
MAGLEV = (Path(__file__).resolve().parent.parent / "plants" / "maglev.yaml").read_text()


def variant(controller: str = "", top: str = "") -> str:
    text = MAGLEV.replace("  sample_time: 0.001", "  sample_time: 0.001\n" + controller)
    return text.replace("actuator:\n", top + "actuator:\n")


def analysed(controller: str = "", top: str = ""):
    return analyze(spec_from_text(variant(controller, top), source="maglev.yaml"))


@pytest.fixture(scope="module")
def value_start():
    return analysed("  transition_match: value\n")


def test_defaults_follow_the_box():
    """kb_floor, the output tolerance, the sweep range: shares of the box of their quantity. With
    kb_box 0, kb_1 = max(0.1 x 16 mm, 4 |z_1(0)| = 8 mm) = 8 mm; the former floor, 0.1 m, was
    6 times the box."""
    an = analysed("  kb_box: 0\n  transition: 0\n")
    assert an.chain.steps[0].kb == pytest.approx(4 * 0.002, rel=1e-9)
    box = an.chain.box
    assert scale.output_tolerance(box, "x1") == pytest.approx(1e-3 * 0.008)
    assert scale.sweep_range(box, "x1") == pytest.approx((0.012 - 0.6 * 0.008, 0.012 + 0.6 * 0.008))
    assert scale.output_tolerance({}, "x1") == 1e-3


def test_kb_floor_auto_is_a_tenth_of_the_box_width():
    an = analysed("  kb_box: 0\n  kb_ratio: 1.01\n  transition: 0\n")
    z0 = Reference(an.chain).evaluate(**_at(an.chain)).z
    for st, z in zip(an.chain.steps, z0, strict=True):
        width = scale.of(an.chain.box, st.state).width
        assert st.kb == pytest.approx(max(0.1 * width, 1.01 * abs(z)), rel=1e-9)


def _at(ch):
    pt = initial_point(ch)
    return {"t": pt.t, "X": pt.X, "theta": pt.theta}


def test_derivative_matching_start_follows_the_free_fall_out_of_the_box():
    """At x(0) the ball accelerates down at g - kf/m i^2/x1^2 = 2.6 m/s^2; the blend matches it
    and x1 = y_r leaves the box within 0.1 s; the value-only blend starts at rest and stays."""
    an = analysed()
    found = excursions(an.law)
    assert found and found[0].what == "x1" and found[0].value > 0.020 and found[0].t < 0.1
    accel = 9.81 - 7.06e-5 / 0.05 * 1.0**2 / 0.014**2
    assert an.chain.transition_offset[2] == pytest.approx(accel / 2, rel=1e-9)  # c_2 = y''/2


def test_value_only_blend_stays_in_the_box_and_the_loop_holds_it(value_start):
    ch = value_start.chain
    assert ch.start_order == 1 and len(ch.transition_offset) == 1
    assert ch.transition_offset[0] == pytest.approx(0.014 - 0.012, rel=1e-12)
    assert excursions(value_start.law) == []
    # the first sample: z_1 = 0 (y_r = x_1), z_2 = x_2 - alpha_1 as the plant has it
    assert abs(value_start.z0[0]) < 1e-15 and abs(value_start.z0[1]) > 1e-6
    law = value_start.law
    traj = simulate(law, t_final=3.0, controller=build_temporary(law).Controller())
    assert traj.message is None
    assert np.all((traj.x[:, 0] > 0.004) & (traj.x[:, 0] < 0.020))
    assert np.max(np.abs(traj.u)) <= 24.0
    late = traj.t >= 2.5
    assert np.max(np.abs(traj.y[late] - traj.yd[late])) < 1e-5
    assert metrics(traj)["output_tol"] == pytest.approx(8e-6)


def test_value_only_start_agrees_between_law_reference_and_c(value_start):
    ch, law = value_start.chain, value_start.law
    X = [0.0135, -0.01, 1.1]
    s_law = law.start_at(0.3, X)
    s_ref = Reference(ch).start_at(0.3, np.array(X))
    assert s_law.tolist() == pytest.approx(s_ref.tolist(), rel=1e-13, abs=1e-16)
    assert s_law[1] == pytest.approx(0.0135 - (0.012 + 0.002 * np.sin(0.3)), rel=1e-12)
    ctrl = build_temporary(law).Controller()
    ctrl.step(0.3, X)
    assert list(ctrl.start) == pytest.approx(s_law.tolist(), rel=1e-13, abs=1e-16)


def test_a_band_on_the_output_is_kb_1_and_check_explains_it(value_start):
    an = analysed("  transition_match: value\n", "constraints:\n  x1: 0.006\n")
    assert an.chain.steps[0].kb == 0.006
    assert [s.kb for s in an.chain.steps[1:]] == [s.kb for s in value_start.chain.steps[1:]]
    (line,) = an.constraints
    assert line.startswith("constraints.x1 = 0.006: kb_1 = 0.006: the law keeps |x1 - y_r| < 0.006")
    assert "|x1 - y_d| < 0.006 from the end of the smooth start (t0 + 2 s) on" in line


def test_an_interval_is_the_distance_of_alpha_along_the_reference():
    """transition 0: y_r = y_d, alpha_1 = y_d' = 0.002 cos t on the reference (z = 0, theta = 0),
    so kb_2 for x2 in [-0.4, 0.3] is 0.3 - 0.002 (at t = 0)."""
    an = analysed("  transition: 0\n", "constraints:\n  x2: [-0.4, 0.3]\n")
    assert an.chain.steps[1].kb == pytest.approx(0.3 - 0.002, rel=1e-9)
    assert "alpha_1 stays in [-0.002, 0.002]" in an.constraints[0]


@pytest.mark.parametrize(
    "controller, top, message",
    [
        (
            "  kb: [0.01, auto, auto]\n",
            "constraints:\n  x1: 0.006\n",
            "maglev.yaml:22:7: constraints.x1: controller.kb sets kb_1 = 0.01 and this constraint",
        ),
        (
            "  transition: 0\n",
            "constraints:\n  x2: [0.1, 0.3]\n",
            "maglev.yaml:22:7: constraints.x2: [0.1, 0.3] is not held even along the reference: "
            "there x2 = alpha_1 = -0.002 at t = 15.7 s",
        ),
        (
            "",
            "constraints:\n  x2: 0.1\n",
            "maglev.yaml:22:7: constraints.x2: a band (one number) bounds the output's error",
        ),
        (
            "",
            "constraints:\n  x9: 0.1\n",
            "maglev.yaml:22:3: constraints.x9: unknown key 'x9'; valid keys (the states): x1",
        ),
    ],
)
def test_constraint_errors_are_located_and_one_line(controller, top, message):
    with pytest.raises(SpecError) as err:
        analysed(controller, top)
    assert str(err.value).startswith(message), str(err.value)
    assert "\n" not in str(err.value)


def test_the_input_box_follows_the_actuator_limit():
    text = variant().replace("  u: [-24, 24]\n", "")
    an = analyze(spec_from_text(text, source="m.yaml"))
    assert an.chain.box["u"] == (-24.0, 24.0)
    assert replace(an.chain, u_max=None).box["u"] == (-24.0, 24.0)


def test_without_a_constraint_check_says_where_kb_1_lets_the_output_go():
    """A DC motor's +-0.05 rad box and kb_1 = 0.1 rad (kb: auto, one box width): the law lets
    x1 reach 0.13 rad, beyond the box, and check said nothing of it; now a line says so and
    points to constraints:. With constraints: {x1: 0.005} (inside the box) or a kb_1 whose band
    stays in the box (the robot link), no such line."""
    text = (ROOT / "tests" / "plants" / "dcpos.yaml").read_text()
    (line,) = analyze(spec_from_text(text, "dcpos.yaml")).constraints
    assert line == (
        "kb_1 = 0.1 (not a constraint of the spec): the law keeps |x1 - y_r| < 0.1, so from the "
        "end of the smooth start x1 stays in [-0.13, 0.13], beyond its box [-0.05, 0.05]; say "
        "what must hold with constraints: {x1: ...} (docs/spec.md)"
    )
    banded = text.replace("simulation:", "constraints: {x1: 0.005}\nsimulation:")
    (line,) = analyze(spec_from_text(banded, "dcpos.yaml")).constraints
    assert line.startswith("constraints.x1 = 0.005: kb_1 = 0.005")
    robot = (ROOT / "examples" / "robot_link.yaml").read_text()
    assert analyze(spec_from_text(robot, "robot_link.yaml")).constraints == []
