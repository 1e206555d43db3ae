"""The barrier-Lyapunov step terms, numpy reference side (docs/control-law.md, "The `blf`
law"), written against the docs independently of :mod:`fxtgen.laws.blf.symbolic`:

    d_i = z_i / (kb_i^2 - z_i^2),  c_1 = 0,  c_i = gbar_{i-1} d_{i-1} (kb_i^2 - z_i^2),
    w_i = alpha_{i-1}' + v_i,  v_i = -k_i z_i - c_i,   theta_i' = 0.
"""

from __future__ import annotations

from fxtgen.model.problem import Chain
from fxtgen.numeric.series import Series, atanh, plain
from fxtgen.reference.step import StepInput, StepTerms


class Terms:
    """v_i, zeta_i = atanh(z_i/kb_i) (reported only) and d_i of step i; one per chain."""

    def __init__(self, chain: Chain) -> None:
        self.chain = chain

    def sample(self, t: float):
        """The step hook at time t (nothing in it depends on t itself)."""
        return self.step

    @staticmethod
    def step(inp: StepInput) -> StepTerms:
        st, z = inp.step, inp.z
        kb2_minus_z2 = st.kb * st.kb - z * z
        d = z / kb2_minus_z2
        if inp.prev is None:
            c = Series.constant(0.0, len(z))
        else:
            assert inp.gbar is not None  # i > 1
            c = inp.gbar() * inp.prev * kb2_minus_z2
        v = -st.k * z - c
        return StepTerms(v, atanh(z / st.kb), 0.0, 0.0, plain(c.co[0]), plain(v.co[0]), d)
