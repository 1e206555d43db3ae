"""`fxtgen check`'s verdict: usable (0), usable with warnings (3), not usable (1; a warning
under --strict), on a plant the examples do not contain (tests/plants/maglev.yaml)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fxtgen.cli.main import EXIT_NOT_USABLE, EXIT_USABLE, EXIT_WARNINGS, main
from fxtgen.evaluate.margin import warning

ROOT = Path(__file__).resolve().parent.parent.parent
MAGLEV = ROOT / "tests" / "plants" / "maglev.yaml"


def run(capsys, *args):
    rc = main(["--quiet", "check", "--no-margin", *args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_exit_statuses_are_documented_and_distinct():
    assert (EXIT_USABLE, EXIT_NOT_USABLE, EXIT_WARNINGS) == (0, 1, 3)
    text = (ROOT / "docs" / "spec.md").read_text()
    assert "| 3 | usable with warnings" in text and "`--strict`" in text


def test_a_clean_example_is_usable(capsys):
    rc, out, _ = run(capsys, str(ROOT / "examples" / "robot_link.yaml"))
    assert rc == EXIT_USABLE
    assert out.splitlines()[-1] == "spec is usable" and "warning:" not in out


def test_maglev_start_leaving_the_box_is_a_warning_not_usable_under_strict(capsys):
    """The derivative-matching start follows the ball's free fall out of the 16 mm box: a
    warning (exit 3) that names the value-only blend; --strict makes it an error (exit 1)."""
    rc, out, _ = run(capsys, str(MAGLEV))
    assert rc == EXIT_WARNINGS
    line = next(ln for ln in out.splitlines() if ln.startswith("warning: the smooth start"))
    assert "x1 = " in line and "outside [0.004, 0.02]" in line
    assert "`transition_match: value` (the value-only blend) keeps it inside" in line
    assert out.splitlines()[-1] == (
        "spec is usable with 2 warnings (exit status 3; --strict makes them errors)"
    )
    rc, out, _ = run(capsys, "--strict", str(MAGLEV))
    assert rc == EXIT_NOT_USABLE
    assert (
        out.splitlines()[-1]
        == "spec is not usable: 2 warnings (--strict counts warnings as errors)"
    )


def test_need_above_the_actuator_limit_is_a_warning(tmp_path, capsys):
    """At 12 V the coil barely holds the ball (R = 10 ohm): the reference after the 2 s start
    needs 11.67 V (its feedforward in closed form below), the value-only start 12.4 V at
    0.65 s: a warning that names the start, not 'spec is usable'."""
    spec = tmp_path / "weak.yaml"
    text = (
        MAGLEV.read_text().replace("  max: 24", "  max: 12").replace("u: [-24, 24]", "u: [-12, 12]")
    )
    spec.write_text(
        text.replace("  sample_time: 0.001", "  sample_time: 0.001\n  transition_match: value")
    )
    rc, out, _ = run(capsys, str(spec))
    assert rc == EXIT_WARNINGS
    need = next(ln for ln in out.splitlines() if ln.startswith("warning: the smooth start"))
    assert need.startswith("warning: the smooth start needs |u| up to 12.4 at t = 0.65 s > ")
    # x3 = x1 s, s = sqrt(m (g - x1'') / kf) (x2' = 0 exactly), u = R x3 + L x3' along y_d
    t = np.linspace(0.0, 20.0, 401)
    t = t[t >= 2.0]
    x1, x1d = 0.012 + 0.002 * np.sin(t), 0.002 * np.cos(t)
    a, ad = -0.002 * np.sin(t), -0.002 * np.cos(t)
    s = np.sqrt(0.05 * (9.81 - a) / 7.06e-5)
    x3 = x1 * s
    x3d = x1d * s - x1 * 0.05 * ad / (2 * 7.06e-5 * s)
    after = np.max(np.abs(10 * x3 + 0.1 * x3d))
    assert 11 < after < 12
    assert f"> actuator.max = 12; the reference after it (t >= 2 s) needs {after:.4g}: " in need
    assert need.endswith(": a longer `transition` (tuning.md: need above actuator.max)")


@pytest.mark.parametrize("plant", ["nominal", "true"])
def test_a_margin_below_h_warns_for_either_loop(plant):
    m = {
        "plant": plant,
        "spec_h": 1e-3,
        "stable": None,
        "unstable": 6.25e-5,
        "horizon": 20.0,
        "trials": [
            {"h": 1e-3 / 2**j, "stable": False, "why": f"stopped at t = 0.{j}2 s: fault {j}"}
            for j in range(5)
        ],
    }
    assert warning(m).startswith(
        f"the sampled {plant} loop is unstable at the spec's sample_time 1 ms"
    )
    # unstable at every h tried: what stopped the shortest, so a fault is not read as h's
    assert warning(m).endswith("trials); at 0.0625 ms: stopped at t = 0.42 s: fault 4")
    ok = {**m, "stable": 0.016, "unstable": 0.0175}
    assert warning(ok) is None
    assert "above half the sample-time margin" in warning(
        {**ok, "stable": 1.5e-3, "unstable": 2e-3}
    )


def test_help_states_the_exit_statuses(capsys):
    with pytest.raises(SystemExit):
        main(["check", "-h"])
    text = " ".join(capsys.readouterr().out.split())
    assert "exit status: 0 usable; 3 usable with warnings" in text
    assert "1 not usable (an error, or a warning under --strict)" in text
    assert "--strict" in text


def test_tanks_need_is_found_along_the_warm_started_path(capsys):
    """The coupled tanks' reference path needs Newton on the upper level under a square root:
    cold-started at every point from the box centre it leaves the box at t = 45.75 s (the need
    read 'not defined' and check passed); warm-started along the path, as the controller runs,
    the need is found and is above the pump's limit."""
    rc, out, _ = run(capsys, str(ROOT / "tests" / "plants" / "tanks.yaml"))
    assert rc == EXIT_WARNINGS
    need = next(ln for ln in out.splitlines() if ln.startswith("warning: the reference needs"))
    assert need.endswith("> actuator.max = 0.0002")
    assert float(need.split("up to ")[1].split(" ")[0]) > 1e-3


def test_check_lists_the_run_time_parameters(capsys, tmp_path):
    spec = tmp_path / "maglev.yaml"
    spec.write_text(MAGLEV.read_text() + "\ntunable: {k: null, m: [0.04, 0.08]}\n")
    rc, out, _ = run(capsys, str(spec))
    line = next(ln for ln in out.splitlines() if ln.startswith("run-time parameters"))
    assert "k_1 = " in line and "in (0.5, 1e+06]" in line and "m = 0.05 in [0.04, 0.08]" in line
    assert rc == EXIT_WARNINGS  # the maglev's own warnings; the parameters add none


SATURATING = """\
name: sat
states: [x1, x2]
input: u
dynamics:
  x1: 2*tanh(x2)
  x2: u
reference: 3*sin(t)
initial_state: [0, 0]
box: {x1: [-4, 4], x2: [-3, 3]}
"""


def test_a_reference_path_newton_cannot_follow_is_a_warning_naming_the_step(tmp_path, capsys):
    """x1' = 2 tanh(x2) < 2 cannot follow y_d' = 3 cos(t): along the reference Newton for
    alpha_1 has no root. check said `steady-state need not defined for this chain` and `spec is
    usable` (exit 0); now a warning names the time, the step and why."""
    spec = tmp_path / "sat.yaml"
    spec.write_text(SATURATING)
    rc, out, _ = run(capsys, str(spec))
    assert rc == EXIT_WARNINGS
    line = next(ln for ln in out.splitlines() if ln.startswith("warning: the reference cannot"))
    assert "along the reference at t = 0.75 s (x1 = 0.371, every z_j = 0)" in line
    assert "Newton for alpha_1 (the x2 with f_1 = w_1 = 2.036) fails" in line
    assert "no root in the box x2 in [-3, 3]" in line
    start = next(ln for ln in out.splitlines() if ln.startswith("start: "))
    assert "is not defined: along the reference at t = 0.76 s" in start


def test_an_rbf_width_narrow_for_the_node_spacing_is_a_warning(tmp_path, capsys):
    """A box of 120 with the default 5 nodes and width 1: midway between the nodes step 1's
    ||Psi||^2 = exp(-900) = 0 in a double, the NN blind there (||Psi|| = 0 to every order: the
    control along the reference stays finite); the warning names nn.width and the spacing, and
    width 30 cures it."""
    from fxtgen.analysis.path import path_failure, steady_state_path
    from fxtgen.pipeline import prepare

    text = SATURATING.replace("2*tanh(x2)", "x2").replace("3*sin(t)", "40*sin(t)")
    text = text.replace("box: {x1: [-4, 4], x2: [-3, 3]}", "box: {x1: [-60, 60], x2: [-60, 60]}")
    spec = tmp_path / "wide.yaml"
    spec.write_text(text)
    rc, out, _ = run(capsys, str(spec))
    assert rc == EXIT_WARNINGS
    line = next(ln for ln in out.splitlines() if "controller.nn.width: the RBF width" in ln)
    assert "b = 1 is narrow for the node spacing of x1 (30 = 30 b" in line
    assert "exp(-900)" in line and "nn: {width: 30}" in line
    assert "the NN term and its adaptation signal are 0 there" in line
    assert "the reference cannot" not in out
    times = [0.0, 0.5, 1.0]  # at t = 1 s, x1 = 13.66: every Gaussian of step 1 is 0
    _, _, law = prepare(str(spec))
    assert steady_state_path(law, times) is not None and path_failure(law, times) is None
    spec.write_text(text + "controller: {nn: {width: 30}}\n")
    _, _, law = prepare(str(spec))
    assert steady_state_path(law, times) is not None and path_failure(law, times) is None
    rc, out, _ = run(capsys, str(spec))
    assert "narrow" not in out and "the reference cannot" not in out


def test_a_declared_loop_out_of_scale_is_a_warning_naming_the_key(tmp_path, capsys):
    """`sensors: {delay: 1}` (one sample meant, one second written) and `resolution: [12, ...]`
    (12 bits meant): gains: auto would design for them silently ('spec is usable'); check now
    names the key, the number of samples or the box, and the units expected."""
    text = SATURATING.replace("2*tanh(x2)", "x2")
    spec = tmp_path / "loop.yaml"
    spec.write_text(text + "sensors: {delay: 1, resolution: [12, 0.001]}\n")
    rc, out, _ = run(capsys, str(spec))
    assert rc == EXIT_WARNINGS
    assert (
        f"warning: {spec}:10:18: sensors.delay: 1 s is 1000 samples of h = 1 ms: gains: auto "
        "designs the law for that dead time or lag (times are in seconds: one sample is 0.001)"
    ) in out
    assert (
        f"warning: {spec}:10:33: sensors.resolution: a quantum coarser than the box / 16 (x1: 12 "
        "against its box width 8): the resolution is the sensor's step in the state's units"
    ) in out
    spec.write_text(
        text + "actuator: {lag: 0.01, delay: 0.001}\nsensors: {resolution: [0.002, 0.001]}\n"
    )
    rc, out, _ = run(capsys, str(spec))
    assert "samples of h" not in out and "coarser than the box" not in out


def test_a_start_beyond_the_band_warns_only_where_the_blend_moves_farther(tmp_path, capsys):
    """x1(0) = 0.5 against y_d(0) = 0 and a band of 0.1: the blend starts at x1(0), so its
    first gap (0.5) was warned although the band holds only from the end of the start on;
    now the start line says so, and only a blend moving farther from y_d (y_d running away
    from x1(0): y_d = -0.5 sin t) is warned, against |x1(0) - y_d(0)| + 0.1 kb_1."""
    base = SATURATING.replace("2*tanh(x2)", "x2").replace("[0, 0]", "[0.5, 0]")
    base += "constraints: {x1: 0.1}\n"
    spec = tmp_path / "band.yaml"
    spec.write_text(base.replace("3*sin(t)", "0.5*sin(t)"))
    rc, out, _ = run(capsys, str(spec))
    assert rc == EXIT_USABLE, out
    line = next(ln for ln in out.splitlines() if ln.startswith("start: "))
    assert "approaches y_d from x1(0), 0.5 away (beyond kb_1 = 0.1: the band on y_d holds" in line
    spec.write_text(base.replace("3*sin(t)", "-0.5*sin(t)"))
    rc, out, _ = run(capsys, str(spec))
    assert rc == EXIT_WARNINGS
    line = next(ln for ln in out.splitlines() if ln.startswith("warning: the smooth start"))
    assert (
        "outside +-(|x1(0) - y_d(0)| + 0.1 kb_1) = 0.51 (x(0) itself is beyond kb_1 = 0.1)" in line
    )


@pytest.mark.parametrize("engine", ["c", "casadi"])
def test_a_run_stopped_by_newton_says_which_step_and_why(tmp_path, capsys, engine):
    """The saturating plant in a closed loop: `stopped at t = 0.7440 s: an implicit virtual
    control did not converge` said nothing of which step or why (check predicts the same
    step at 0.75 s); now the generated C and the CasADi kernels alike name it, from the
    controller's own states before the failing sample."""
    spec = tmp_path / "sat.yaml"
    spec.write_text(SATURATING)
    rc = main(["--quiet", "simulate", str(spec), "--t-final", "1", "--engine", engine])
    err = capsys.readouterr().err
    assert rc == 1
    line = next(ln for ln in err.splitlines() if ln.startswith("fxtgen: error: stopped at"))
    assert line.startswith(
        "fxtgen: error: stopped at t = 0.7440 s: an implicit virtual control did not converge "
        "(Newton for alpha_1 (the x2 with f_1 = w_1 = 2.005) fails: started at x2 = 6.03, "
    )
    assert line.endswith(
        "no root in the box x2 in [-3, 3]: f_1 - w_1 runs from -3.995 to -0.01477 there)"
    )


def test_the_battery_warns_of_absolute_noise_out_of_scale_for_the_box():
    """The default rows noise1e-3 and noise1e-2 are absolute: on the maglev's 16 mm gap (in m)
    they are 12.5 % and 125 % of the half-width, a sensor no one would fit; `robustness` says
    so and names the rows that scale with the box. The paper example's box (+-2) is not
    warned; nor a case list without absolute noise."""
    from fxtgen.evaluate.robustness import noise_scale_warnings
    from fxtgen.spec.load import load_spec

    found = noise_scale_warnings(load_spec(MAGLEV), None)
    assert found == [
        f"case {name}: its noise sigma {sigma:g} (absolute, in the states' units) is {share} % of "
        "the half-width of x1's box (0.008): out of scale for this box; the rows undeclared1e-3, "
        "undeclared1e-2 and coloured1e-2 (--cases deploy) scale with each box"
        for name, sigma, share in (("noise1e-3", 1e-3, "12.5"), ("noise1e-2", 1e-2, "125"))
    ]
    assert noise_scale_warnings(load_spec(MAGLEV), ["deploy"]) == []
    assert noise_scale_warnings(load_spec(ROOT / "examples" / "paper_example_a.yaml"), None) == []


def test_a_need_only_the_smooth_start_has_is_named_as_the_start(tmp_path, capsys):
    """The ship of tests/plants held within 0.05 rad, its reference 0.3 sin(0.2 t) moving at
    t = 0 while the ship is at rest: to stay within kb_1 of y_d the start's derivative terms
    fade within about 1.5 s (not T = 24 s) and need ~9 rad of rudder against 0.6; the reference
    after the start needs its feedforward, in closed form below. The warning names the start,
    not the reference."""
    text = (ROOT / "tests" / "plants" / "ship.yaml").read_text()
    spec = tmp_path / "ship.yaml"
    spec.write_text(
        text.replace("0.3*(1 - cos(0.2*t))", "0.3*sin(0.2*t)")
        .replace("[-0.5, 1]", "[-1, 1]")
        .replace("transition_match: value", "transition: 24")
    )
    rc, out, _ = run(capsys, str(spec))
    assert rc == EXIT_WARNINGS
    assert "actuator.max = 0.6: INFEASIBLE during the smooth start" in out
    line = next(ln for ln in out.splitlines() if ln.startswith("warning: the smooth start needs"))
    # u = delta + Tr delta', delta = (T r' + r + n3 r^3) / K, r = y_d' (the model's values)
    t = np.linspace(0.0, 60.0, 401)
    t = t[t >= 24.0]
    r, r1, r2 = 0.06 * np.cos(0.2 * t), -0.012 * np.sin(0.2 * t), -0.0024 * np.cos(0.2 * t)
    delta = (5 * r1 + r + 2 * r**3) / 0.3
    delta1 = (5 * r2 + r1 + 6 * r**2 * r1) / 0.3
    after = f"{np.max(np.abs(delta + 0.3 * delta1)):.4g}"
    assert f"; the reference after it (t >= 24 s) needs {after}: " in line
    fade = float(line.split("fade within ")[1].split(" s,")[0])
    assert 0.5 < fade < 3.0
    assert line.endswith(
        "y_d: a wider kb_1 (`constraints:` on psi, or `kb`) or `transition_match: value`"
    )
    peak = float(line.split("needs |u| up to ")[1].split(" ")[0])
    assert peak > 10 * 0.6
