"""Run-time parameters (`tunable:`, docs/spec.md): the spec section, the kernels reading them
from s, and the generated C's parameter block, setter and binding, judged against the numpy
reference evaluated at the same values (a chain with those values folded in)."""

from __future__ import annotations

import functools
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fxtgen.codegen import misra
from fxtgen.codegen.build import Codegen
from fxtgen.codegen.loader import build_temporary
from fxtgen.derive.law import derive
from fxtgen.errors import SpecError
from fxtgen.model import tunable
from fxtgen.model.expr import to_text
from fxtgen.pipeline import prepare_spec
from fxtgen.reference import Reference, ReferenceController
from fxtgen.sim.closed_loop import plant_rk4
from fxtgen.spec.load import spec_from_text

ROOT = Path(__file__).resolve().parents[2]
ROBOT = (ROOT / "examples" / "robot_link.yaml").read_text()
PAPER = (ROOT / "examples" / "paper_example_a.yaml").read_text()
GAINS = "tunable: [k, kp, kq, mu, rho_p, rho_q, kb, actuator.max]\n"
#: values other than the defaults, inside the ranges
OTHER = {"k_1": 3.0, "kp_2": 0.7, "kq_1": 1.8, "mu_2": 4.0, "rho_p_1": 0.01, "kb_1": 0.3}


def spec_of(text: str, extra: str):
    return spec_from_text(text + "\n" + extra, "tuned.yaml")


@functools.cache
def law_of(name: str):
    text = {"robot": ROBOT, "paper": PAPER}[name]
    extra = GAINS if name == "robot" else "tunable: [k, kb, mu]\n"
    return prepare_spec(spec_of(text, extra)).law


@functools.cache
def binding(name: str):
    return build_temporary(law_of(name), "double", "tuned.yaml")


def test_spec_section_forms_and_defaults():
    spec = spec_of(ROBOT, "tunable: {k: [0.6, 20], kb: null}\n")
    assert spec.tunable == {"k": tunable.Range(0.6, 20.0), "kb": tunable.Range(0.0, 1e12, True)}
    chain = law_of("robot").chain
    names = [t.name for t in chain.tunables]
    assert names[:4] == ["k_1", "k_2", "kp_1", "kp_2"] and names[-1] == "u_max"
    # the defaults are the chain's values: gains: auto's k, the spec's kb and actuator.max
    values = dict(zip(names, chain.parameter_values(), strict=True))
    assert values["kb_1"] == 0.1 and values["kb_2"] == 0.2 and values["u_max"] == 2.0
    assert values["k_1"] == chain.steps[0].k


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("tunable: [k, gain]\n", "tuned.yaml:43:14: tunable[2]: 'gain' cannot be tunable"),
        ("tunable: [k, k]\n", "'k' is listed twice"),
        ("tunable: {k: [0.1, 3]}\n", "[0.1, 3] is not within k's (0.5, 1e+06]"),
        ("tunable: {kp: [3, 1]}\n", "need lo < hi"),
        ("tunable: [actuator.rate]\n", "actuator.rate is tunable but not declared"),
        ("tunable: {k: [5, 9]}\n", "k_1's default 1.1547"),
    ],
)
def test_spec_errors_name_the_place(extra, message):
    with pytest.raises(SpecError) as info:
        prepare_spec(spec_of(ROBOT, extra))
    assert message in str(info.value)


def test_blf_refuses_a_gain_it_does_not_have():
    blf = (ROOT / "examples" / "robot_link_blf.yaml").read_text()
    with pytest.raises(SpecError, match="kp cannot be tunable under law blf"):
        prepare_spec(spec_of(blf, "tunable: [kp]\n"))
    with pytest.raises(SpecError, match="mu cannot be tunable under law blf: the law has no"):
        prepare_spec(spec_of(blf, "tunable: [mu]\n"))
    # its k (blf.k) is: the kernels read it at run time, as the reference at the same value
    law = prepare_spec(spec_of(blf, "tunable: [k, kb]\n")).law
    chain = law.chain.with_parameters({"k_1": 7.0, "kb_2": 0.25})
    a = replace(law, chain=chain).evaluate(0.2, [0.02, 0.05], [0.0, 0.0])
    r = Reference(chain).evaluate(0.2, [0.02, 0.05], [0.0, 0.0])
    assert a["control"] == pytest.approx(r.control, rel=1e-12)
    assert a["control"] != pytest.approx(law.evaluate(0.2, [0.02, 0.05], [0.0, 0.0])["control"])


@pytest.mark.parametrize("name", ["robot", pytest.param("paper", marks=pytest.mark.slow)])
def test_kernels_at_other_values_match_the_reference(name):
    """The kernels reading P at values other than the defaults = the numpy reference of the
    chain with those values; and = a derivation with them folded in as constants."""
    law = law_of(name)
    chosen = {k: v for k, v in OTHER.items() if k in {t.name for t in law.chain.tunables}}
    chain = law.chain.with_parameters(chosen)
    at = replace(law, chain=chain)
    folded = derive(replace(chain, tunables=()))
    ref = Reference(chain)
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(200):
        X = [rng.uniform(*chain.box[s]) * 0.2 for s in chain.chain_states]
        theta = rng.uniform(0.0, 0.5, chain.N)
        t = float(rng.uniform(0.0, 5.0))
        a, b = at.evaluate(t, X, theta), folded.evaluate(t, X, theta)
        r = ref.evaluate(t, X, theta)
        assert a["status"] == b["status"] == r.status
        if not a["complete"]:
            continue
        checked += 1
        scale = 1.0 + abs(r.control)
        assert abs(a["control"] - r.control) <= 1e-9 * scale
        assert abs(a["control"] - b["control"]) <= 1e-12 * scale
        assert np.allclose(a["theta_dot"], r.theta_dot, rtol=1e-9, atol=1e-12)
    assert checked >= 20


def test_the_defaults_change_nothing():
    """A tunable chain at its defaults = the chain built without `tunable:`."""
    law = law_of("paper")
    plain = prepare_spec(spec_from_text(PAPER, "tuned.yaml")).law
    X, theta = [1.0, 0.1, -0.2], [0.3, 0.1, 0.0]
    a, b = law.evaluate(0.5, X, theta), plain.evaluate(0.5, X, theta)
    assert a["control"] == pytest.approx(b["control"], rel=1e-13)


def test_c_setter_checks_range_and_the_kb_rule():
    mod = binding("robot")
    c = mod.Controller()
    defaults = dict(c.parameters)
    assert defaults == dict(
        zip(mod.PARAMETERS, law_of("robot").chain.parameter_values(), strict=True)
    )
    for name, value in [("k_1", 0.5), ("k_1", float("nan")), ("kb_2", 0.0), ("u_max", 1e13)]:
        with pytest.raises(ValueError, match="outside"):
            c.set_parameter(name, value)
    assert c.parameters == defaults  # a refused value changes nothing
    with pytest.raises(ValueError, match="not a run-time parameter"):
        c.set_parameter("eps_1", 1.0)
    for k in range(300):
        c.step(k * 1e-3, [0.05, 0.0])
    z1 = abs(c.z[0])
    assert z1 > 1e-3
    with pytest.raises(ValueError, match=r"\|z_1\|"):
        c.set_parameter("kb_1", 0.9 * z1)
    c.set_parameter("kb_1", 1.1 * z1)
    assert c.parameters["kb_1"] == 1.1 * z1
    with pytest.raises(ValueError):  # atomic: k_2 fine, kp_1 not: neither is set
        c.set_parameters({"k_2": 5.0, "kp_1": -1.0})
    assert c.parameters["k_2"] == defaults["k_2"]
    c.set_parameters({"k_2": 5.0, "kp_1": 3.0})
    assert c.parameters["k_2"] == 5.0 and c.parameters["kp_1"] == 3.0
    c.reset()
    assert c.parameters == defaults  # init restores the defaults


def mid_run(binding, chain, change: dict, steps: int) -> tuple[float, float, set[int]]:
    """The C (``binding``) and the numpy reference controller in the same loop on the true
    plant, the parameters ``change`` set at sample steps // 2 on both (the reference's chain
    holding them): the worst |u_c - u_r| / max(1, |u_r|) and how far u moved from a C
    controller left at the defaults, and the statuses seen (equal at every sample)."""
    other = chain.with_parameters(change)
    c, unchanged = binding.Controller(), binding.Controller()
    rc = ReferenceController(chain)
    step = plant_rk4(chain, chain.sample_time)
    x, worst, moved, codes = np.array(chain.initial_state), 0.0, 0.0, set()
    for k in range(steps):
        t = k * chain.sample_time
        if k == steps // 2:
            c.set_parameters(change)
            rc.chain, rc.reference = other, Reference(other)
        u_c, u_r = c.step(t, x), rc.step(t, x)
        assert c.status == rc.status, (k, c.status, rc.status)
        codes.add(c.status)
        worst = max(worst, abs(u_c - u_r) / max(1.0, abs(u_r)))
        moved = max(moved, abs(u_c - unchanged.step(t, x)))
        x = np.asarray(step(t, x, u_c)).ravel()
    return worst, moved, codes


#: the paper example's reference costs ~15 ms a sample: its loop is slow, robot's stays fast
@pytest.mark.parametrize("name", ["robot", pytest.param("paper", marks=pytest.mark.slow)])
def test_c_loop_with_a_mid_run_change_matches_the_reference(name):
    """The C and the numpy reference controller in the same loop on the true plant, the
    gains changed at t = 0.5 s to other values (on both): u the same at every sample."""
    chain = law_of(name).chain
    chosen = {k: v for k, v in OTHER.items() if k in {t.name for t in chain.tunables}}
    chosen.pop("kb_1", None)  # kb: its own test (the rule)
    worst, moved, _ = mid_run(binding(name), chain, chosen, 1000)
    assert worst <= 1e-8
    assert moved > 1e-3  # the change does change u


def test_u_max_is_read_at_run_time():
    mod = binding("robot")
    c = mod.Controller()
    c.set_parameter("u_max", 0.01)
    u = c.step(0.0, [0.09, 0.5])
    assert abs(u) == pytest.approx(0.01)
    c.set_parameter("u_max", 2.0)
    assert abs(c.step(1e-3, [0.09, 0.5])) > 0.01


def test_header_documents_each_parameter():
    files = Codegen(law_of("robot"), "double", "tuned.yaml").render()
    h = files["robot_link.h"]
    assert (
        "#define ROBOT_LINK_P_KB_1 12  /* kb_1: default 0.1, range (0, 1e+12], above |z_1| */" in h
    )
    assert (
        "int robot_link_set_parameter(robot_link_state *st, int index, robot_link_real value);" in h
    )
    assert "ROBOT_LINK_U_MAX" not in h  # the limit is a parameter, not a constant


# -- parameters of the model and the reference ---------------------------------------------

MODEL = "tunable: {M: [0.3, 1.0], m: null, A: null, k: null}\n"


def robot_with_amplitude() -> str:
    return ROBOT.replace("parameters: {M: 0.5,", "parameters: {A: 0.1, M: 0.5,").replace(
        "reference: 0.1*sin(t)", "reference: A*sin(t)"
    )


@functools.cache
def model_law():
    return prepare_spec(spec_of(robot_with_amplitude(), MODEL)).law


@functools.cache
def model_binding():
    return build_temporary(model_law(), "double", "tuned.yaml")


def test_model_parameters_spec():
    law = model_law()
    chain = law.chain
    assert chain.model_parameters == {"M": 0.5, "m": 1.0, "A": 0.1}
    ranges = {t.name: t.range for t in chain.tunables}
    assert ranges["M"] == tunable.Range(0.3, 1.0)
    assert ranges["m"] == tunable.Range(0.1, 10.0) and ranges["A"] == tunable.Range(0.01, 1.0)
    # the law reads them by name; the simulated plant keeps its own values
    assert "M" in to_text(chain.steps[1].f) and "A" in to_text(chain.reference)
    assert "M" not in to_text(chain.plant[1])
    header = Codegen(law, "double", "tuned.yaml").render()["robot_link.h"]
    assert "#define ROBOT_LINK_P_M 0  /* M: default 0.5, range [0.3, 1] */" in header
    with pytest.raises(SpecError, match="two run-time parameters named k_1"):
        prepare_spec(spec_of(ROBOT.replace("{M: 0.5,", "{k_1: 2, M: 0.5,"), "tunable: [k, k_1]"))


def test_model_parameters_at_other_values_match_the_reference():
    law = model_law()
    chain = law.chain.with_parameters({"M": 0.8, "m": 1.4, "A": 0.15, "k_2": 2.0})
    at, ref = replace(law, chain=chain), Reference(chain)
    rng = np.random.default_rng(3)
    for _ in range(50):
        X = [rng.uniform(-0.1, 0.1), rng.uniform(-0.2, 0.2)]
        theta, t = rng.uniform(0, 0.5, 2), float(rng.uniform(0, 5))
        a, r = at.evaluate(t, X, theta), ref.evaluate(t, X, theta)
        assert a["status"] == r.status
        if a["complete"]:
            assert abs(a["control"] - r.control) <= 1e-9 * (1 + abs(r.control))


def test_c_loop_with_model_parameters_changed_mid_run():
    """The controller's model mass and inertia and the reference's amplitude changed at
    t = 0.5 s: the C and the numpy reference controller in the same loop, u equal to 1e-8;
    the change moves u."""
    change = {"M": 0.55, "m": 1.2, "A": 0.12}
    worst, moved, _ = mid_run(model_binding(), model_law().chain, change, 1000)
    assert worst <= 1e-8 and moved > 1e-3


@pytest.mark.slow  # 1200 samples of a Newton step through the numpy reference (~10 s CPU)
def test_newton_step_with_model_parameters_on_maglev():
    """A plant the examples do not contain (tests/plants/maglev.yaml: f_2 non-affine in the
    coil current, solved by Newton): its mass m and force constant kf run-time parameters,
    changed mid-run with k_1: the C = the numpy reference controller in the same loop."""
    text = (ROOT / "tests" / "plants" / "maglev.yaml").read_text()
    law = prepare_spec(spec_of(text, "tunable: [k, m, kf]\n")).law
    chain = law.chain
    assert chain.implicit_steps == (2,) and "kf" in to_text(chain.steps[1].f)
    change = {"m": 0.055, "kf": 7.5e-5, "k_1": 2 * chain.steps[0].k}
    worst, _, codes = mid_run(build_temporary(law, "double", "maglev.yaml"), chain, change, 1200)
    assert worst <= 1e-8 and codes == {0}


@pytest.mark.slow  # cppcheck over the whole controller
def test_tunable_build_misra_clean():
    """The parameter block, its setters and the kernels reading it add no MISRA finding."""
    if shutil.which("cppcheck") is None:
        pytest.skip("cppcheck not installed (.ci/run installs it)")
    res = misra.check_codegen(Codegen(law_of("robot"), "double", "tuned.yaml"))
    assert res.of("template") == [], misra.format_report(res)
    assert res.undocumented() == [], misra.format_report(res)


@pytest.mark.parametrize("compiler", ["gcc", "clang"])
@pytest.mark.parametrize("precision", ["double", "float"])
@pytest.mark.slow  # four strict compiles
def test_tunable_build_compiles_strictly(compiler, precision, tmp_path):
    if shutil.which(compiler) is None:
        pytest.skip(f"{compiler} not installed")
    flags = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-Wconversion", "-Wshadow"]
    flags += ["-Wdouble-promotion", "-Wfloat-conversion"] if precision == "float" else []
    for law in (law_of("robot"), model_law()):  # gains, kb, u_max; M, m, A, k
        for name, text in Codegen(law, precision, "tuned.yaml").render().items():
            (tmp_path / name).write_text(text)
        cmd = [compiler, *flags, "-O2", "-c", str(tmp_path / "robot_link.c"), "-o", "c.o"]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
        assert proc.returncode == 0 and proc.stderr == "", proc.stderr
