"""The smooth start's duration T (docs/control-law.md section 2; docs/spec.md, `transition`):
the spec's, or under `transition: auto` the shortest of a ladder whose predicted input need
fits under the actuator limit."""

from __future__ import annotations

from dataclasses import replace

from fxtgen.analysis.path import input_limit, steady_state_need, with_spec_start
from fxtgen.derive.law import ParametricLaw, derive_parametric
from fxtgen.model.problem import Chain, Spec

#: `transition: auto`: the durations tried, shortest first (2 s: the measured default of
#: docs/control-law.md section 6), for runs up to LADDER_HORIZON; a longer simulation.t_final
#: (a slower plant) stretches them in proportion (docs/spec.md, "Units and scaling"); and the
#: share of the actuator limit the predicted need may take
TRANSITION_LADDER = (2.0, 3.0, 4.0, 6.0, 8.0)
LADDER_HORIZON = 20.0
NEED_SHARE = 0.5
#: samples per second of the predicted need over [0, T + 1 s] (the blend varies on ~T/10)
NEED_RATE = 50


def spec_transition(spec: Spec) -> tuple[float, str]:
    """(T, transition_match) of the spec: the chain tracks y_d + (1 - R((t - t0)/T)) P(t - t0),
    P the Taylor polynomial of x_1 - y_d at t0 captured by the controller's first step, so
    z_i(t0) = 0 from any start. Off (T = 0) for `reference: input`; `auto` starts from the
    shortest duration of :func:`transition_ladder`."""
    ctl = spec.controller
    if spec.reference is None:
        return 0.0, "derivatives"
    first = transition_ladder(float(spec.simulation.t_final))[0]
    duration = first if ctl.transition == "auto" else float(ctl.transition)
    return duration, str(ctl.transition_match)


def transition_ladder(t_final: float) -> tuple[float, ...]:
    """The durations `transition: auto` tries: :data:`TRANSITION_LADDER`, stretched by
    t_final / LADDER_HORIZON where the run is longer (a 200 s run: 20 .. 80 s)."""
    stretch = max(1.0, t_final / LADDER_HORIZON)
    return tuple(stretch * T for T in TRANSITION_LADDER)


def auto_transition(parametric: ParametricLaw, chain: Chain) -> tuple[Chain, str, ParametricLaw]:
    """`transition: auto`: the shortest T of :data:`TRANSITION_LADDER` whose predicted peak need
    (:func:`steady_state_need` along the blend from the spec's x(0), over [0, T + 1 s]) is at most
    NEED_SHARE x the input limit; without a limit the first T; when none fits, the T of the
    smallest need. One derivation per T beyond the first (the chain's own)."""
    limit = input_limit(chain)
    if limit is None or chain.compensation != "model":
        why = (
            f"transition: auto = {chain.transition:g} s (no actuator.max or box of "
            f"{chain.input} to fit the start under)"
            if limit is None
            else ""
        )
        return chain, why, parametric
    needs, laws = _ladder_needs(parametric, chain, limit)
    finite = {T: v for T, v in needs.items() if v is not None}
    if not finite:
        return (
            chain,
            f"transition: auto: the predicted need is not defined at any T of "
            f"{', '.join(f'{T:g}' for T in needs)} s (the reference path fails: check's "
            f"warning says where); T = {chain.transition:g} s kept",
            parametric,
        )
    fits = [T for T, v in finite.items() if v <= NEED_SHARE * limit]
    best = (
        fits[0] if fits else min(finite, key=lambda T: (finite[T] > 1.01 * min(finite.values()), T))
    )
    tried = ", ".join(f"T = {T:g} s: {v:.3g}" for T, v in finite.items())
    verdict = "fits" if fits else "none fits; the smallest need"
    return (
        with_spec_start(replace(chain, transition=best)),
        f"transition: auto = {best:g} s (predicted peak need |u| {tried}; limit "
        f"{limit:g}, share {NEED_SHARE:g}: {verdict})",
        laws[best],
    )


def _ladder_needs(
    parametric: ParametricLaw, chain: Chain, limit: float
) -> tuple[dict[float, float | None], dict[float, ParametricLaw]]:
    """The predicted peak need of each T of the ladder up to the first that fits, and the law
    derived for each (T is a constant of the kernels)."""
    needs: dict[float, float | None] = {}
    laws = {chain.transition: parametric}
    for T in transition_ladder(chain.t_final):
        trial = with_spec_start(replace(chain, transition=T))
        end = min(chain.t_final, T + 1.0)
        if T not in laws:
            laws[T] = derive_parametric(trial)
        need = steady_state_need(laws[T].evaluator(trial), int(NEED_RATE * end) + 1, end)
        needs[T] = need
        if need is not None and need <= NEED_SHARE * limit:
            break
    return needs, laws
