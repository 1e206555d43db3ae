"""`controller.gains: auto` (docs/spec.md, docs/control-law.md section 6; issue 9 item 6):
closed-form sample-time limits that every build applies to the fixed-time law's gains, so that
the sampled loop stays stable at AUTO_TARGET x the spec's sample time h.

Two loop gains of the sampled law grow beyond what a sample time h can carry (measured on the
examples, docs/robustness.md, "Sample-time-aware gains"):

- the robust NN term's slope at zeta_i = 0, theta_i P_i / eps_i: theta_i grows under model
  error (its leakage equilibrium is far above what h allows), and once h theta_i P_i / eps_i
  is of order one the step's zeta_i oscillates at the Nyquist rate and the loop diverges. A
  smaller mu only postpones this (paper example at 20 ms, mu = 1: diverged at 32.8 s).
  :func:`theta_cap` bounds theta_i (clipped after each update: one comparison per step in
  the C, where the smooth projection of `adaptation.theta_max` costs 20 % more instructions
  per step of the paper example, differentiated through alpha') so that this slope is at most
  1 / (AUTO_TARGET h);
- the skew coupling of neighbouring steps, zeta_i' = -k_i zeta_i + w_i zeta_(i+1),
  zeta_(i+1)' = -w_i zeta_i - ..., w_i = g_i kb_(i+1) / kb_i at z = 0 (the exact coupling
  cancels the cross terms of V, it does not remove the rotation): sampled at h, -k +- i w
  maps to 1 - h k +- i h w, inside the unit circle only while h (k^2 + w^2) < 2 k, so k_i
  must grow with h w_i^2 (:func:`k_floor`).
Pure Python (numpy): no CasADi.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from fxtgen.model.problem import Step

#: the sampled loop must stay stable at this multiple of the spec's h (issue 9 item 6)
AUTO_TARGET = 2.0
#: under `flow: compensated`, the theta cap of steps i < N at this multiple of AUTO_TARGET x h
#: (measured, h = 20 ms: 1 -> the non-affine benchmark faults at 8.1 s; 1.2, 1.4, 2 -> 0.0083,
#: 0.0059, 0.0088 there and 0.0100, 0.0111, 0.0136 on the paper's example: only 1.2 keeps both
#: within issue 9's 1e-2)
ESTIMATE_CAP = 1.2
#: points per feature at which the 1-D RBF sums are maximised
PEAK_POINTS = 401
#: k_i is at least this many per second times h (measured, docs/control-law.md section 6)
K_RATE = 500.0


def feature_peak(step: Step) -> float:
    """max over the feature box of P_i = ||Psi_i||^2 (docs/control-law.md section 2): the
    product over features of the peak of each 1-D sum on a tensor grid; for listed centres
    the largest sum at a centre (the sum is largest near the densest centre)."""
    b2 = step.width**2
    if step.grid is not None:
        peak = 1.0
        for nodes in step.grid:
            g = np.asarray(nodes, dtype=float)
            z = np.linspace(g.min(), g.max(), PEAK_POINTS)[:, None]
            peak *= float(np.max(np.exp(-2.0 * (z - g) ** 2 / b2).sum(axis=1)))
        return peak
    c = np.asarray(step.centres, dtype=float)
    d2 = ((c[:, None, :] - c[None, :, :]) ** 2).sum(axis=2)
    return float(np.max(np.exp(-2.0 * d2 / b2).sum(axis=1)))


def theta_cap(step: Step, h: float) -> float | None:
    """The largest theta_i for which the robust term's gain at zeta_i = 0 is at most 1 / h.

    The robust term's slope in zeta_i at 0 is theta P / eps (tanh) or theta P / (2 a^2)
    (young); it is a loop gain of the sampled step like k_i, and it grows with theta. None
    for `sign` (infinite slope whatever theta) and for a step without adaptation."""
    if step.mu == 0.0 or step.robust == "sign":
        return None
    width = step.eps if step.robust == "tanh" else 2.0 * step.a**2
    return width / (feature_peak(step) * h)


def auto_steps(
    steps: tuple[Step, ...], h: float, estimated: bool = False
) -> tuple[tuple[Step, ...], list[str]]:
    """`gains: auto`, first part (before the derivation): each theta_i capped at
    :func:`theta_cap` at AUTO_TARGET x h (no cap where the spec's own theta_max_i is lower),
    and the last step's k_N at least K_RATE x h (the spec's kept where higher; only the last
    step: its z_N(0) sets no kb, so `kb: auto` and the coupling rates are unchanged). With
    ``estimated`` (`flow: compensated`) the robust term of a step i < N acts twice, in v_i and
    as the estimate r_i/m_i in the flow: its cap is taken at ESTIMATE_CAP x the target
    (measured: docs/control-law.md section 6, `flow` row). Returns the steps and one line
    per change."""
    out, notes = [], []
    for st in steps:
        target = AUTO_TARGET * (ESTIMATE_CAP if estimated and st.index < len(steps) else 1.0)
        cap = theta_cap(st, target * h)
        if cap is not None and (st.theta_max is None or cap < st.theta_max):
            notes.append(
                f"theta_{st.index} <= {cap:.4g} (robust-term gain theta P/eps "
                f"<= 1/({target:g} h), P <= {feature_peak(st):.4g})"
            )
            st = replace(st, theta_cap=float(f"{cap:.6g}"))
        if st.index == len(steps) and st.mu != 0.0 and K_RATE * h > st.k:
            notes.append(
                f"k_{st.index} = {K_RATE * h:.4g} (at least {K_RATE:g}/s x h: the "
                f"linear gain takes over what the capped theta no longer "
                f"compensates; was {st.k:.4g})"
            )
            st = replace(st, k=float(f"{K_RATE * h:.6g}"))
        out.append(st)
    return tuple(out), notes


def caps(steps) -> np.ndarray:
    """theta_cap_i per step (+inf where there is none)."""
    return np.array([np.inf if s.theta_cap is None else s.theta_cap for s in steps])


def capped_update(steps, theta: np.ndarray, step: np.ndarray) -> np.ndarray:
    """theta + step, then clipped to the caps of `gains: auto` (the discrete update of
    docs/control-law.md section 4; the C does the same)."""
    return np.minimum(theta + step, np.maximum(caps(steps), theta))


def capped_rate(steps, theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
    """theta' with the increasing updates at or above the cap set to 0 (continuous time)."""
    return np.where((theta >= caps(steps)) & (theta_dot > 0.0), 0.0, theta_dot)


def k_required(w: float, h: float) -> float:
    """The smallest common k of two steps rotating at rate w (zeta' = [[-k, w], [-w, -k]]
    zeta) whose forward-Euler map at h is inside the unit circle: h (k^2 + w^2) < 2 k, i.e.
    k > 1/h - sqrt(1/h^2 - w^2); 1/h (the best there is) when w >= 1/h."""
    if w * h >= 1.0:
        return 1.0 / h
    return 1.0 / h - math.sqrt(1.0 / h**2 - w**2)


def coupling_rates(chain, X) -> list[float]:
    """w_i = g_i kb_(i+1) / kb_i (i < N) at the chain state X with every z_i = 0 (so
    m_i = 1 / kb_i, T(0) = 1): g_i = d f_i / d x_(i+1) by a central difference."""
    from fxtgen.numeric.expressions import eval_float

    out = []
    for i, st in enumerate(chain.steps[:-1]):
        env = {chain.chain_states[j]: float(X[j]) for j in range(i + 1)}
        d = 1e-6 * (1.0 + abs(float(X[i + 1])))
        g = (
            eval_float(st.f, {**env, st.next: float(X[i + 1]) + d})
            - eval_float(st.f, {**env, st.next: float(X[i + 1]) - d})
        ) / (2 * d)
        out.append(abs(g) * chain.steps[i + 1].kb / st.kb)
    return out


def auto_k(
    steps: tuple[Step, ...], rates: list[float], h: float
) -> tuple[tuple[Step, ...], list[str]]:
    """`gains: auto`: k_i at least :func:`k_required` at AUTO_TARGET x h for the
    larger coupling rate of its two pairs (with steps i - 1 and i + 1; ``rates``: w_j of the
    pair j, j + 1, j < N, the largest along the reference); the spec's k_i kept where larger.
    Measured on the paper example at 20 ms (w = 20.1, 11.5 /s): k = 1 diverges at 0.46 s, this
    bound (10.2, 10.2, 2.8) holds, 1.5 x it diverges at 0.18 s (docs/robustness.md)."""
    h2 = AUTO_TARGET * h
    out, notes = list(steps), []
    for i, st in enumerate(steps):
        w = max([rates[j] for j in (i - 1, i) if 0 <= j < len(rates)], default=0.0)
        need = k_required(w, h2)
        if need > st.k:
            notes.append(
                f"k_{st.index} = {need:.4g} (coupling rotation with a neighbouring "
                f"step, w = {w:.4g} /s along the reference: the forward-Euler bound "
                f"at {AUTO_TARGET:g} h; was {st.k:.4g})"
            )
            out[i] = replace(st, k=float(f"{need:.6g}"))
    return tuple(out), notes
