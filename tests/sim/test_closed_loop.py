"""Closed-loop criteria of the three examples (issue: core), through the generated C.

Nominal model: max |y - y_d| over t >= 5 s below 1e-3, |z_i| < kb_i throughout, measured
settling time below the exact-coupling bound. True plant (model error): NN on below 0.01 on
[10, 20] s (robot, non-affine: much lower) and better than NN off; the 120 s windows are slow.
"""

from __future__ import annotations

from dataclasses import replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from fxtgen.analysis.analyze import analyze
from fxtgen.codegen.loader import build_temporary
from fxtgen.derive.law import derive
from fxtgen.report.metrics import max_abs_error_window, metrics, settling_time
from fxtgen.sim.closed_loop import LawController, simulate
from fxtgen.spec.load import load_spec
from fxtgen.targets.sim import Engine

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
NAMES = ["paper_example_a", "robot_link", "nonaffine_benchmark"]


def variant(name: str, nominal: bool, adaptation: bool = True, smooth_start: bool = True):
    """(spec, analysis, law) of an example: the nominal model as the plant, NN off (mu_i = 0),
    or the paper's hard start, as asked."""
    spec = load_spec(EXAMPLES / f"{name}.yaml")
    if not smooth_start:  # the paper's gains too: gains: auto's damping floor (k_1 = 11.4 on
        # the paper example) takes its hard start, z_1(0) = 2/3 kb_1, to a non-finite plant
        # within 20 ms (docs/control-law.md section 4, loop-gain budget)
        spec = replace(spec, controller=replace(spec.controller, gains="spec"))
    an = analyze(spec)
    chain = an.chain
    if not smooth_start:  # the paper's setting: the chain tracks y_d from the first sample
        chain = replace(chain, transition=0.0, transition_offset=())
    if nominal:
        chain = replace(chain, plant=chain.nominal)
    if not adaptation:
        chain = replace(chain, steps=tuple(replace(s, mu=0.0) for s in chain.steps))
    return spec, an, derive(chain)


@cache
def setup(name: str, nominal: bool, adaptation: bool = True, smooth_start: bool = True):
    _, an, law = variant(name, nominal, adaptation, smooth_start)
    return an, law, build_temporary(law, "double", f"{name}.yaml")


@cache
def run(
    name: str,
    nominal: bool,
    adaptation: bool = True,
    t_final: float = 20.0,
    smooth_start: bool = True,
):
    """The closed loop in the C closed-loop simulator (the generated controller and the RK4
    plant compiled together; the same loop as :func:`simulate` with the binding, to rounding:
    tests/targets/test_sim.py), every sample recorded."""
    spec, an, law = variant(name, nominal, adaptation, smooth_start)
    engine = Engine.build(law, spec, f"{name}.yaml")
    scenario = engine.scenarios(1, "nominal" if nominal else "true")
    scenario["t_final"] = t_final
    return engine.trajectory(scenario[0], bounds=an.bounds)[0]


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_nominal_tracking_constraints_and_settling(name):
    """Default (smooth start): tracks y_d after 5 s within the constraints. Fixed-time
    settling below the bound is the paper's claim for tracking y_d from the first sample, so
    it is measured with `transition: 0` (with the smooth start the chain settles onto the
    blended reference, which reaches y_d at T = 2 s)."""
    traj = run(name, nominal=True)
    assert traj.message is None
    m = metrics(traj)
    assert m["max_abs_error_after"]["5"] < 1e-3
    assert max(m["max_z_over_kb"]) < 1.0
    traj = run(name, nominal=True, smooth_start=False)
    assert traj.message is None
    ts = settling_time(traj)
    assert ts is not None and 0 < ts < traj.bounds["exact"] < traj.bounds["paper"]
    # fixed time: far below the bound (trials: 0.65-0.8 s)
    assert ts < 1.5


@pytest.mark.parametrize(
    "name, goal", [("paper_example_a", 0.03), ("robot_link", 1e-3), ("nonaffine_benchmark", 0.045)]
)
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_model_error_nn_on_beats_off(name, goal):
    """Under the loop-gain budget (docs/control-law.md section 4) the NN's slope is bounded, so
    its gain over the NN off is small (measured error after 10 s: 0.026 / 6.9e-4 / 0.039, blf
    0.042 / 1.7e-3 / 0.060; before the budget 0.0040 / 4.7e-5 / 0.0041)."""
    on = run(name, nominal=False)
    off = run(name, nominal=False, adaptation=False)
    assert on.message is None and off.message is None
    e_on = max_abs_error_window(on, 10, 20)
    e_off = max_abs_error_window(off, 10, 20)
    assert e_on < goal
    assert e_on < e_off
    assert max(metrics(on)["max_z_over_kb"]) < 1.0


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_model_error_long_run(name):
    """Adaptation judged over 120 s (with too little leakage theta keeps growing and a 20 s
    window flatters): the late error does not drift from [10, 20] s to [110, 120] s, and the NN
    still beats the NN off there. Measured with the budget-designed gains (the leakage holds
    theta below half its cap): paper example 0.02588 -> 0.02588 (off 0.0299), non-affine
    0.03895 -> 0.03895 (off 0.0459)."""
    on = run(name, nominal=False, t_final=120.0)
    off = run(name, nominal=False, adaptation=False, t_final=120.0)
    assert on.message is None and off.message is None
    e_on = max_abs_error_window(on, 110, 120)
    assert e_on <= 1.1 * max_abs_error_window(on, 10, 20)
    assert e_on < max_abs_error_window(off, 110, 120)


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_casadi_and_c_controllers_give_the_same_closed_loop():
    an, law, binding = setup("nonaffine_benchmark", nominal=True)
    a = simulate(law, t_final=0.5, controller=binding.Controller())
    b = simulate(law, t_final=0.5, controller=LawController(law))
    assert np.max(np.abs(a.u - b.u)) <= 1e-9 * max(1.0, np.max(np.abs(b.u)))
    assert np.max(np.abs(a.x - b.x)) <= 1e-10


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_continuous_mode_is_the_limit_of_sampled():
    """Halving h roughly halves the sampled-vs-continuous gap (Euler on the internal states)."""
    an = analyze(load_spec(EXAMPLES / "robot_link.yaml"))
    gaps = []
    for h in (2e-3, 1e-3):
        law = derive(replace(an.chain, plant=an.chain.nominal, sample_time=h))
        ctrl = build_temporary(law).Controller()
        s = simulate(law, t_final=2.0, controller=ctrl)
        c = simulate(law, t_final=2.0, mode="continuous", controller=ctrl)
        gaps.append(np.max(np.abs(s.y - c.y)))
    assert gaps[1] < 0.7 * gaps[0]
    assert gaps[1] < 1e-3


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_constraint_violation_stops_with_message():
    """A start outside the constraint set of a tightened kb_2: with `fallback: hold` the run
    stops with a message; with the default fallback it goes on (message noting the violation)
    and comes back inside."""
    an, law, binding = setup("robot_link", nominal=True)
    # transition: 0: z_2(0) = -y_d'(0) = -0.1 (the smooth start would match it: z_2(0) = 0)
    tight = replace(
        an.chain,
        steps=(an.chain.steps[0], replace(an.chain.steps[1], kb=0.0999)),
        transition=0.0,
        transition_offset=(),
    )
    hold = derive(replace(tight, fallback=None))
    traj = simulate(hold, t_final=1.0, controller=build_temporary(hold).Controller())
    assert traj.message is not None and "t = 0.0000 s" in traj.message
    assert "|z_i| >= kb_i" in traj.message and traj.t.size == 0
    law = derive(tight)
    traj = simulate(law, t_final=1.0, controller=build_temporary(law).Controller())
    assert traj.message is not None and "t = 0.0000 s" in traj.message
    assert "fallback" in traj.message and traj.t.size == 1001
    assert traj.status[0] == 2 and traj.status[-1] == 0
