"""The settling-time bounds of the fixed-time law (docs/control-law.md section 5)."""

from __future__ import annotations

from fxtgen.laws import FAMILIES
from fxtgen.model.problem import Chain


def settling_bounds(p: float, q: float, kp: float, kq: float, n_steps: int) -> dict[str, float]:
    """T_max of the paper (eq. 63) and of the exact-coupling Lyapunov function (section 5)."""
    paper = 2 ** ((3 - p) / 2) / (kp * (1 - p)) + 2 / (kq * (q - 1))
    exact = 2 ** ((1 - p) / 2) / (kp * (1 - p)) + n_steps ** ((q - 1) / 2) * 2 ** ((1 - q) / 2) / (
        kq * (q - 1)
    )
    return {"paper": paper, "exact": exact}


def chain_bounds(chain: Chain) -> dict[str, float]:
    """The bounds of ``chain`` at its smallest kp_i and kq_i; {} for an asymptotic law family
    (blf)."""
    if not FAMILIES[chain.law].fixed_time:
        return {}
    kp, kq = min(s.kp for s in chain.steps), min(s.kq for s in chain.steps)
    return settling_bounds(chain.p, chain.q, kp, kq, chain.N)
