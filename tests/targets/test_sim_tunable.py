"""The closed-loop simulator and campaigns with run-time parameters (`tunable:`): a scenario's
parameters set in the C controller after init, judged against the Python closed loop of the
CasADi kernels at a chain holding those values (tests/codegen/test_tunable.py judges those
against the numpy reference); a campaign varying a gain across runs of one build."""

from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fxtgen.errors import FxtError, SpecError
from fxtgen.evaluate.campaign import Campaign, run
from fxtgen.model.status import BAD_SCENARIO
from fxtgen.pipeline import prepare_spec
from fxtgen.sim.closed_loop import simulate
from fxtgen.spec.load import spec_from_text
from fxtgen.targets.sim import Engine

ROBOT = (Path(__file__).resolve().parents[2] / "examples" / "robot_link.yaml").read_text()
TUNABLE = "tunable: [k, kp, kb, mu]\n"


def spec_of(extra: str = ""):
    return spec_from_text(ROBOT + "\n" + TUNABLE + extra, "tuned.yaml")


@functools.cache
def setup():
    spec = spec_of()
    pipe = prepare_spec(spec)
    return spec, pipe.law, Engine.build(pipe.law, spec, "tuned.yaml")


def test_scenario_parameters_drive_the_c_loop_as_the_reference():
    """A scenario with other gains and kb = the numpy reference controller of the chain with
    them, on the true plant over 2 s; max |z_i| / kb_i against the scenario's kb."""
    spec, law, eng = setup()
    names = list(eng.module.CONTROLLER_PARAMETERS)
    other = {"k_1": 2.5, "kp_2": 0.8, "mu_1": 3.0, "kb_1": 0.15, "kb_2": 0.3}
    sc = eng.scenarios(1)
    for name, value in other.items():
        sc["params"][0, names.index(name)] = value
    sc["t_final"] = 2.0
    traj, m = eng.trajectory(sc[0])
    chain = law.chain.with_parameters(other)
    ref = simulate(replace(law, chain=chain), t_final=2.0)
    assert traj.message is None and ref.message is None and traj.t.size == 2001
    for key in ("x", "u", "z", "theta"):
        a, b = getattr(traj, key), getattr(ref, key)
        assert np.max(np.abs(a - b) / np.maximum(1, np.abs(b))) <= 1e-8, key
    kb = np.array([0.15, 0.3])
    assert list(traj.kb) == list(kb)
    assert np.allclose(m["max_z_over_kb"], np.max(np.abs(ref.z), axis=0) / kb, rtol=1e-8)
    # the defaults: what the spec's chain does (another u than with the values above)
    base, _ = eng.trajectory(eng.scenarios(1)[0])
    assert np.max(np.abs(base.u[:2001] - traj.u)) > 1e-3


def test_a_refused_parameter_is_an_invalid_scenario():
    _, _, eng = setup()
    sc = eng.scenarios(2)
    sc["params"][1, list(eng.module.CONTROLLER_PARAMETERS).index("k_1")] = 0.2  # k > 1/2
    sc["t_final"] = 0.1
    m = eng.run(sc)
    assert int(m["status"][0]) == 0 and int(m["status"][1]) == BAD_SCENARIO
    assert int(m["samples"][1]) == 0


def test_campaign_varies_a_gain_without_a_rebuild():
    spec, law, eng = setup()
    cfg = Campaign.from_spec(
        spec, samples=6, vary=["tunable.k=uniform(1, 4)", "tunable.kb_2=around(0.05)"]
    )
    cfg = replace(cfg, t_final=0.5)
    cols, _ = run(eng, cfg, workers=0)
    k1, k2, kb2 = cols["tunable_k_1"], cols["tunable_k_2"], cols["tunable_kb_2"]
    assert np.all(k1 == k2) and np.all((k1 >= 1) & (k1 <= 4)) and np.ptp(k1) > 0.5
    assert np.all(np.abs(kb2 - 0.2) <= 0.05) and np.all(cols["tunable_kb_1"] == 0.1)
    assert np.all(cols["status"] == 0)
    # each row is the reference loop at its own gains
    k = int(np.argmax(k1))
    chain = law.chain.with_parameters({"k_1": k1[k], "k_2": k2[k], "kb_2": kb2[k]})
    ref = simulate(replace(law, chain=chain), t_final=0.5)
    assert cols["peak_u"][k] == pytest.approx(np.max(np.abs(ref.u)), rel=1e-8)
    assert cols["max_z_over_kb_2"][k] == pytest.approx(
        np.max(np.abs(ref.z[:, 1])) / kb2[k], rel=1e-8
    )


@pytest.mark.parametrize(
    ("flag", "message"),
    [
        ("tunable.k=uniform(0.1, 3)", "leaves the range of tunable.k: (0.5, 1e+06]"),
        ("tunable.eps=uniform(0.1, 3)", "cannot vary 'tunable.eps'"),
    ],
)
def test_campaign_flags_checked(flag, message):
    with pytest.raises(FxtError) as info:
        Campaign.from_spec(spec_of(), samples=2, vary=[flag])
    assert message in str(info.value)


def test_spec_vary_of_a_parameter_not_tunable_is_an_error():
    with pytest.raises(SpecError, match="cannot vary 'tunable.kq'"):
        spec_of("campaign: {vary: {tunable.kq: 'uniform(1, 2)'}}\n")


def test_scenario_model_and_reference_parameters():
    """A scenario setting the controller's model mass M and the reference's amplitude A: the
    C loop = the Python loop of the chain holding them, and y_d of the run is A sin t."""
    text = ROBOT.replace("parameters: {M: 0.5,", "parameters: {A: 0.1, M: 0.5,").replace(
        "reference: 0.1*sin(t)", "reference: A*sin(t)"
    )
    spec = spec_from_text(text + "\ntunable: [M, A]\n", "tuned.yaml")
    law = prepare_spec(spec).law
    eng = Engine.build(law, spec, "tuned.yaml")
    assert list(eng.module.CONTROLLER_PARAMETERS) == ["M", "A"]
    sc = eng.scenarios(1)
    sc["params"][0] = [0.6, 0.2]
    sc["t_final"] = 1.0
    traj, _ = eng.trajectory(sc[0])
    chain = law.chain.with_parameters({"M": 0.6, "A": 0.2})
    ref = simulate(replace(law, chain=chain), t_final=1.0)
    assert np.max(np.abs(traj.yd - 0.2 * np.sin(traj.t))) <= 1e-15
    for key in ("x", "u", "yd"):
        a, b = getattr(traj, key), getattr(ref, key)
        assert np.max(np.abs(a - b) / np.maximum(1, np.abs(b))) <= 1e-8, key
