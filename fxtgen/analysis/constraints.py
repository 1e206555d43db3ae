"""`constraints:` (docs/spec.md): what the user wants held, mapped to kb.

The law holds |z_i| < kb_i (eq. 5), not the box: z_1 = x_1 - y_r (y_r the smooth start's blend,
= y_d from t0 + T on), z_i = x_i - alpha_{i-1}. So

- a band b on the output x_1 (|x_1 - y_d| < b) is kb_1 = b: held at every sample the
  controller returns OK, exactly from the end of the smooth start on (during it, the law holds
  |x_1 - y_r| < b);
- an interval [lo, hi] on a state x_i is kb_i = the least distance from alpha_{i-1} to the
  interval's ends along the reference path (every z_j = 0, theta = 0:
  :func:`fxtgen.analysis.path.steady_state_path`): x_i = alpha_{i-1} + z_i stays inside
  while the earlier errors are 0; alpha_{i-1} moves with z_<i, so it is not a hard bound
  during transients (for x_1 it is: alpha_0 = y_r).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from fxtgen.errors import SpecError
from fxtgen.model import scale
from fxtgen.model.problem import Chain, Spec, Where


def _where(spec: Spec, state: str) -> Where:
    return spec.place(f"constraints.{state}")


def _check_auto(spec: Spec, chain: Chain, state: str) -> int:
    """The step of ``state``; its kb must be `auto` (a constraint and a kb cannot both set it)."""
    i = chain.chain_states.index(state)
    if not math.isnan(chain.steps[i].kb):
        raise SpecError(
            _where(spec, state),
            f"controller.kb sets kb_{i + 1} = {chain.steps[i].kb:g} and this constraint sets it "
            f"too; give kb_{i + 1} as auto (or drop the constraint)",
        )
    return i


def with_band(spec: Spec, chain: Chain) -> Chain:
    """``chain`` with kb_1 = the band of `constraints:` on x_1 (unchanged without one)."""
    y = chain.chain_states[0]
    band = spec.constraints.get(y)
    if not isinstance(band, float):
        return chain
    _check_auto(spec, chain, y)
    return replace(chain, steps=(replace(chain.steps[0], kb=band), *chain.steps[1:]))


def intervals(spec: Spec) -> dict[str, tuple[float, float]]:
    return {k: v for k, v in spec.constraints.items() if isinstance(v, tuple)}


def with_intervals(spec: Spec, chain: Chain, times, path) -> Chain:
    """``chain`` (before `kb: auto`) with kb_i of each interval of `constraints:` from the
    reference path ``path`` (X per time of ``times``)."""
    steps = list(chain.steps)
    for state, (lo, hi) in intervals(spec).items():
        i = _check_auto(spec, chain, state)
        values = np.array([X[i] for X, _ in path])
        room = np.minimum(hi - values, values - lo)
        k = int(np.argmin(room))
        if not room[k] > 0:
            raise SpecError(
                _where(spec, state),
                f"[{lo:g}, {hi:g}] is not held even along the reference: there "
                f"{state} = {'y_r' if i == 0 else f'alpha_{i}'} = {values[k]:.4g} at "
                f"t = {times[k]:.3g} s (every z_i = 0); widen it or change the reference",
            )
        steps[i] = replace(steps[i], kb=float(room[k]))
    return replace(chain, steps=tuple(steps))


def explain(spec: Spec, chain: Chain, times, path) -> tuple[list[str], list[str]]:
    """(lines, warnings) telling what each constraint became and what it holds; a warning where
    the constrained set reaches beyond the box of its state."""
    lines, warnings = [], []
    for state, value in spec.constraints.items():
        i = chain.chain_states.index(state)
        kb = chain.steps[i].kb
        box = scale.of(chain.box, state)
        if isinstance(value, float):
            yd = np.array([X[0] for X, _ in path]) if path else np.array([math.nan])
            lo, hi = float(np.min(yd)) - kb, float(np.max(yd)) + kb
            lines.append(
                f"constraints.{state} = {value:g}: kb_1 = {kb:.4g}: the law keeps |{state} - y_r| "
                f"< {kb:.4g} at every sample it returns OK, so |{state} - y_d| < {kb:.4g} from "
                f"the end of the smooth start (t0 + {chain.transition:g} s) on; with the "
                f"reference in [{lo + kb:.4g}, {hi - kb:.4g}], {state} stays in "
                f"[{lo:.4g}, {hi:.4g}]"
            )
        else:
            a = np.array([X[i] for X, _ in path])
            lo, hi = value
            lines.append(
                f"constraints.{state} = [{lo:g}, {hi:g}]: kb_{i + 1} = {kb:.4g}: {state} = "
                f"alpha_{i} + z_{i + 1} with |z_{i + 1}| < kb_{i + 1}; along the reference "
                f"(every z = 0) alpha_{i} stays in [{np.min(a):.4g}, {np.max(a):.4g}], so "
                f"{state} stays in [{lo:g}, {hi:g}] while the earlier errors are 0 (alpha_{i} "
                "moves with them: not a hard bound in transients)"
                if i
                else f"constraints.{state} = [{lo:g}, {hi:g}]: kb_1 = {kb:.4g}: the least "
                f"distance from y_r to [{lo:g}, {hi:g}]; |{state} - y_r| < kb_1 holds it"
            )
        if lo < box.lo or hi > box.hi:
            warnings.append(
                f"{_where(spec, state)}: the constrained set of {state}, [{lo:.4g}, {hi:.4g}], "
                f"reaches beyond its box [{box.lo:g}, {box.hi:g}], where the checks hold"
            )
    return lines, warnings


def default_band(spec: Spec, chain: Chain, times) -> list[str]:
    """Without a constraint on x_1: what kb_1 (`kb: auto`, or the spec's number) holds, where
    that band reaches beyond the box of x_1 (the law does not keep the output in its box: a
    DC motor's +-0.05 rad box, kb_1 = 0.1 rad, one box width)."""
    from fxtgen.reference import Reference

    name = chain.chain_states[0]
    if name in spec.constraints or chain.reference is None:
        return []
    kb = chain.steps[0].kb
    plain = Reference(replace(chain, transition=0.0, transition_offset=()))
    yd = np.array([plain.yd_derivatives(float(t))[0] for t in times])
    box = scale.of(chain.box, name)
    lo, hi = float(np.min(yd)) - kb, float(np.max(yd)) + kb
    if box.lo <= lo and hi <= box.hi:
        return []
    return [
        f"kb_1 = {kb:.4g} (not a constraint of the spec): the law keeps |{name} - y_r| < "
        f"{kb:.4g}, so from the end of the smooth start {name} stays in [{lo:.4g}, {hi:.4g}], "
        f"beyond its box [{box.lo:g}, {box.hi:g}]; say what must hold with constraints: "
        f"{{{name}: ...}} (docs/spec.md)"
    ]
