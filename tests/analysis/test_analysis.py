"""Plant analysis (fxtgen/analysis.py): every error and report item, and `fxtgen check`."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from specs import analyze_text, line_of, spec_text, write_spec

from fxtgen.analysis.analyze import analyze
from fxtgen.analysis.bounds import settling_bounds
from fxtgen.analysis.controllability import G_MIN
from fxtgen.analysis.kb import initial_point
from fxtgen.cli import main
from fxtgen.errors import SpecError
from fxtgen.reference import Reference
from fxtgen.spec.load import load_spec, spec_from_text

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = sorted((ROOT / "examples").glob("*.yaml"))

PLANT = """\
name: demo
states: [x1, x2, x3]
input: u
dynamics:
  x1: {f1}
  x2: {f2}
  x3: {f3}
reference: sin(t)
initial_state: [0.2, 0, 0]
box: {{x1: [-2, 2], x2: [-2, 2], x3: [-3, 3]}}
controller:
  kb: {kb}
{extra}"""


def plant(f1="x2 + 0.1*sin(x1)", f2="x3 + x1*x2", f3="(2 + cos(x1))*u", kb="auto", extra="") -> str:
    return PLANT.format(f1=f1, f2=f2, f3=f3, kb=kb, extra=extra)


def error_of(text: str, source: str = "demo.yaml") -> SpecError:
    with pytest.raises(SpecError) as info:
        analyze(spec_from_text(text, source))
    return info.value


# ------------------------------------------------------------------------ (A1) structure
def test_not_pure_feedback_names_f1_x3_and_place():
    text = plant(f1="x2 + x3")
    err = error_of(text)
    line = line_of(text, "  x1: x2 + x3")
    assert str(err.where).startswith(f"demo.yaml:{line}:")
    assert err.where.key == "dynamics.x1"
    assert (
        "f_1 depends on x3; in pure-feedback form dx1/dt may depend only on x1, x2" in err.message
    )
    assert str(err).startswith(f"demo.yaml:{line}:")


def test_not_pure_feedback_input_early():
    err = error_of(plant(f2="x3 + u"))
    assert err.where.key == "dynamics.x2"
    assert (
        "f_2 depends on u; in pure-feedback form dx2/dt may depend only on x1, x2, x3"
        in err.message
    )


# ------------------------------------------------------------------ (A2) controllability
def test_g_identically_zero():
    text = plant(f2="x1*x2")
    err = error_of(text)
    assert err.where.key == "dynamics.x2"
    assert err.where.line == line_of(text, "  x2: x1*x2")
    assert (
        "g_2 = d f_2/d x3 is identically zero: x3 does not enter dx2/dt, so the chain breaks"
    ) in err.message


def test_g_changes_sign_gives_both_points():
    err = error_of(plant(f1="x1*x2"))
    msg = err.message
    assert err.where.key == "dynamics.x1"
    assert msg.startswith("g_1 = d f_1/d x2 changes sign on the box: -2 at (x1=-2, x2=")
    assert " and 2 at (x1=2, x2=" in msg
    assert "the contract needs one sign (shrink the box or change the model)" in msg


def test_g_changes_sign_in_the_input():
    err = error_of(plant(f3="x1*u"))
    assert err.where.key == "dynamics.x3"
    assert "g_3 = d f_3/d u changes sign on the box" in err.message
    assert "at (x1=-2, x2=" in err.message and "u=" in err.message


def test_g_tiny():
    """|g_1| = 1e-7 at the corner x1 = -2 against 4 + 1e-7 at x1 = 2: relative to its own scale
    (g has units), controllability is lost there."""
    err = error_of(plant(f1="(x1 + 2 + 1e-7)*x2"))
    assert err.where.key == "dynamics.x1"
    assert err.message.startswith(
        "|g_1| = |d f_1/d x2| = 1e-07 < 1e-06 x its largest 4 on the box, at (x1=-2"
    )
    assert err.message.endswith("controllability is lost there")
    assert G_MIN == 1e-6


def test_g_small_in_its_units_is_not_a_loss_of_control():
    """A constant g_1 = 1e-7 (a plant in units where f_1 is small) is as controllable as 1."""
    an = analyze_text(plant(f1="1e-7*x2", kb="auto"))
    assert an.slopes[0] == pytest.approx((1e-7, 1e-7))


def test_g_tiny_at_a_box_corner():
    # g_1 = x1^2 >= 0, zero at the corner x1 = 0 of the box [0, 2]
    text = plant(f1="x1^2*x2").replace("x1: [-2, 2]", "x1: [0, 2]")
    err = error_of(text)
    assert err.message.startswith(
        "|g_1| = |d f_1/d x2| = 0 < 1e-06 x its largest 4 on the box, at (x1=0, x2="
    )


def test_g_not_finite():
    """Found before the controllability check: f_1 itself is NaN on the box (fxtgen/domain.py)."""
    err = error_of(plant(f1="sqrt(x1)*x2"))
    assert err.where.key == "dynamics.x1"
    assert err.message == (
        "f_1 = (sqrt(x1) * x2) is nan on the box, at (x1=-2, x2=-2): the "
        "model must be finite, with finite derivatives, on the whole box"
    )


def test_slopes_reported():
    an = analyze_text(plant(f3="(2 + cos(x1))*u"))
    assert an.slopes[0] == (1.0, 1.0)
    lo, hi = an.slopes[2]
    # 2 + cos(x1) over x1 in [-2, 2]: the minimum sits on the box corners (sampled exactly)
    assert lo == pytest.approx(2 + math.cos(2.0), rel=1e-12) and 2.99 < hi <= 3.0
    assert an.slopes[1] == (1.0, 1.0)


# ------------------------------------------------------------------------ feasibility / kb
def test_infeasible_start_fixed_kb():
    text = plant(kb="[0.15, 5, 50]", extra="  transition: 0\n").replace(
        "initial_state: [0.2, 0, 0]", "initial_state: [0.3, 0, 0]"
    )
    err = error_of(text)
    assert err.where.key == "controller.kb"
    assert err.where.line == line_of(text, "kb: [0.15")
    assert err.message == (
        "infeasible start: |z_1(0)| = 0.3 is not < kb_1 = 0.15; kb_1 = 0.6 would do (or kb: auto)"
    )


def test_infeasible_start_later_step():
    # transition: 0 (the smooth start matches y' and y'' as well: every z_i(0) = 0); gains:
    # spec (gains: auto's damping floor on k_1 depends on kb_2 / kb_1, and z_2(0) on k_1)
    extra = "  transition: 0\n  gains: spec\n"
    text = plant(kb="[1, 0.01, 50]", extra=extra)
    an_ok = analyze_text(plant(kb="[1, 5, 50]", extra=extra))
    z2 = an_ok.z0[1]
    assert abs(z2) > 0.01
    err = error_of(text)
    assert (
        f"infeasible start: |z_2(0)| = {abs(z2):.6g} is not < kb_2 = 0.01; kb_2 = "
        f"{2 * abs(z2):.3g} would do (or kb: auto)" == err.message
    )


@pytest.mark.parametrize(
    "text",
    [
        plant(kb="auto"),
        plant(kb="auto", f2="x3 + x3^3/7 + x1*x2", extra="  kb_floor: 0.05\n  kb_box: 0\n"),
        plant(kb="auto", extra="  kb_box: 0.01\n  kb_ratio: 2\n"),
        plant(kb="[auto, 3, auto]", extra="  compensation: filter\n").replace(
            "kb: [auto, 3, auto]", "kb: [0.5, auto, auto]"
        ),
        spec_text("nonaffine2", kb="auto"),
        spec_text("nonaffine2", kb="auto", reference="input"),
    ],
)
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_kb_auto_is_max_floor_box_width_ratio_z0(text):
    an = analyze_text(text)
    spec = spec_from_text(text)
    c = spec.controller
    box, ratio = float(c.kb_box), float(c.kb_ratio)
    given_floor = c.kb_floor
    fixed = c.kb
    ch = an.chain
    pt = initial_point(ch)
    ref = Reference(ch).evaluate(pt.t, pt.X, pt.theta, yd=pt.yd, filt=pt.filt)
    assert ref.status == 0
    np.testing.assert_allclose(an.z0, ref.z, rtol=1e-12, atol=1e-14)
    if ch.start_order > 1:  # the smooth start matches y', ..: kb is sized by the value blend's
        assert np.all(np.abs(an.z0) <= 1e-12)
        ref = Reference(ch).evaluate(
            pt.t,
            pt.X,
            pt.theta,
            yd=pt.yd,
            filt=pt.filt,
            start=[0.0, ch.transition_offset[0]]
            + [0.0] * (ch.start_order - 1)
            + [1.0 / ch.transition],
        )
    for i, st in enumerate(ch.steps):
        if fixed == "auto" or (isinstance(fixed, tuple) and fixed[i] == "auto"):
            lo, hi = spec.box.get(st.state, (-10.0, 10.0))
            floor = 0.1 * (hi - lo) if given_floor == "auto" else float(given_floor)
            want = max(floor, box * (hi - lo), ratio * abs(ref.z[i]))
            assert st.kb == pytest.approx(want, rel=1e-12, abs=0)
        else:
            assert st.kb == float(fixed[i] if isinstance(fixed, tuple) else fixed)
    assert np.all(np.abs(an.z0) < [s.kb for s in ch.steps])


@pytest.mark.parametrize(
    "extra, kb",
    [
        ("", [1.0, 2.0]),  # the box widths
        ("  kb_box: 0\n  kb_ratio: 2\n", [0.1, 0.2]),
    ],
)
def test_kb_auto_on_robot_link(extra, kb):
    """Box widths (1, 2) by default; the former rule max(0.1, 2 |z_i(0)|) gives the example's
    explicit kb = (0.1, 0.2): floor 0.1 for z_1(0) = 0, and 2 |z_2(0)| = 0.2, z_2(0) = -0.1 of
    the blend of the value only (the smooth start, matching y' too, starts at z = 0)."""
    text = (ROOT / "examples" / "robot_link.yaml").read_text()
    text = text.replace("  kb: [0.1, 0.2]\n", "  kb: auto\n" + extra)
    an = analyze_text(text)
    assert [s.kb for s in an.chain.steps] == pytest.approx(kb, rel=1e-12)
    assert np.all(np.abs(an.z0) <= 1e-15)


# -------------------------------------------------------------------------- gains, options
def test_per_step_list_wrong_length():
    text = plant(extra="  kp: [1, 2]\n")
    err = error_of(text)
    assert err.where.key == "controller.kp"
    assert err.where.line == line_of(text, "kp: [1, 2]")
    assert err.message == (
        "2 values given but the chain has N = 3 steps (give one value, or exactly 3)"
    )


def test_per_step_list_counts_extended_step():
    text = spec_text("nonaffine2", k=[1, 1])  # input auto -> extend, N = 3
    with pytest.raises(SpecError, match=r"2 values given but the chain has N = 3 steps"):
        analyze_text(text)
    an = analyze_text(spec_text("nonaffine2", k=[1, 2, 3], gains="spec"))  # as written
    assert [s.k for s in an.chain.steps] == [1, 2, 3]


def test_robust_sign_with_model_refused():
    text = plant(extra="  robust: sign\n")
    err = error_of(text)
    assert err.where.key == "controller.robust"
    assert err.where.line == line_of(text, "robust: sign")
    assert err.message == (
        "'sign' is discontinuous, and with compensation 'model' steps 1..2 "
        "are differentiated to form alpha'; use robust 'tanh' or 'young', "
        "or compensation 'none' or 'filter'"
    )


@pytest.mark.parametrize(
    "text",
    [
        plant(extra="  robust: sign\n  compensation: none\n"),
        plant(extra="  robust: sign\n  compensation: filter\n"),
        spec_text("scalar1", robust="sign", compensation="model"),
    ],
)
def test_robust_sign_allowed(text):
    an = analyze_text(text)
    assert all(s.robust == "sign" for s in an.chain.steps)


def test_nonsmooth_warning():
    text = plant(f1="x2 + 0.1*abs(x1)")
    an = analyze_text(text, "demo.yaml")
    line = line_of(text, "abs(x1)")
    assert len(an.warnings) == 1
    w = an.warnings[0]
    assert w.startswith(f"demo.yaml:{line}:")
    assert w.endswith(
        "dynamics.x1: f_1 uses abs, which is not smooth, and is differentiated "
        "along the closed loop (A3)"
    )
    # min/max/sign too, and only where differentiated
    an = analyze_text(plant(f2="x3 + 0.1*max(x1, 0) + 0.1*min(x2, 1)"))
    assert len(an.warnings) == 1 and "f_2 uses max, min, which is not smooth" in an.warnings[0]
    assert analyze_text(plant(f1="x2 + 0.1*abs(x1)", extra="  compensation: none\n")).warnings == []
    assert analyze_text(plant(f3="(2 + abs(x1))*u")).warnings == []  # step N: not differentiated
    assert analyze_text(plant()).warnings == []


def test_centres_wrong_width():
    err = error_of(plant(extra="  nn: {centres: [[0, 0], [1, 1]]}\n"))
    assert err.where.key == "controller.nn.centres"
    assert err.message == "each centre needs 4 coordinates (x1, x2, x3, yd); got 2"


# ------------------------------------------------------------------ settling-time bounds
def test_settling_bounds_paper_example():
    an = analyze(load_spec(ROOT / "examples" / "paper_example_a.yaml"))
    assert an.chain.N == 3
    assert round(an.bounds["exact"], 4) == 4.5888
    assert round(an.bounds["paper"], 4) == 8.7435
    p, q = 0.6, 5 / 3
    exact = 2 ** ((1 - p) / 2) / (1 - p) + 3 ** ((q - 1) / 2) * 2 ** ((1 - q) / 2) / (q - 1)
    paper = 2 ** ((3 - p) / 2) / (1 - p) + 2 / (q - 1)
    assert an.bounds["exact"] == pytest.approx(exact, rel=1e-12)
    assert an.bounds["paper"] == pytest.approx(paper, rel=1e-12)


def test_settling_bounds_use_smallest_gains():
    text = plant(extra="  p: 0.5\n  q: 2\n  kp: [3, 2, 4]\n  kq: [5, 0.5, 1]\n")
    an = analyze_text(text)
    kp, kq, N = 2.0, 0.5, 3
    assert an.bounds["paper"] == pytest.approx(2**1.25 / (kp * 0.5) + 2 / (kq * 1.0), rel=1e-12)
    assert an.bounds["exact"] == pytest.approx(
        2**0.25 / (kp * 0.5) + N**0.5 * 2**-0.5 / (kq * 1.0), rel=1e-12
    )
    assert settling_bounds(0.5, 2.0, kp, kq, N) == an.bounds


# ---------------------------------------------------------------------- affine detection
@pytest.mark.parametrize(
    "plant_name, mode, want_mode, N, affine, implicit",
    [
        ("affine2", "auto", "affine", 2, [True, True], ()),
        ("nonaffine2", "auto", "extend", 3, [False, False, True], (1, 2)),
        ("nonaffine2", "invert", "invert", 2, [False, False], (1, 2)),
        ("nonaffine2", "extend", "extend", 3, [False, False, True], (1, 2)),
        ("affine2", "extend", "extend", 3, [True, True, True], ()),
        ("mixed3", "auto", "affine", 3, [True, False, True], (2,)),
        ("scalar1", "auto", "affine", 1, [True], ()),
    ],
)
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_affine_detection_and_mode(plant_name, mode, want_mode, N, affine, implicit):
    ch = analyze_text(spec_text(plant_name, input=mode)).chain
    assert ch.mode == want_mode and ch.N == N
    assert [s.affine for s in ch.steps] == affine
    assert ch.implicit_steps == implicit
    nexts = [s.next for s in ch.steps]
    if want_mode == "extend":
        assert ch.chain_states[-1] == "u" and nexts[-1] == "v" and ch.extended
    else:
        assert nexts[-1] == "u" and not ch.extended


def test_affine_detection_sees_through_forms():
    # u/M - sin(x1): affine; x2*exp(x2): not; x3*(1 + x3) expanded: not
    ch = analyze_text(plant(f1="x2*exp(0.1*x1)", f2="x3*(1 + 0.1*x3^2)", f3="u/2 - sin(x1)")).chain
    assert [s.affine for s in ch.steps] == [True, False, True]
    assert ch.mode == "affine"


# --------------------------------------------------------------------------------- the CLI
def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "fxtgen.cli", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )


@pytest.mark.parametrize(
    "path",
    # one example in the fast set; `fxtgen check` of a whole example is 5-11 s on a busy host
    [p if p.stem == "robot_link" else pytest.param(p, marks=pytest.mark.slow) for p in EXAMPLES],
    ids=lambda p: p.stem,
)
def test_cli_check_examples(path, capsys):
    """`fxtgen check` of every example: the real command line on the robot link, the others
    through the same entry point in this process (the interpreter's start is all a subprocess
    adds)."""
    out = run_cli("check", "--no-margin", str(path)) if path.stem == "robot_link" else None
    if out is None:
        rc = main(["check", "--no-margin", str(path)])
        captured = capsys.readouterr()
        out = subprocess.CompletedProcess([], rc, captured.out, captured.err)
    assert out.returncode == 0, out.stderr
    assert "spec is usable" in out.stdout
    if "law: blf" in path.read_text():  # asymptotic: no bound (tests/derive/test_blf.py)
        assert "the fixed-time settling-time bounds do not apply" in out.stdout
    else:
        ctl = yaml.safe_load(path.read_text()).get("controller") or {}
        p, q = ctl.get("p", 0.6), ctl.get("q", 5 / 3)
        kp, kq = np.min(ctl.get("kp", 1.0)), np.min(ctl.get("kq", 1.0))
        bound = 2 ** ((3 - p) / 2) / (kp * (1 - p)) + 2 / (kq * (q - 1))  # eq. 63, by hand
        assert f"settling-time bound, paper eq. 63: {bound:.3f} s" in out.stdout
    assert out.stderr == ""


def test_cli_check_bad_spec(tmp_path):
    text = plant(f1="x2 + x3")
    path = write_spec(tmp_path, text, "bad.yaml")
    out = run_cli("check", "--no-margin", str(path))
    assert out.returncode == 1
    assert "Traceback" not in out.stderr and "Traceback" not in out.stdout
    line = line_of(text, "  x1: x2 + x3")
    assert out.stderr.startswith(f"{path}:{line}:")
    assert "dynamics.x1: f_1 depends on x3" in out.stderr


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_cli_check_infeasible_and_entry_point(tmp_path):
    path = write_spec(
        tmp_path, plant(kb="[0.1, 5, 50]", extra="  transition: 0\n"), "infeasible.yaml"
    )
    exe = Path(sys.executable).with_name("fxtgen")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "fxtgen.cli"]
    out = subprocess.run(
        cmd + ["check", "--no-margin", str(path)], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 1
    assert "infeasible start: |z_1(0)| = 0.2 is not < kb_1 = 0.1; kb_1 = 0.4 would do" in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_cli_check_report_lines(tmp_path):
    path = write_spec(tmp_path, plant(f1="x2 + 0.1*abs(x1)"), "warn.yaml")
    out = run_cli("check", "--no-margin", str(path))
    assert out.returncode == 3  # usable with warnings (docs/spec.md, the verdict)
    assert f"warning: {path}:5:" in out.stdout
    assert "chain length N = 3, input handling: affine" in out.stdout
    assert math.isfinite(
        float(out.stdout.split("exact coupling (docs section 5): ")[1].split(" s")[0])
    )


def test_reference_reading_a_parameter():
    """`reference:` may use the spec's parameters: the chain's y_d has them inlined, the same law
    as with the number written (was: the numpy reference's 'no value for name' traceback)."""
    text = (ROOT / "examples" / "robot_link.yaml").read_text()
    named = text.replace("parameters: {M: 0.5,", "parameters: {A: 0.1, M: 0.5,").replace(
        "reference: 0.1*sin(t)", "reference: A*sin(t)"
    )
    a = analyze(spec_from_text(named, "a.yaml")).law
    b = analyze(spec_from_text(text, "b.yaml")).law
    X, theta = [0.01, 0.02], [0.1, 0.1]
    assert a.evaluate(0.3, X, theta)["control"] == b.evaluate(0.3, X, theta)["control"]
    assert Reference(a.chain).evaluate(0.3, X, theta).control == pytest.approx(
        b.evaluate(0.3, X, theta)["control"], rel=1e-12
    )
