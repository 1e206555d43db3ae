"""||Psi_i|| = sqrt(P_i) where the RBF energy P_i underflows to exactly 0 (a width far too
narrow for its node spacing): the law stays finite, and the C equals the numpy reference."""

from __future__ import annotations

import numpy as np
import pytest
from specs import analyze_text

from fxtgen.laws.fxt import reference as fxt
from fxtgen.model.status import STATUS_NONFINITE, STATUS_OK
from fxtgen.numeric.series import Series, sqrt

# a thermal chain (x2 box [-5, 155]: the default 5 nodes are 40 apart for a width of 1): along
# its reference at t = 0.9 s every Gaussian of step 2 is exp(-956) = 0 in double
NARROW = """\
name: narrow
states: [x1, x2, x3]
input: u
parameters: {C1: 20, C2: 5, h1: 20, h0: 5, h2: 2, Pmax: 1000, tau: 0.5}
dynamics:
  x1: (h1*(x2 - x1) - h0*x1)/C1
  x2: (Pmax*(1 - exp(-3*x3)) - h1*(x2 - x1) - h2*x2)/C2
  x3: (u - x3)/tau
reference: 20 + 3*sin(0.5*t)
initial_state: [0, 0, 0]
box: {x1: [-5, 45], x2: [-5, 155], x3: [-0.1, 1], u: [-0.5, 1.5]}
actuator: {max: 1.5}
controller: {sample_time: 0.01, input: invert}
simulation: {t_final: 30}
"""


def test_rbf_norm_is_sqrt_where_the_energy_is_not_zero_and_zero_where_it_is():
    P = Series._of([np.array([0.0, 4.0, 1e-300]), np.array([0.0, 2.0, 3e-301]), np.zeros(3)])
    got = fxt.rbf_norm(P)
    root = sqrt(Series._of([np.array([4.0]), np.array([2.0]), np.zeros(1)]))
    assert [float(c[0]) for c in got.co] == [0.0, 0.0, 0.0]
    assert [float(c[1]) for c in got.co] == [float(c[0]) for c in root.co]  # 2, 0.5, -1/16
    assert float(got.co[0][2]) == pytest.approx(1e-150, rel=1e-12)  # tiny but not 0: sqrt
    assert fxt.rbf_norm(Series._of([0.0, 0.0, 0.0])).co == [0.0, 0.0, 0.0]  # one sample
    assert fxt.rbf_norm(Series._of([4.0, 2.0])).co == [2.0, 0.5]
    assert np.isnan(fxt.rbf_norm(Series._of([np.array(np.nan), np.array(0.0)])).co[1])


@pytest.fixture(scope="module")
def narrow():
    from fxtgen.codegen.loader import build_temporary
    from fxtgen.reference import Reference

    an = analyze_text(NARROW, "narrow.yaml")
    law, ch = an.law, an.chain
    ref = Reference(ch)
    t, theta = 0.9, np.zeros(ch.N)
    X = np.zeros(ch.N)
    X[0] = ref.yd_derivatives(t)[0]
    for i in range(2, ch.N + 1):  # along the reference: every z_i = 0
        X[i - 1] = law.alpha_before(t, X, theta, None, None, i, warm=np.array(ch.newton_start))
    return law, ref, build_temporary(law), t, X


@pytest.mark.parametrize("theta", [0.0, 0.3])
def test_the_law_is_finite_where_the_energy_underflows_and_c_equals_the_reference(
    narrow, theta, monkeypatch
):
    law, ref, binding, t, X = narrow
    th = np.full(law.chain.N, theta)
    c = binding.Controller().evaluate(law.state_vector(t, X, th))
    r = ref.evaluate(t, X, th)
    assert c["status"] == r.status == STATUS_OK
    assert np.isfinite(c["control"]) and np.isfinite(r.control)
    assert abs(c["control"] - r.control) <= 1e-12 * max(1.0, abs(r.control))
    assert np.allclose(c["theta_dot"], r.theta_dot, rtol=1e-12, atol=1e-12)
    # the case is real: the plain sqrt of the same energy is NaN there
    monkeypatch.setattr(fxt, "rbf_norm", sqrt)
    bare = type(ref)(law.chain).evaluate(t, X, th)
    assert bare.status == STATUS_NONFINITE and np.isnan(bare.control)
