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

from fxtgen.analysis import analyze
from fxtgen.binding_loader import build_temporary
from fxtgen.law import derive
from fxtgen.reference import ReferenceController
from fxtgen.simulate import plant_rk4
from fxtgen.spec import spec_from_text

#: (plant, actuator): limits that are active in the first second of the tiny loops
CASES = {"affine": ("affine2", {"max": 1.5, "rate": 20.0}),
         "extend": ("nonaffine2", {"max": 0.6, "rate": 5.0})}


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

    from fxtgen.analysis import steady_state_need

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
