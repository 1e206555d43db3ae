"""Declared sensor noise (`sensors: {noise: ..}`) -> the noise bands of each step
(docs/control-law.md section 4, "Sensor noise").

sigma_i, the std of the measured x_i, reaches z_i = x_i - alpha_{i-1}(x_1..x_{i-1}, ..) directly
and through alpha_{i-1}:

    s_1 = sigma_1,   s_i = sqrt(sigma_i^2 + sum_{j<i} (G_ij sigma_j)^2),
    G_ij = max |d alpha_{i-1} / d x_j| over the reference manifold,

the manifold being the points where every z_i = 0 (x_1 = y_d(t), x_i = alpha_{i-1}, theta =
theta_ref) at t on a grid over [0, t_final], where the loop spends its time once converged and
where the noise bands act; theta_ref,i = `adaptation.theta_max` of step i where the spec sets
one, else theta0_i. The gains of alpha grow with theta, so under the projection the gradients
at theta_max bound those the loop meets; at theta0 they are the smallest (docs/control-law.md
section 4). The gradient by central differences of the derived law without noise terms (larger
gains than with them). Under `extend` the controller's own u is not measured (sigma = 0).
From s_i:

    dead zone   delta_i = DEAD_BAND s_i         (theta_i adapts only where |z_i| > delta_i)
    patch       eps_i   = max(nonsingular.eps, min(PATCH_MAX, PATCH_BAND s_i / kb_i))
                                                      (S_p, S_q of zeta_i, every step)
    tanh width  eps_i   = max(adaptation.eps, TANH_BAND s_i / kb_i)
    leakage     rho_p,i = max(adaptation.rho_p, RHO_NOISE), rho_q,i the same
                          (the noise keeps phi_i from vanishing: the leakage bounds the drift)

(s_i / kb_i: the std of zeta_i = atanh(z_i / kb_i) near z_i = 0.)
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from fxtgen import progress
from fxtgen.analysis.kb import check_start, initial_errors
from fxtgen.derive.law import Law, derive_parametric
from fxtgen.model.problem import Chain, Spec, Step

#: where the dead zone starts (it is complete at twice that), in standard deviations of z_i
#: (measured, docs/robustness.md "Declared sensor noise": 2.5 against 2 and 3)
DEAD_BAND = 2.5
#: the patch and the tanh width, in standard deviations of zeta_i
PATCH_BAND = 3.0
#: the widest noise patch, in zeta_i: beyond 1 the patch of S_q (q > 1) has the slope
#: eps^(q-1) b_0 at 0, above S_q's own (bands sized at a large theta_max: flexible joint,
#: theta_max 1, noise1e-2: |u| late 190 at 432 Hz with widths up to 7.7e4, 3.8 with the cap)
PATCH_MAX = 1.0
TANH_BAND = 3.0
#: the smallest leakage rho_p, rho_q of a step with noise (measured, docs/robustness.md "Paper
#: example: params-50 and h20": the paper's example at rho 3e-4, noise1e-3: |u| late 476 at
#: rho 3e-4, 140 at 0.003, 69.9 at 0.005; 0.01 costs the 1e-2 there, 0.011)
RHO_NOISE = 0.005
#: time points of the reference manifold on which the gradients are measured
MANIFOLD_POINTS = 41
#: relative step of the central differences
FD_STEP = 1e-6


def step_widths(step: Step, s: float, nonsingular_eps: float | None) -> Step:
    """Step ``step`` with its noise bands for the z_i std ``s`` (module docstring)."""
    if s <= 0.0:
        return replace(step, noise=0.0)
    return replace(
        step,
        noise=s,
        dead_zone=DEAD_BAND * s,
        patch_eps=max(nonsingular_eps or 0.0, min(PATCH_MAX, PATCH_BAND * s / step.kb)),
        eps=max(step.eps, TANH_BAND * s / step.kb),
        rho_p=max(step.rho_p, RHO_NOISE),
        rho_q=max(step.rho_q, RHO_NOISE),
    )


def propagate(sigma: tuple[float, ...], gradients: np.ndarray) -> list[float]:
    """s_1..s_N from the measured stds (one per chain state) and G (N x N, row i-1 holds
    max |d alpha_{i-1} / d x_j|; row 0 unused)."""
    out = []
    for i in range(len(sigma)):
        through = sum((gradients[i, j] * sigma[j]) ** 2 for j in range(i))
        out.append(math.sqrt(sigma[i] ** 2 + through))
    return out


def reference_theta(chain: Chain) -> np.ndarray:
    """theta_ref of the module docstring: theta_max_i where set, else theta0_i."""
    return np.array([st.theta0 if st.theta_max is None else st.theta_max for st in chain.steps])


def manifold_gradients(law) -> np.ndarray:
    """G of the module docstring, measured on the reference manifold of ``law`` (a CasADi
    :class:`fxtgen.derive.law.Law`; points where some alpha fails are skipped)."""
    from fxtgen.reference import Reference

    ch = law.chain
    N = ch.N
    theta = reference_theta(ch)
    filt = np.zeros(2 * (N - 1)) if ch.compensation == "filter" else None
    G = np.zeros((N, N))
    for t, yd in progress.bar(_reference_points(ch, Reference(ch)), "noise bands", unit="point"):
        X = np.zeros(N)
        X[0] = yd[0]
        ok = True
        for i in range(2, N + 1):
            alpha = law.alpha_before(t, X, theta, yd, filt, i)
            if alpha is None:
                ok = False
                break
            X[i - 1] = alpha
        if not ok:
            continue
        for i in range(2, N + 1):
            for j in range(i - 1):
                h = FD_STEP * max(1.0, abs(X[j]))
                up, down = X.copy(), X.copy()
                up[j] += h
                down[j] -= h
                a = law.alpha_before(t, up, theta, yd, filt, i)
                b = law.alpha_before(t, down, theta, yd, filt, i)
                if a is not None and b is not None:
                    G[i - 1, j] = max(G[i - 1, j], abs(a - b) / (2.0 * h))
    return G


def _reference_points(ch: Chain, ref) -> list[tuple[float, np.ndarray | None]]:
    """(t, yd) of the manifold: y_d of the expression (blended from the spec's start) at
    t on [0, t_final]; under `reference: input`, y_d over its box with zero derivatives."""
    ts = np.linspace(0.0, ch.t_final, MANIFOLD_POINTS)
    if ch.reference is not None:
        return [(float(t), ref.yd_derivatives(float(t))) for t in ts]
    lo, hi = ch.box.get("yd", ch.box[ch.plant_states[0]])
    return [
        (0.0, np.concatenate([[v], np.zeros(ch.N)])) for v in np.linspace(lo, hi, MANIFOLD_POINTS)
    ]


def with_noise(chain: Chain, law) -> Chain:
    """``chain`` with the noise bands of its declared noise (unchanged without)."""
    if chain.noise is None:
        return chain
    sigma = tuple(chain.noise) + ((0.0,) if chain.extended else ())
    s = propagate(sigma, manifold_gradients(law))
    return replace(
        chain,
        steps=tuple(
            step_widths(st, si, chain.nonsingular_eps)
            for st, si in zip(chain.steps, s, strict=True)
        ),
    )


def resolve_noise(spec: Spec, chain: Chain, law: Law) -> tuple[Chain, np.ndarray, Law]:
    """The chain with the noise bands of `sensors.noise`, derived again; the start checked
    again (the bands change alpha)."""
    assert spec.sensors.noise is not None  # called for a spec with sensor noise
    chain = with_noise(replace(chain, noise=tuple(spec.sensors.noise)), law)
    law = derive_parametric(chain).bind(chain)
    z0 = initial_errors(law)
    check_start(spec, law, z0)
    return chain, z0, law
