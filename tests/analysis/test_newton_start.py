"""Newton starts inside the box (the centre of the unknown's box, then the previous solution),
in the CasADi law, the numpy reference and the generated C; a failing solve is reported as
such: which step, from where, why."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fxtgen.analysis.analyze import analyze
from fxtgen.analysis.kb import initial_point
from fxtgen.codegen.loader import build_temporary
from fxtgen.errors import SpecError
from fxtgen.reference import Reference, ReferenceController
from fxtgen.spec.load import load_spec, spec_from_text

PLANTS = Path(__file__).resolve().parent.parent / "plants"


@pytest.fixture(scope="module")
def maglev():
    return analyze(load_spec(PLANTS / "maglev.yaml"))


def test_maglev_newton_starts_at_the_current_box_centre(maglev):
    """The coil current's box is [0.05, 2] A: Newton starts at 1.025 A, not at 0 A where
    d f_2/d i = 0 (the former start, which failed at the spec's x(0))."""
    ch = maglev.chain
    assert ch.implicit_steps == (2,)
    assert ch.newton_start == (1.025,)
    assert np.all(np.isfinite(maglev.z0))


def test_maglev_newton_converges_inside_the_box_in_law_reference_and_c(maglev):
    """At x(0) the three implementations find the same current, inside the box, from the
    default start; the C state after init holds that start."""
    ch, law = maglev.chain, maglev.law
    pt = initial_point(ch)
    ev = law.evaluate(pt.t, pt.X, pt.theta)
    assert ev["status"] == 0
    a = ev["a"][0]
    assert 0.05 < a < 2.0
    ref = Reference(ch).evaluate(pt.t, pt.X, pt.theta)
    assert ref.status == 0
    assert ref.a[0] == pytest.approx(a, rel=1e-10)
    # the positive root of f_2 = g - kf/m x3^2/x1^2 = w_2, by hand: x3 = x1 sqrt(m (g - w_2)/kf)
    x1 = ch.initial_state[0]
    assert a == pytest.approx(x1 * np.sqrt(0.05 * (9.81 - ref.w[1]) / 7.06e-5), rel=1e-10)
    assert ReferenceController(ch).warm.tolist() == [1.025]
    ctrl = build_temporary(law).Controller()
    assert ctrl.warm.tolist() == [1.025]
    assert ctrl.warm_prev.tolist() == [1.025]
    u = ctrl.step(0.0, ch.initial_state)
    assert ctrl.status == 0 and np.isfinite(u)
    assert ctrl.warm[0] == pytest.approx(a, rel=1e-9)


NO_ROOT = """\
name: noroot
states: [x1, x2]
input: u
dynamics:
  x1: x2^2 + 1
  x2: u
reference: 0.5*sin(t)
initial_state: [0, 1]
box:
  x1: [-1, 1]
  x2: [0.5, 2]
controller:
  transition: 0
"""


def test_newton_failure_names_the_step_the_start_and_why():
    """x1' = x2^2 + 1 >= 1 cannot equal w_1 = 0.5 (y_d'(0) + the fixed-time terms at z_1 = 0):
    the error is at dynamics.x1 (step 1's model), one line, says where Newton started and
    that no x2 of the box solves it, with the range of the residual there."""
    with pytest.raises(SpecError) as err:
        analyze(spec_from_text(NO_ROOT, source="noroot.yaml"))
    text = str(err.value)
    assert "\n" not in text
    assert text.startswith("noroot.yaml:5:7: dynamics.x1: at the spec's start (t = 0, x1 = 0, ")
    assert "Newton for alpha_1 (the x2 with f_1 = w_1 = 0.5) fails: started at x2 = 1.25" in text
    assert "no root in the box x2 in [0.5, 2]: f_1 - w_1 runs from 0.75 to 4.5 there" in text
