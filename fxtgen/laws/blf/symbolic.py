"""The barrier-Lyapunov step terms, CasADi side (docs/control-law.md, "The `blf` law").

Classical asymptotic log-BLF backstepping (Tee, Ge, Tay, Automatica 2009; full-state form of
Tee & Ge 2011), on the chain of :mod:`fxtgen.derive.law`: with d_i = z_i / (kb_i^2 - z_i^2),

    v_i = -k_i z_i - c_i,   c_1 = 0,   c_i = gbar_{i-1} d_{i-1} (kb_i^2 - z_i^2),

so that V = sum_i 1/2 log(kb_i^2 / (kb_i^2 - z_i^2)) has V' = -sum_i k_i z_i d_i on the nominal
model. No NN, no adaptation: theta_i' = 0 (theta stays in the shared layout, unused).
"""

from __future__ import annotations

from fxtgen.derive import jets as J
from fxtgen.derive.jets import Series
from fxtgen.derive.law import StepInput, StepTerms
from fxtgen.model.problem import Chain


class Terms:
    """v_i and the reported zeta_i = atanh(z_i/kb_i) of step i; one instance per derivation."""

    def __init__(self, chain: Chain, ts: Series) -> None:
        self.chain = chain

    def step(self, inp: StepInput) -> StepTerms:
        st, z = inp.step, inp.z
        gap = st.kb**2 - z * z  # kb_i^2 - z_i^2
        v = -st.k * z
        if inp.prev is not None:
            assert inp.gbar is not None  # i > 1
            v = v - inp.gbar() * inp.prev * gap  # c_i = gbar_{i-1} d_{i-1} (kb_i^2 - z_i^2)
        inp.theta.rhs = J.constant(0.0)
        return StepTerms(v, J.atanh(z * (1.0 / st.kb)), z / gap)
