"""`controller.gains: auto` (docs/spec.md, docs/control-law.md section 6):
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

from fxtgen.model.problem import Budget, Step

#: the sampled loop must stay stable at this multiple of the spec's h
AUTO_TARGET = 2.0
#: under `flow: compensated`, the theta cap of steps i < N at this multiple of AUTO_TARGET x h
#: (measured, h = 20 ms: 1 -> the non-affine benchmark faults at 8.1 s; 1.2, 1.4, 2 -> 0.0083,
#: 0.0059, 0.0088 there and 0.0100, 0.0111, 0.0136 on the paper's example: only 1.2 keeps both
#: within the 1e-2 late error asked of a design at h = 20 ms)
ESTIMATE_CAP = 1.2
#: the adapted theta may raise the law's gain of u in x_1 (the product of the steps' slopes in
#: zeta) at most this many times over its value at theta = 0 at the default 16-bit sensors
#: (the loop-gain budget; :func:`adapt_gain` for declared ones)
ADAPT_GAIN = 10.0
#: the 16-bit chatter target (RMS of u above 2 Hz over the reference's |u|) that the law at
#: theta = 0 is measured against, and the most the room under it may raise ADAPT_GAIN by
#: (:func:`chatter_room`; measured: robot link and non-affine benchmark at 3 x ADAPT_GAIN hold
#: every row they held, true-plant error 0.40 -> 0.22 and 0.65 -> 0.47 of blf's, the robot
#: link's 12-bit row 4.6 x blf's; at 10 x, 10 x blf's; docs/design/loop-gain.md)
CHATTER_TARGET = 0.05
ROOM_MAX = 3.0
#: k_i >= DAMPING x the coupling rate w of its pairs: the rotation -k +- i w of the exact
#: coupling damped to the ratio k / sqrt(k^2 + w^2) = 1/2 (paper example, NN off, 20 ms actuator
#: lag: k = 1 diverges at 1.2 s, k >= w / sqrt(3) = (11.4, 11.4, 6.3) holds, error 0.030)
DAMPING = 1.0 / math.sqrt(3.0)
#: the leakage holds theta_i below half its cap while |zeta_i| is within this fraction of the
#: robust term's width eps_i / ||Psi_i|| (paper example, 20 ms actuator lag: the cap alone lets
#: theta_2 drift to it and the loop diverges at 9.4 s; this leakage, 0.0098 at step 1, holds it)
LEAK_ZONE = 1.0 / 3.0
#: the last step is patched when its fixed-time terms swing u by more than this share of the
#: reference's |u| over one sensor quantum (:func:`patch_last`)
QUANTUM_SWING = 0.01
#: the robust term's slope at the cap is at least this share of the step's slope at rest
#: (docs/control-law.md section 4: sensors coarser than 10 x the default quantum)
ROBUST_FLOOR = 0.05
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


def quantum_swing(step: Step, p: float, q: float, quantum: float) -> float:
    """kb_N (kp S_p + kq S_q)(quantum / kb_N): how far the unpatched fixed-time terms of the
    last step move u between z_N = 0 and one sensor quantum of its state (their slope is
    infinite at z_N = 0, so this swing is the chatter floor of a quantised sensor)."""
    z = quantum / step.kb
    return step.kb * (step.kp * z**p + step.kq * z**q)


def patch_last(
    step: Step, shape: tuple[float, float, float], quantum: float, need: float
) -> tuple[Step, str] | None:
    """Step N patched like steps i < N (S_p, S_q of zeta_N replaced by the odd polynomial at
    the chain's patch width, the width the budget's slopes at rest are sized at) when
    :func:`quantum_swing` is above QUANTUM_SWING x ``need``, the reference's |u| after the
    smooth start; None when it is not, or already patched. Paper example at 16 bit: swing
    0.027 = 3.4 % of 0.81; RMS of u above 2 Hz over |u| late 5.6 % -> 4.5 %, true plant 3.7 %
    -> 0.02 % (the unpatched S_p(zeta_3) kicks u by 0.25 at each zero crossing of zeta_3), 20 ms
    lag 27 % -> 0.2 %; nominal error 5.3e-9 -> 6.3e-7 (robot link, swing 0.47 %: unpatched, its
    nominal 2.4e-7 would be 4.9e-6; docs/design/loop-gain.md). A reference that needs |u| = 0
    (a set point at an equilibrium) is the rule's limit: any swing is more than 1 % of it, so
    step N is patched unless the quantum is 0 (the chatter would be all of u late)."""
    p, q, e = shape
    swing = quantum_swing(step, p, q, quantum)
    if step.patch_eps is not None or not swing > QUANTUM_SWING * need:
        return None
    share = f"{100 * swing / need:.2g} % of" if need > 0 else "more than 1 % of"
    note = (
        f"S_p, S_q of zeta_{step.index} patched at {e:g} (their swing over one sensor quantum "
        f"{quantum:.3g} is {swing:.3g}, {share} the reference's |u| {need:.3g})"
    )
    return replace(step, patch_eps=e), note


def patch_slope(a: float, N: int, e: float) -> float:
    """The slope at 0 of the patch of S_a of width e, e^(a-1) b_0 (docs/control-law.md
    section 2: the odd polynomial sum_m b_m (s/e)^(2m+1) e^a matching s^a and its first N - 1
    derivatives at e)."""
    falling = [
        [math.prod(x - r for r in range(j)) for x in (2 * m + 1 for m in range(N))]
        for j in range(N)
    ]
    rhs = [math.prod(a - r for r in range(j)) for j in range(N)]
    return e ** (a - 1.0) * float(np.linalg.solve(np.array(falling), np.array(rhs))[0])


def slope_at_rest(step: Step, N: int, shape: tuple[float, float, float]) -> float:
    """s0_i: the slope in zeta_i at 0 of step i's fixed-time terms k zeta + kp S_p + kq S_q
    with theta_i = 0, ``shape`` = (p, q, patch width e)."""
    p, q, e = shape
    return step.k + step.kp * patch_slope(p, N, e) + step.kq * patch_slope(q, N, e)


def robust_slope(
    step: Step, N: int, shape: tuple[float, float, float], dead: float, growth: float
) -> tuple[float, str]:
    """G_i, the largest slope theta P / eps the robust term may reach, and what set it: the
    share growth^(1/N) - 1 of the step's own slope at rest (so that the product over the
    chain, the gain of u in x_1, grows at most ``growth`` times with theta: ADAPT_GAIN x the
    budget's fineness, :func:`adapt_gain`), within the room 1 / ``dead`` - rest of the
    loop-delay budget, and at least ROBUST_FLOOR x rest (a growth below 1, sensors coarser
    than 10 x the default's quantum, leaves no share)."""
    rest = slope_at_rest(step, N, shape)
    share, room = (growth ** (1.0 / N) - 1.0) * rest, 1.0 / dead - rest
    if min(share, room) <= ROBUST_FLOOR * rest:
        return ROBUST_FLOOR * rest, f"the {ROBUST_FLOOR:g} floor: A = {growth:.3g} leaves less"
    if share <= room:
        return share, f"A^(1/{N}) - 1 with A = {growth:.3g}"
    return room, "the delay budget less the slope at rest"


def adapt_gain(budget: Budget) -> float:
    """How many times the adapted theta may raise the gain of u in x_1: ADAPT_GAIN at the
    default 16-bit sensors, times the declared sensors' fineness (the chatter a quantum q
    leaves is |du/dx| q / sqrt(12): a sensor 2^8 times finer carries 2^8 times the gain; the
    delay budget 1 / (AUTO_TARGET tau) bounds each step's slope on top), times the budget's
    headroom (:func:`chatter_room`)."""
    return ADAPT_GAIN * budget.fineness * budget.headroom


def chatter_room(chatter: float) -> float:
    """The budget's headroom from ``chatter``, the 16-bit chatter of the law at theta = 0
    predicted along the reference (RMS over |u|): CHATTER_TARGET / chatter within [1,
    ROOM_MAX]. A law already near the target at rest (paper example 4.6 %) keeps ADAPT_GAIN;
    a quiet one (robot link 0.19 %, non-affine benchmark 1.4 %) may let theta raise its gain
    further, which is its accuracy under model error."""
    if not chatter > 0.0:
        return ROOM_MAX
    return min(max(CHATTER_TARGET / chatter, 1.0), ROOM_MAX)


def _leakage_for_the_cap(
    st: Step, P: float, shape: tuple[float, float, float], notes: list[str], bound: float
) -> Step:
    """rho_p,i = rho_q,i at least the sigma-modification that holds theta_i below half its cap
    while |zeta_i| stays within LEAK_ZONE of the robust term's width eps_i / ||Psi_i||: there
    phi_i <= LEAK_ZONE eps_i tanh(LEAK_ZONE) (tanh), and rho (S_p + S_q)(cap / 2) >= that makes
    theta_i' < 0 above cap / 2 (the Rohrs drift of an unmodelled lag stops there)."""
    p, q, _ = shape
    half = 0.5 * bound
    if st.robust == "tanh":
        phi = LEAK_ZONE * st.eps * math.tanh(LEAK_ZONE)
    else:  # young: phi = zeta^2 P / (2 a^2) at zeta = LEAK_ZONE
        phi = LEAK_ZONE**2 * P / (2.0 * st.a**2)
    rho = float(f"{phi / (half**p + half**q) * (1.0 + 1e-5):.6g}")  # rounded up
    if rho <= min(st.rho_p, st.rho_q):
        return st
    notes.append(
        f"rho_{st.index} = {rho:.4g} (leakage that holds theta_{st.index} below half its cap "
        f"while |zeta_{st.index}| < {LEAK_ZONE:g} x the robust term's width)"
    )
    return replace(
        st, rho_p=max(st.rho_p, float(f"{rho:.6g}")), rho_q=max(st.rho_q, float(f"{rho:.6g}"))
    )


def auto_steps(
    steps: tuple[Step, ...],
    h: float,
    budget: Budget,
    shape: tuple[float, float, float],
    estimated: bool = False,
) -> tuple[tuple[Step, ...], list[str]]:
    """`gains: auto`, first part (before the derivation), for the loop-gain budget (dead time
    tau = :meth:`Budget.tau`): the last step's k_N at least K_RATE x h (the spec's kept where
    higher; only the last step: its z_N(0) sets no kb, so `kb: auto` and the coupling rates
    are unchanged); then each theta_i capped at :func:`theta_cap` at AUTO_TARGET x tau (the
    bias theta ||Psi|| the spec's eps would allow at the delay budget; no cap where the spec's
    own theta_max_i is lower) and the tanh width eps_i widened so that the slope at the cap,
    theta_cap P / eps, is :func:`robust_slope` (`young`: the cap itself from it). With
    ``estimated`` (`flow: compensated`) the robust term of a step i < N acts twice, in v_i and
    as the estimate r_i/m_i in the flow: its budget is taken at ESTIMATE_CAP x the target
    (measured: docs/control-law.md section 6, `flow` row). Returns the steps and one line
    per change."""
    out, notes = [], []
    N, tau, growth = len(steps), budget.tau(h), adapt_gain(budget)
    for st in steps:
        if st.index == N and st.mu != 0.0 and K_RATE * h > st.k:
            notes.append(
                f"k_{st.index} = {K_RATE * h:.4g} (at least {K_RATE:g}/s x h: the "
                f"linear gain takes over what the capped theta no longer "
                f"compensates; was {st.k:.4g})"
            )
            st = replace(st, k=float(f"{K_RATE * h:.6g}"))
        dead = AUTO_TARGET * tau * (ESTIMATE_CAP if estimated and st.index < N else 1.0)
        cap = theta_cap(st, dead)
        if cap is not None:
            P, (G, why) = feature_peak(st), robust_slope(st, N, shape, dead, growth)
            rest = slope_at_rest(st, N, shape)
            if st.robust == "young":
                cap = G * 2.0 * st.a**2 / P
            own = st.theta_max is not None and st.theta_max <= cap  # the spec's bound rules
            bound = st.theta_max if own and st.theta_max is not None else cap
            eps = max(st.eps, bound * P / G) if st.robust == "tanh" else st.eps
            notes.append(
                f"theta_{st.index} <= {bound:.4g}{' (theta_max)' if own else ''}, "
                f"eps_{st.index} = {eps:.4g} (robust-term "
                f"gain theta P/eps <= {G:.4g}/s: {G / rest:.3g} x the step's {rest:.4g}/s "
                f"at theta = 0, {why}; at most 1/({dead / tau:g} tau), tau = "
                f"{tau * 1e3:.4g} ms; P <= {P:.4g})"
            )
            st = replace(
                st, theta_cap=None if own else float(f"{cap:.6g}"), eps=float(f"{eps:.6g}")
            )
            st = _leakage_for_the_cap(st, P, shape, notes, bound)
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
        env.update(chain.model_parameters)
        d = 1e-6 * (1.0 + abs(float(X[i + 1])))
        g = (
            eval_float(st.f, {**env, st.next: float(X[i + 1]) + d})
            - eval_float(st.f, {**env, st.next: float(X[i + 1]) - d})
        ) / (2 * d)
        out.append(abs(g) * chain.steps[i + 1].kb / st.kb)
    return out


def auto_k(
    steps: tuple[Step, ...],
    rates: list[float],
    h: float,
    tau: float,
    shape: tuple[float, float, float],
) -> tuple[tuple[Step, ...], list[str]]:
    """`gains: auto`: k_i at least :func:`k_required` at AUTO_TARGET x h for the larger
    coupling rate w of its two pairs (with steps i - 1 and i + 1; ``rates``: w_j of the pair
    j, j + 1, j < N, the largest along the reference), and raised towards DAMPING x w as far as
    the loop-delay budget allows: the sum over the chain of the steps' slopes at rest
    (:func:`slope_at_rest`) at most 1 / (AUTO_TARGET tau) (:func:`damping_share`); the spec's
    k_i kept where larger. The first keeps the forward-Euler map of the rotation inside
    the unit circle (paper example at 20 ms, w = 20.1, 11.5 /s: k = 1 diverges at 0.46 s, this
    bound (10.2, 10.2, 2.8) holds, 1.5 x it diverges at 0.18 s; docs/robustness.md); the
    second damps the rotation -k +- i w itself to the ratio k / sqrt(k^2 + w^2) = 1/2,
    whatever h (docs/control-law.md section 4)."""
    h2, N = AUTO_TARGET * h, len(steps)
    out, notes = list(steps), []
    rest = [slope_at_rest(st, N, shape) for st in steps]
    euler, damped = [], []
    for i, st in enumerate(steps):
        w = max([rates[j] for j in (i - 1, i) if 0 <= j < len(rates)], default=0.0)
        euler.append((w, k_required(w, h2)))
        damped.append(max(DAMPING * w - st.k, 0.0))
    share = damping_share(sum(rest), sum(damped), tau)
    for i, st in enumerate(steps):
        (w, bound), floor = euler[i], st.k + share * damped[i]
        need = max(bound, floor)
        if need > st.k:
            why = (
                f"the forward-Euler bound at {AUTO_TARGET:g} h"
                if bound >= floor
                else f"damping ratio {DAMPING / math.sqrt(1 + DAMPING**2):.2g} of the rotation"
                + (
                    f", {share:.3g} of that raise: the chain's slopes at rest sum to "
                    if share < 1.0
                    else ", within "
                )
                + f"1/({AUTO_TARGET:g} tau)"
            )
            notes.append(
                f"k_{st.index} = {need:.4g} (coupling rotation with a neighbouring "
                f"step, w = {w:.4g} /s along the reference: {why}; was {st.k:.4g})"
            )
            out[i] = replace(st, k=float(f"{need:.6g}"))
    return tuple(out), notes


def damping_share(rest: float, raise_: float, tau: float) -> float:
    """The share of the damping raise of the k_i that the chain's delay budget allows: the sum
    of the steps' slopes at rest, rest + share x raise_, at most 1 / (AUTO_TARGET tau) (that
    sum is about the loop's crossover frequency: paper example 42 /s with the whole raise,
    crossovers 37-48 rad/s of the linearised loop after 10 s of its true plant, 16 /s and
    19-24 rad/s without it; three-mass rig 79 /s, 72-77 rad/s and 64 /s, 57-65 rad/s;
    docs/design/loop-gain.md). 1 without a raise."""
    if raise_ <= 0.0:
        return 1.0
    return min(max((1.0 / (AUTO_TARGET * tau) - rest) / raise_, 0.0), 1.0)
