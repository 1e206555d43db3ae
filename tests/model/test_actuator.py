"""Actuator limits (`actuator: {max, rate}`, docs/control-law.md section 4): the generated C
(double and float, through the binding) never outputs |u| > max nor changes u faster than
rate, holds theta while a limit is active (anti-windup), and agrees with the numpy reference's
step semantics; `check` compares the reference's steady-state need with max."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from specs import spec_text

from fxtgen.analysis.analyze import analyze
from fxtgen.codegen.loader import build_temporary
from fxtgen.derive.law import derive
from fxtgen.reference import ReferenceController
from fxtgen.sim.closed_loop import plant_rk4
from fxtgen.spec.load import spec_from_text

#: (plant, actuator): limits that are active in the first second of the tiny loops
CASES = {
    "affine": ("affine2", {"max": 1.5, "rate": 20.0}),
    "extend": ("nonaffine2", {"max": 0.6, "rate": 5.0}),
}


def _chain(plant: str, actuator: dict):
    # transition: 0: the initial error (y_d'(0) against the plant at rest) drives the limits
    doc = yaml.safe_load(spec_text(plant, t_final=2.0, transition=0))
    doc["actuator"] = actuator
    return analyze(spec_from_text(yaml.safe_dump(doc), "tiny.yaml")).chain


def _loop(chain, ctrl, seconds: float = 1.5):
    rk4 = plant_rk4(chain, chain.sample_time)
    x = np.array(chain.initial_state, float)
    us, thetas = [], []
    for k in range(int(round(seconds / chain.sample_time))):
        t = k * chain.sample_time
        thetas.append(np.array(ctrl.theta, float))
        us.append(ctrl.step(t, x))
        assert ctrl.status == 0
        x = np.asarray(rk4(t, x, us[-1]), float).ravel()
    thetas.append(np.array(ctrl.theta, float))
    return np.array(us), np.array(thetas)


@pytest.mark.parametrize("precision", ["double", "float"])
@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_limits_hold_in_c(case, precision):
    plant, act = CASES[case]
    chain = _chain(plant, act)
    binding = build_temporary(derive(chain), precision)
    us, thetas = _loop(chain, binding.Controller())
    umax = float(np.float32(act["max"])) if precision == "float" else act["max"]
    assert np.max(np.abs(us)) <= umax
    h = chain.sample_time
    steps = np.abs(np.diff(np.concatenate([[chain.u0 if chain.extended else 0.0], us])))
    assert np.max(steps) <= act["rate"] * h * (1 + 1e-5)
    on_limit = (np.abs(us) >= umax * (1 - 1e-6)) | (steps >= act["rate"] * h * (1 - 1e-5))
    assert on_limit.sum() >= 5, "the limits never acted: the test would be vacuous"
    if precision == "double":
        ref_us, ref_thetas = _loop(chain, ReferenceController(chain))
        assert np.max(np.abs(us - ref_us) / np.maximum(1.0, np.abs(ref_us))) <= 1e-8
        assert np.max(np.abs(thetas - ref_thetas)) <= 1e-8
        # anti-windup: theta frozen on the samples where the affine output was limited
        if not chain.extended:
            held = np.all(np.diff(thetas, axis=0) == 0.0, axis=1)
            assert held[on_limit].all() and not held.all()


def test_check_reports_feasibility():
    from dataclasses import replace

    from fxtgen.analysis.path import steady_state_need

    chain = replace(_chain("affine2", {"max": 1.5}), transition=0.0)  # y_r = y_d = sin t
    need = steady_state_need(derive(chain))
    # affine2 tracking sin t with x1 = sin t, x2 = cos t - 0.3 sin(sin t):
    # u = (x2' - x1 x2) / (2 + cos x1) along the exact trajectory
    ts = np.linspace(0, chain.t_final, 401)
    x1, x1d, x1dd = np.sin(ts), np.cos(ts), -np.sin(ts)
    x2 = x1d - 0.3 * np.sin(x1)
    x2d = x1dd - 0.3 * np.cos(x1) * x1d
    u = (x2d - x1 * x2) / (2 + np.cos(x1))
    assert need == pytest.approx(float(np.max(np.abs(u))), rel=1e-9)
    assert math.isfinite(need)


def test_actuator_spec_errors():
    from fxtgen.errors import SpecError

    doc = yaml.safe_load(spec_text("nonaffine2", u0=0.8))
    doc["actuator"] = {"max": 0.5}
    with pytest.raises(SpecError, match="u0 = 0.8 is outside the actuator limit"):
        analyze(spec_from_text(yaml.safe_dump(doc), "tiny.yaml"))
    doc["actuator"] = {"max": -1, "rat": 2}
    with pytest.raises(SpecError) as err:
        spec_from_text(yaml.safe_dump(doc), "tiny.yaml")
    assert "actuator.max" in str(err.value) and "unknown key 'rat'" in str(err.value)


def _smooth_chain(actuator: dict, x0=(1.3, 0.0), t_final: float = 3.0):
    """affine2 with the default smooth start (transition: auto) and its limit."""
    doc = yaml.safe_load(spec_text("affine2", t_final=t_final))
    doc["initial_state"] = list(x0)
    doc["actuator"] = actuator
    return analyze(spec_from_text(yaml.safe_dump(doc), "tiny.yaml"))


@pytest.mark.parametrize("precision", ["double", "float"])
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_limit_holds_through_the_smooth_start(precision):
    """A start the limit cannot follow (x1(0) = 1.3 against kb_1 = 1.5: the derivative terms
    fade fast to keep y_r within kb_1, predicted need 5.9 > max = 3): the C never outputs
    |u| > max while the limit acts, every z_i = 0 at the first sample (the start matches y and
    y'), and it agrees with the reference controller (double)."""
    an = _smooth_chain({"max": 3.0})
    chain = an.chain
    assert chain.start_order == 2 and chain.transition == 4.0
    binding = build_temporary(derive(chain), precision)
    ctrl = binding.Controller()
    us, _ = _loop(chain, ctrl)
    umax = float(np.float32(3.0)) if precision == "float" else 3.0
    assert np.max(np.abs(us)) <= umax
    assert (np.abs(us) >= umax * (1 - 1e-6)).sum() >= 5, "the limit never acted"
    if precision == "double":
        ref_us, _ = _loop(chain, ReferenceController(chain))
        assert np.max(np.abs(us - ref_us) / np.maximum(1.0, np.abs(ref_us))) <= 1e-8
        first = binding.Controller()
        first.step(0.0, np.array(chain.initial_state))
        assert np.max(np.abs(first.z)) <= 1e-12


def test_transition_auto_from_the_limit():
    """`transition: auto`: the shortest T of the ladder whose predicted need fits half the limit
    (affine2 from x(0) = (0.2, 0): 1.45 at T = 2 s), else the T of the smallest need (limit 1:
    T = 3 s, 1.16); the need printed is steady_state_need over [0, T + 1 s]."""
    from fxtgen.analysis.path import steady_state_need
    from fxtgen.analysis.transition import NEED_RATE

    fits = _smooth_chain({"max": 3.0}, x0=(0.2, 0.0), t_final=6.0)
    assert fits.chain.transition == 2.0 and "fits" in fits.transition
    tight = _smooth_chain({"max": 1.0}, x0=(0.2, 0.0), t_final=6.0)
    assert tight.chain.transition == 3.0 and "none fits" in tight.transition
    need = steady_state_need(tight.law, int(NEED_RATE * 4.0) + 1, 4.0)
    assert f"T = 3 s: {need:.3g}" in tight.transition
    doc = yaml.safe_load(spec_text("affine2", t_final=6.0, transition=2.5))
    doc["actuator"] = {"max": 1.0}
    explicit = analyze(spec_from_text(yaml.safe_dump(doc), "t.yaml"))  # a number: kept
    assert explicit.chain.transition == 2.5 and explicit.transition == ""
