"""Plant analysis: from a :class:`Spec` to a resolved :class:`Chain` (contract section 1).

The stages, each a module of :mod:`fxtgen.analysis`: the structure (A1, with where the model
is defined, A0), controllability on the box (A2), the steps from the settings (smoothness,
A3), `gains: auto` and the loop-gain budget, kb and the feasibility of the initial state
(|z_i(0)| < kb_i, with ``kb: auto``), `constraints:`, the smooth start's duration, the noise
bands, and both settling-time bounds (section 5).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fxtgen.analysis import constraints, controllability, definedness
from fxtgen.analysis.bounds import chain_bounds
from fxtgen.analysis.gains import GainDesign, resolve_gains
from fxtgen.analysis.kb import KbRule
from fxtgen.analysis.noise import resolve_noise
from fxtgen.analysis.path import steady_state_path, with_spec_start
from fxtgen.analysis.scaling import (
    budget_warnings,
    kb_warnings,
    narrow_warnings,
    width_warnings,
)
from fxtgen.analysis.steps import smoothness_warnings, spec_steps
from fxtgen.analysis.structure import Structure, inline_parameters, structure
from fxtgen.analysis.transition import auto_transition, spec_transition
from fxtgen.analysis.tunables import check_defaults, law_reference, spec_tunables
from fxtgen.derive.law import Law, ParametricLaw
from fxtgen.errors import SpecError
from fxtgen.laws import FAMILIES
from fxtgen.model.problem import Chain, Spec, Step
from fxtgen.model.scale import DEFAULT_INPUT_RANGE

#: points of the reference path over [0, t_final] that `constraints:` intervals are sized on
CONSTRAINT_POINTS = 401


@dataclass
class Analysis:
    """What `fxtgen check` reports."""

    chain: Chain
    slopes: list[tuple[float, float]]  # (min, max) of g_i over the sampled box
    z0: np.ndarray  # z_i(0) at the initial state
    bounds: dict[str, float]  # settling-time bounds (section 5); {} for an
    #                                           asymptotic law family (blf)
    law: Law  # the derived kernels of ``chain``
    warnings: list[str] = field(default_factory=list)
    transition: str = ""  # how `transition: auto` chose T ("": not auto)
    constraints: list[str] = field(default_factory=list)  # what `constraints:` became, why
    k_floors: list[str] = field(default_factory=list)  # the k_i that k_rate raised, why


def analyze(spec: Spec) -> Analysis:
    """Resolve ``spec`` into a chain, checking everything the contract asks for."""
    ctl = spec.controller
    st = structure(spec)
    slopes = controllability.slopes(spec, st)
    steps, floors = spec_steps(spec, st)
    warnings = list(st.warnings) + smoothness_warnings(spec, st)
    flow = ctl.flow if ctl.compensation == "model" and FAMILIES[ctl.law].adaptive else "nominal"
    design = GainDesign.of(spec, steps, flow)
    tuned, notes = design.initial()
    chain = _chain(spec, st, tuned, flow, design, notes)
    times = np.linspace(0.0, chain.t_final, CONSTRAINT_POINTS)
    chain, z0, parametric = _resolve_constrained(spec, chain, KbRule.of(spec), design, times)
    choice = ""
    if ctl.transition == "auto" and chain.transition > 0.0:
        chain, choice, parametric = auto_transition(parametric, chain)
    check_defaults(spec, chain)
    law = parametric.bind(chain)
    if spec.sensors.noise and FAMILIES[chain.law].adaptive:
        chain, z0, law = resolve_noise(spec, chain, law)
    warnings += kb_warnings(spec, chain, st.operating) + width_warnings(spec, chain)
    if FAMILIES[chain.law].adaptive:
        warnings += narrow_warnings(spec, chain) + budget_warnings(spec, chain.sample_time)
    explained: list[str] = []
    if spec.constraints:
        path = steady_state_path(law, times) or []
        explained, more = constraints.explain(spec, chain, times, path)
        warnings += more
    explained += constraints.default_band(spec, chain, times)
    return Analysis(
        chain, slopes, z0, chain_bounds(chain), law, warnings, choice, explained, floors
    )


def _chain(
    spec: Spec,
    st: Structure,
    steps: tuple[Step, ...],
    flow: str,
    design: GainDesign,
    notes: list[str],
) -> Chain:
    """The chain of ``steps`` with the spec's options, its smooth start at x(0); u0 within the
    actuator limit under `extend`, the reference defined and smooth (definedness)."""
    ctl = spec.controller
    transition, match = spec_transition(spec)
    chain = Chain(
        name=spec.name,
        source=spec.source,
        spec_hash=spec.text_hash,
        plant_states=st.states,
        input=st.input,
        chain_states=st.chain_states,
        mode=st.mode,
        steps=steps,
        p=float(ctl.p),
        q=float(ctl.q),
        coupling=ctl.coupling,
        compensation=ctl.compensation,
        nonsingular_eps=ctl.nonsingular_eps,
        quad_nodes=int(ctl.quad_nodes),
        ramp=float(ctl.ramp),
        reference=None if spec.reference is None else law_reference(spec),
        nominal=st.nominal,
        plant=st.plant,
        initial_state=tuple(float(v) for v in spec.initial_state),
        u0=float(ctl.u0),
        sample_time=float(ctl.sample_time),
        t_final=float(spec.simulation.t_final),
        newton_max_iter=int(ctl.newton_max_iter),
        newton_tol=float(ctl.newton_tol),
        filter_omega=float(ctl.filter_omega),
        filter_damping=float(ctl.filter_damping),
        box=st.box,
        law=ctl.law,
        fallback=None if ctl.fallback == "hold" else float(ctl.fallback),
        u_max=spec.actuator.max,
        u_rate=spec.actuator.rate,
        flow=flow,
        gains_auto=tuple(notes),
        units=dict(spec.units),
        budget=design.budget,
        tunables=spec_tunables(spec, len(st.chain_states)),
        model_parameters={k: float(v) for k, v in spec.parameters.items() if k in spec.tunable},
        transition=transition,
        transition_match=match,
    )
    chain = with_spec_start(chain)
    if chain.u_max is not None and chain.extended and not abs(chain.u0) <= chain.u_max:
        raise SpecError(
            spec.place("controller.u0"),
            f"u0 = {chain.u0:g} is outside the actuator limit |u| <= {chain.u_max:g}",
        )
    if spec.reference is not None:
        reference = inline_parameters(spec.reference, spec.parameters)
        definedness.check_reference(reference, chain.t_final, chain.N, spec.place("reference"))
    return chain


def _resolve_constrained(
    spec: Spec, chain: Chain, rule: KbRule, design: GainDesign, times: np.ndarray
) -> tuple[Chain, np.ndarray, ParametricLaw]:
    """kb and the gains (:func:`fxtgen.analysis.gains.resolve_gains`) for `constraints:`: a
    band on x_1 first; an interval of a state is sized on the reference path of those kb,
    then kb: auto again."""
    unresolved = constraints.with_band(spec, chain)
    chain, z0, parametric = resolve_gains(spec, unresolved, rule, design)
    if not constraints.intervals(spec):
        return chain, z0, parametric
    path = steady_state_path(parametric.evaluator(chain), times)
    if path is None:
        raise SpecError(
            spec.place("constraints"),
            "an interval needs the reference path (every z_i = 0), not defined for this "
            "chain (reference: input, compensation other than model, or a step failing "
            "along it)",
        )
    unresolved = constraints.with_intervals(spec, unresolved, times, path)
    return resolve_gains(spec, unresolved, rule, design, parametric)


def check_chain(spec: Spec, law) -> None:
    """The derived chain finite on the box (:func:`fxtgen.analysis.definedness.check_chain`),
    blamed on the dynamics of the step where it first is not."""
    ch = law.chain
    ranges = {s: ch.box.get(s, DEFAULT_INPUT_RANGE) for s in ch.chain_states}
    states = ch.plant_states
    definedness.check_chain(
        law, ranges, lambda i: spec.place(f"dynamics.{states[min(i, len(states)) - 1]}")
    )
