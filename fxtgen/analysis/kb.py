"""The constraint bounds kb_i (eq. 5; docs/control-law.md section 6): `kb: auto` picks them
in turn, and the spec's start must be feasible, |z_i(0)| < kb_i."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from fxtgen import progress
from fxtgen.analysis.path import with_spec_start
from fxtgen.derive.law import Law, ParametricLaw, derive_parametric, numeric
from fxtgen.errors import SpecError
from fxtgen.model import scale
from fxtgen.model.problem import Chain, Spec


@dataclass(frozen=True)
class KbRule:
    """`kb: auto` (docs/control-law.md section 6): kb_i = max(floor, box x width of the box of
    the step's state, ratio x |z_i(0)|); floor None (`kb_floor: auto`, the default): the share
    scale.KB_FLOOR_SHARE of that width (docs/spec.md, "Units and scaling")."""

    floor: float | None
    box: float
    ratio: float

    @classmethod
    def of(cls, spec: Spec) -> KbRule:
        ctl = spec.controller
        floor = None if ctl.kb_floor == "auto" else float(ctl.kb_floor)
        return cls(floor, float(ctl.kb_box), float(ctl.kb_ratio))

    def kb(self, chain: Chain, i: int, z0: float) -> float:
        width = scale.of(chain.box, chain.chain_states[i]).width
        floor = scale.KB_FLOOR_SHARE * width if self.floor is None else self.floor
        return max(floor, self.box * width, self.ratio * abs(z0))


@dataclass(frozen=True)
class StartPoint:
    """The augmented state at t = 0 (reference input: y_d and its derivatives taken as 0)."""

    t: float
    X: list[float]
    theta: list[float]
    yd: np.ndarray | None
    filt: np.ndarray | None


def initial_point(chain: Chain) -> StartPoint:
    """The :class:`StartPoint` of ``chain``: x(0) (and u0 under `extend`), theta0."""
    return StartPoint(
        t=0.0,
        X=list(chain.initial_state) + ([chain.u0] if chain.extended else []),
        theta=[s.theta0 for s in chain.steps],
        yd=np.zeros(chain.N + 1) if chain.reference is None else None,
        filt=np.zeros(2 * (chain.N - 1)) if chain.compensation == "filter" else None,
    )


def start_vector(law: Law, start=None) -> np.ndarray:
    """The kernels' input vector at the :func:`initial_point` of ``law``'s chain."""
    pt = initial_point(law.chain)
    return law.state_vector(pt.t, pt.X, pt.theta, pt.yd, pt.filt, start)


def initial_errors(law: Law, upto: int | None = None, start=None) -> np.ndarray:
    """z_1(0)..z_upto(0) of ``law`` (Newton included), at the smooth start ``start`` (default:
    the spec's)."""
    s = start_vector(law, start)
    upto = law.N if upto is None else upto
    with np.errstate(all="ignore"):
        # stages give z before each Newton solve; the output kernel gives all z at the end
        z = _z_sequence(law, s)
    return z[:upto]


def _z_sequence(law, s: np.ndarray) -> np.ndarray:
    """All z_i at s, computing through infeasible steps (kb temporarily relaxed)."""
    status, a, _, zpart, m = law.solve(s, None)
    if status != 0:
        return np.concatenate([zpart, np.full(law.N - zpart.size, np.nan)])
    return law.split_output(numeric(law.output)(s, a, m)[0])["z"]


def resolve_kb(
    spec: Spec, chain: Chain, rule: KbRule, parametric: ParametricLaw | None = None
) -> tuple[Chain, np.ndarray, ParametricLaw]:
    """Pick kb_i for `kb: auto` in turn (z_i(0) depends only on kb_<i); check feasibility.

    One derivation with kb as parameters serves every trial and the final kernels: ``parametric``
    where it serves ``chain`` (:meth:`ParametricLaw.serves`), else derived here."""
    if parametric is None or not parametric.serves(chain):
        parametric = derive_parametric(chain)
    steps = list(chain.steps)
    value_start = _value_start(chain)
    for i, st in enumerate(progress.bar(steps, "kb: auto", unit="step")):
        if math.isnan(st.kb):
            trial = [replace(s, kb=1e6 if math.isnan(s.kb) else s.kb) for s in steps]
            z = initial_errors(
                parametric.evaluator(replace(chain, steps=tuple(trial))), i + 1, value_start
            )
            steps[i] = replace(st, kb=rule.kb(chain, i, float(z[i])))
    chain = with_spec_start(replace(chain, steps=tuple(steps)))  # its rates read kb_1
    law = parametric.evaluator(chain)
    z0 = initial_errors(law)
    check_start(spec, law, z0)
    return chain, z0, parametric


def _value_start(chain: Chain) -> tuple[float, ...] | None:
    """The smooth start that z_i(0) is sized by under `kb: auto`: the blend of the value only
    (c_1.. = 0). The derivative-matched start has z_i(0) = 0; the mismatch of the derivatives
    is the scale kb must leave room for."""
    K = chain.start_order
    if K == 0:
        return None
    return (
        0.0,
        chain.transition_offset[0],
        *[0.0] * (K - 1),
        *[1.0 / chain.transition] * (K > 1),
    )


def check_start(spec: Spec, law: Law, z0: np.ndarray) -> None:
    """|z_i(0)| < kb_i at the spec's start, else a spec error: at the dynamics of the step whose
    Newton solve fails there (which step, from where, why), else at controller.kb."""
    chain = law.chain
    if not np.all(np.isfinite(z0)):
        pt = initial_point(chain)
        with np.errstate(all="ignore"):
            why = law.newton_failure(start_vector(law))
        if why is not None:
            at = ", ".join(
                f"{name} = {v:.4g}" for name, v in zip(chain.chain_states, pt.X, strict=True)
            )
            raise SpecError(
                spec.place(f"dynamics.{chain.plant_states[min(why.step, chain.n) - 1]}"),
                f"at the spec's start (t = 0, {at}): {why.text}",
            )
    for i, st in enumerate(chain.steps):
        if not abs(z0[i]) < st.kb:
            zi = "undefined (an earlier step failed)" if math.isnan(z0[i]) else f"{abs(z0[i]):.6g}"
            hint = (
                f"; kb_{i + 1} = {2 * abs(z0[i]):.3g} would do (or kb: auto)"
                if math.isfinite(z0[i])
                else ""
            )
            raise SpecError(
                spec.place("controller.kb"),
                f"infeasible start: |z_{i + 1}(0)| = {zi} is not < kb_{i + 1} = {st.kb:.6g}{hint}",
            )
