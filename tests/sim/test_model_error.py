"""`flow: compensated` under model error (docs/control-law.md sections 3 and 6): the loop
that used to leave its constraint holds it (the params+-50 rows of the battery)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fxtgen.analysis.analyze import analyze
from fxtgen.evaluate.robustness import case_plant
from fxtgen.model.cases import PRESETS
from fxtgen.reference import Reference
from fxtgen.sim.closed_loop import Conditions, simulate
from fxtgen.spec.load import load_spec

SPEC = Path(__file__).resolve().parents[2] / "examples" / "nonaffine_benchmark.yaml"


def params_run(flow: str, t_final: float):
    """The battery's params+50 row of the non-affine benchmark through the CasADi kernels."""
    spec = load_spec(SPEC)
    # the gains as written: the flows compared, not gains: auto's floors on top
    spec = replace(spec, controller=replace(spec.controller, flow=flow, gains="spec"))
    law = analyze(spec).law
    ch = law.chain
    ch = replace(ch, plant=case_plant(spec, ch, PRESETS["params+50"]))
    return simulate(replace(law, chain=ch), t_final=t_final, conditions=Conditions(hold=True))


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_params_plus_50_holds_with_the_compensated_flow_only():
    before = params_run("nominal", 2.2)
    after = params_run("compensated", 2.2)
    # nominal flow: z_3 leaves kb_3 at 1.86 s (measured in C), the run keeps going on the
    # fallback output
    assert np.any(before.status != 0)
    assert (np.abs(before.z) / before.kb).max() > 1.0
    # compensated flow: every |z_i| stays below 0.5 kb_i, theta stays small
    assert np.all(after.status == 0)
    assert (np.abs(after.z) / after.kb).max() < 0.5
    assert after.theta.max() < 1.0


def test_reference_and_casadi_agree_on_the_compensated_flow():
    """N = 3 with two estimates (x_1', x_2') and the extended input: the reference's passes
    against the lazy CasADi series, and both against the nominal flow (which must differ)."""
    spec = load_spec(SPEC)
    laws = {
        flow: analyze(replace(spec, controller=replace(spec.controller, flow=flow))).law
        for flow in ("compensated", "nominal")
    }
    ref = Reference(laws["compensated"].chain)
    rng = np.random.default_rng(3)
    x0 = np.array([0.5, 0.0, 0.0])
    worst, apart = 0.0, 0.0
    for _ in range(12):
        t = rng.uniform(0.3, 3.0)  # inside the adaptation ramp: R(t) has derivatives
        X = x0 + rng.normal(0.0, 0.05, 3)
        theta = rng.uniform(0.0, 2.0, 3)
        ev = laws["compensated"].evaluate(t, X, theta)
        r = ref.evaluate(t, X, theta)
        nom = laws["nominal"].evaluate(t, X, theta)
        if ev["status"] or r.status or nom["status"]:
            continue
        for got, want in ((ev["control"], r.control), *zip(ev["alpha"], r.alpha, strict=True)):
            worst = max(worst, abs(got - want) / (1.0 + abs(want)))
        apart = max(apart, abs(ev["control"] - nom["control"]) / (1.0 + abs(nom["control"])))
    assert worst <= 1e-12
    assert apart > 1e-3


FLEX = SPEC.parent / "flexible_joint.yaml"


def flex_params_minus_50(k_rate: float, t_final: float):
    """The flexible joint's params-50 row (resistance halved) through the CasADi kernels, with
    the gains as k_rate makes them (gains: spec: no damping floor of gains: auto on top)."""
    spec = load_spec(FLEX)
    spec = replace(spec, controller=replace(spec.controller, k_rate=k_rate, gains="spec"))
    law = analyze(spec).law
    ch = law.chain
    ch = replace(ch, plant=case_plant(spec, ch, PRESETS["params-50"]))
    return [st.k for st in ch.steps], simulate(
        replace(law, chain=ch), t_final=t_final, conditions=Conditions(hold=True)
    )


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_k_rate_floors_the_current_loop_gain_and_holds_the_resistance_error():
    k_off, before = flex_params_minus_50(0.0, 0.6)
    k_on, after = flex_params_minus_50(1.0, 0.6)
    assert k_off == [1.0] * 5
    assert k_on == [1.0, 1.0, 1.0, 1.0, pytest.approx(100.0)]  # R / L of the current step
    # k_5 = 1: z_5 leaves kb_5 at 0.51 s (measured in C); k_5 = R/L: well inside
    assert np.any(before.status != 0)
    assert np.all(after.status == 0)
    assert (np.abs(after.z) / after.kb).max() < 0.5


def test_k_rate_floor_is_said_with_its_rate():
    """`fxtgen check` prints which k_i the floor raised and from what (Analysis.k_floors)."""
    spec = replace(load_spec(FLEX), controller=replace(load_spec(FLEX).controller, gains="spec"))
    an = analyze(spec)
    assert [st.k for st in an.chain.steps][4] == pytest.approx(100.0)
    assert len(an.k_floors) == 1 and an.k_floors[0].startswith("k_5 = 100 (k_rate 1 x")
    assert "= 100/s; was 1)" in an.k_floors[0]
    off = analyze(replace(spec, controller=replace(spec.controller, k_rate=0.0)))
    assert off.k_floors == []


def test_k_rate_leaves_state_dependent_slopes_alone():
    spec = load_spec(SPEC.parent / "paper_example_a.yaml")  # d f_2/d x_2 = 2 sin(1) at x(0)
    spec = replace(spec, controller=replace(spec.controller, gains="spec"))  # k_rate alone
    assert [st.k for st in analyze(spec).law.chain.steps] == [1.0, 1.0, 1.0]


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_rest_state_is_the_models_equilibrium_through_x1():
    """x0-sweep starts (docs/robustness.md): the flexible joint at rest through x_1(0), against
    the closed form (link at rest: spring torque = m g l sin x_1; motor at rest: K_t x_5 =
    spring torque), and the spec's zeros where they are already at rest."""
    from fxtgen.evaluate.robustness import rest_state

    ch = analyze(load_spec(FLEX)).law.chain
    x1 = 0.8
    x = rest_state(ch, x1)
    d = x[2] - x1
    tau = 0.4 * d + 0.4 * d**3
    assert tau == pytest.approx(0.1 * np.sin(x1), abs=1e-10)
    assert x[4] == pytest.approx(tau / 0.05, abs=1e-8)
    assert x[1] == x[3] == 0.0
    paper = analyze(load_spec(SPEC.parent / "paper_example_a.yaml")).law.chain
    assert rest_state(paper, -1.2) == (-1.2, 0.0, 0.0)
