"""`gains: auto` for a spec (docs/spec.md, `gains`; docs/control-law.md sections 4 and 6): the
loop-gain budget of the declared loop, the caps, widths and leakage it sets
(fxtgen.laws.fxt.gains.auto_steps), the k_i the coupling rates along the reference raise
(fxtgen.laws.fxt.gains.auto_k), and kb chosen again with them."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from fxtgen.analysis.kb import KbRule, resolve_kb
from fxtgen.analysis.path import steady_state_path
from fxtgen.derive.law import Law, ParametricLaw
from fxtgen.laws import FAMILIES
from fxtgen.laws.fxt.gains import (
    CHATTER_TARGET,
    auto_k,
    auto_steps,
    chatter_room,
    coupling_rates,
    patch_last,
)
from fxtgen.model.problem import Budget, Chain, Spec, Step

#: `gains: auto`: the reference path's points for the coupling rates, and the one-point
#: test's margin (docs/spec.md)
PATH_POINTS = 41
AUTO_GATE = 4.0
#: the default loop-gain budget's sensor resolution: the box of each state at this many bits
DEFAULT_BITS = 16
#: the patch width that sizes the fixed-time terms' slope at rest under `nonsingular: none`
PATCH_DEFAULT = 0.05
#: the reference path's points at which the law's chatter at rest is predicted
ROOM_POINTS = 11


def auto_shape(p, q, eps) -> tuple[float, float, float]:
    """(p, q, patch width) that size the fixed-time terms' slope at rest (gains: auto)."""
    return (float(p), float(q), float(eps or PATCH_DEFAULT))


def default_quantum(spec: Spec) -> tuple[float, ...]:
    """The default budget's sensor quantum: each state's box over 2^DEFAULT_BITS."""
    return tuple((hi - lo) / 2.0**DEFAULT_BITS for lo, hi in (spec.box[x] for x in spec.states))


def loop_budget(spec: Spec, h: float) -> Budget:
    """The loop-gain budget (docs/spec.md, `actuator`, `sensors`): the dead time
    actuator.delay + sensors.delay (one sample h when neither is given), the lag actuator.lag
    (h when not given), the resolution sensors.resolution (each state's box over
    2^DEFAULT_BITS when not given) and how much finer than that default it is."""
    act, sen = spec.actuator, spec.sensors
    delays = [v for v in (act.delay, sen.delay) if v is not None]
    width = default_quantum(spec)
    given = (
        ("actuator.delay", act.delay),
        ("sensors.delay", sen.delay),
        ("actuator.lag", act.lag),
        ("sensors.resolution", sen.resolution),
    )
    resolution = width if sen.resolution is None else tuple(float(q) for q in sen.resolution)
    return Budget(
        delay=float(sum(delays)) if delays else h,
        lag=h if act.lag is None else float(act.lag),
        resolution=resolution,
        declared=tuple(k for k, v in given if v is not None),
        fineness=min(w / q for w, q in zip(width, resolution, strict=True)),
    )


@dataclass(frozen=True)
class GainDesign:
    """What `gains: auto` designs the steps for: the spec's steps (their eps, rho and theta
    cap, before any budget), the sample time, the loop-gain budget, the shape of the
    fixed-time terms and whether alpha' follows the compensated flow; ``active``: `gains:
    auto` under an adaptive law family (else the spec's gains stand)."""

    spec_steps: tuple[Step, ...]
    h: float
    budget: Budget
    shape: tuple[float, float, float]
    compensated: bool
    active: bool

    @classmethod
    def of(cls, spec: Spec, steps: tuple[Step, ...], flow: str) -> GainDesign:
        ctl = spec.controller
        h = float(ctl.sample_time)
        return cls(
            spec_steps=steps,
            h=h,
            budget=loop_budget(spec, h),
            shape=auto_shape(ctl.p, ctl.q, ctl.nonsingular_eps),
            compensated=flow == "compensated",
            active=ctl.gains == "auto" and FAMILIES[ctl.law].adaptive,
        )

    def initial(self) -> tuple[tuple[Step, ...], list[str]]:
        """The budget's steps from the spec's (auto_steps), or the spec's when not active."""
        if not self.active:
            return self.spec_steps, []
        return auto_steps(self.spec_steps, self.h, self.budget, self.shape, self.compensated)

    def retune(self, current: tuple[Step, ...], ks) -> tuple[tuple[Step, ...], list[str]]:
        """auto_steps again for the raised k_i ``ks`` of ``current`` (its kb kept), from the
        spec's eps, rho and theta cap."""
        base = tuple(
            replace(s, k=k, eps=o.eps, rho_p=o.rho_p, rho_q=o.rho_q, theta_cap=o.theta_cap)
            for s, o, k in zip(current, self.spec_steps, ks, strict=True)
        )
        return auto_steps(base, self.h, self.budget, self.shape, self.compensated)


def coupling_k(law: Law) -> tuple[tuple[float, ...], list[str]] | None:
    """`gains: auto`, the coupling part (fxtgen.laws.fxt.gains.auto_k): k_i for the coupling
    rates along the reference (None: no k_i changes). A one-point test at t = 0 with
    AUTO_GATE times the sample time and the rates spares the path where no k_i is near a
    bound."""
    chain = law.chain
    h = chain.sample_time
    first = steady_state_path(law, [0.0])
    if first is None:
        return None
    rates = [AUTO_GATE * w for w in coupling_rates(chain, first[0][0])]
    assert chain.budget is not None  # the chain of a spec: analyze sets its budget
    tau, shape = chain.budget.tau(h), auto_shape(chain.p, chain.q, chain.nonsingular_eps)
    _, notes = auto_k(chain.steps, rates, AUTO_GATE * h, tau, shape)
    if not notes:
        return None
    path = steady_state_path(law, np.linspace(0.0, chain.t_final, PATH_POINTS))
    if path is None:  # no reference path to take the coupling rates along
        return None
    rates = np.max([coupling_rates(chain, X) for X, _ in path], axis=0).tolist()
    steps, notes = auto_k(chain.steps, rates, h, tau, shape)
    return (tuple(s.k for s in steps), notes) if notes else None


def _settled_path(law: Law, count: int) -> tuple[np.ndarray, list, float] | None:
    """(times, :func:`steady_state_path` at them, the largest |control| there) at ``count``
    points from the end of the smooth start (at most t_final / 2) to t_final; None without a
    path."""
    ch = law.chain
    times = np.linspace(min(ch.transition, ch.t_final / 2), ch.t_final, count)
    path = steady_state_path(law, times)
    if path is None:
        return None
    return times, path, max(abs(control) for _, control in path)


def last_patch(law: Law, design: GainDesign) -> tuple[Step, str] | None:
    """fxtgen.laws.fxt.gains.patch_last for the chain of ``law``: the sensor quantum of x_N from
    the budget, |u| the largest along the reference path after the smooth start (it does not
    depend on the gains: every z_i = 0 there). None under `extend` (z_N's state is the
    controller's own u, not measured) or without a path."""
    ch = law.chain
    settled = None if ch.extended else _settled_path(law, PATH_POINTS)
    if settled is None:
        return None
    need = settled[2]
    return patch_last(ch.steps[-1], design.shape, design.budget.resolution[ch.N - 1], need)


def rest_chatter(law: Law, quantum: tuple[float, ...]) -> float | None:
    """The chatter a sensor ``quantum`` on each measured state leaves in the control of ``law``
    at theta = 0, predicted as sqrt(sum_j (du/dx_j q_j)^2 / 12) over the reference's |u| (the
    largest over ROOM_POINTS of the reference path after the smooth start; du/dx_j the
    difference of the control over +-q_j, what a quantised sensor sees; paper example 4.6 %
    predicted, 4.5 % measured at 16 bit). None without a path."""
    ch = law.chain
    settled = _settled_path(law, ROOM_POINTS)
    if settled is None:
        return None
    times, path, need = settled
    theta, worst = np.zeros(ch.N), 0.0
    for t, (X, _) in zip(times, path, strict=True):
        swing = []
        for j, q in enumerate(quantum):
            dx = np.zeros(ch.N)
            dx[j] = q
            up, down = (law.evaluate(float(t), X + s * dx, theta) for s in (1.0, -1.0))
            if not (up["complete"] and down["complete"]):
                return None
            swing.append(0.5 * float(np.ravel(up["control"])[0] - np.ravel(down["control"])[0]))
        worst = max(worst, float(np.sqrt(np.sum(np.square(swing)) / 12.0)))
    return worst / need if need > 0.0 else float("inf")


def resolve_gains(
    spec: Spec,
    unresolved: Chain,
    rule: KbRule,
    design: GainDesign,
    parametric: ParametricLaw | None = None,
) -> tuple[Chain, np.ndarray, ParametricLaw]:
    """`kb: auto` (:func:`fxtgen.analysis.kb.resolve_kb`) and, under `gains: auto`, kb chosen
    again with the last step patched where a sensor quantum needs it (:func:`last_patch`) and
    the k_i the coupling rates raise (:func:`coupling_k`; the budget's caps, widths and leakage
    redone for those k_i, :meth:`GainDesign.retune`). One derivation for all (or
    ``parametric``'s): k_i, eps_i, rho_i and the last step's patch are parameters of it, like
    kb_i."""
    chain, z0, parametric = resolve_kb(spec, unresolved, rule, parametric)
    if not design.active:
        return chain, z0, parametric
    law = parametric.evaluator(chain)
    patched, raised = last_patch(law, design), coupling_k(law)
    steps, notes = unresolved.steps, list(unresolved.gains_auto)
    if patched is not None:  # on the unresolved step: its kb is chosen again
        steps = steps[:-1] + (replace(steps[-1], patch_eps=patched[0].patch_eps),)
        notes.append(patched[1])
    ks, raise_notes = raised if raised is not None else (tuple(s.k for s in steps), [])
    rest = tuple(
        replace(c, k=k, patch_eps=s.patch_eps)
        for c, s, k in zip(chain.steps, steps, ks, strict=True)
    )
    chatter = rest_chatter(parametric.evaluator(replace(chain, steps=rest)), default_quantum(spec))
    room = 1.0 if chatter is None else chatter_room(chatter)
    if patched is None and raised is None and room == 1.0:
        return chain, z0, parametric
    budget = replace(design.budget, headroom=room)
    if raised is not None or room != 1.0:
        steps, tuned = replace(design, budget=budget).retune(steps, ks)
        notes = tuned + notes[len(unresolved.gains_auto) :] + raise_notes
    if room != 1.0 and chatter is not None:
        notes.append(
            f"growth A x {room:.3g} (the law at theta = 0 leaves {100 * chatter:.2g} % of the "
            f"reference's |u| as chatter at 16-bit sensors, the target {100 * CHATTER_TARGET:g} %)"
        )
    retuned = replace(unresolved, steps=steps, gains_auto=tuple(notes), budget=budget)
    return resolve_kb(spec, retuned, rule, parametric)
