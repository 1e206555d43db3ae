"""The smooth start's predicted path checked against the box and kb_1 (docs/spec.md, "The
smooth start, checked").

From a start x(0), the chain tracks the blend y_r (docs/control-law.md section 2); with every
z_i = 0 and theta = 0 the plant then follows x_1 = y_r and x_i = alpha_{i-1}
(:func:`fxtgen.analysis.path.steady_state_path`). Over the blend and one second after it,
that path must stay in the box of every chain state (where the checks and the NN hold), and
y_r within kb_1 of y_d (else |x_1 - y_r| < kb_1, what the law holds, does not bound the error
to y_d during the start). Matching the plant's derivatives at t0 follows wherever the plant
is heading: a ball in free fall is followed out of the box; the value-only blend
(`transition_match: value`) then starts from the plant's output at rest.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from fxtgen.analysis.path import path_failure, steady_state_path, with_spec_start
from fxtgen.derive.law import Law, derive_parametric
from fxtgen.model import scale

#: a start already beyond kb_1 of y_d: how far (in kb_1) the blend may move farther away
START_SLACK = 0.1
#: samples per second of the predicted path over [0, min(T + 1 s, t_final)]
PATH_RATE = 25


@dataclass(frozen=True)
class Excursion:
    """Where the predicted start first leaves its bound."""

    what: str  # a chain state, or "y_r - y_d"
    t: float
    value: float
    bound: str

    def __str__(self) -> str:
        return f"{self.what} = {self.value:.4g} at t = {self.t:.3g} s, outside {self.bound}"


def _start_path(law: Law, x0=None) -> tuple[Law, np.ndarray] | None:
    """``law`` with the smooth start of ``x0`` (default the spec's x(0)) and the times of its
    predicted start; None without a reference expression."""
    ch = law.chain
    if x0 is not None:
        ch = with_spec_start(replace(ch, initial_state=tuple(float(v) for v in x0)))
        law = replace(law, chain=ch)
    if ch.reference is None:
        return None
    end = min(ch.t_final, ch.transition + 1.0)
    return law, np.linspace(0.0, end, int(PATH_RATE * end) + 1)


def excursions(law: Law, x0=None) -> list[Excursion] | None:
    """The first excursion of each quantity along the predicted start from ``x0`` (default
    the spec's x(0)); [] when it stays inside, None where the path is not defined (no
    reference expression, compensation other than `model`, a Newton step failing on it)."""
    from fxtgen.reference import Reference

    start = _start_path(law, x0)
    if start is None:
        return None
    law, times = start
    ch = law.chain
    with np.errstate(all="ignore"):
        path = steady_state_path(law, times)
    if path is None:
        return None
    plain = Reference(replace(ch, transition=0.0, transition_offset=()))
    boxes = [scale.of(input_box(ch), s) for s in ch.chain_states]
    kb1 = ch.steps[0].kb
    # y_r starts at x_1(0): a start already beyond kb_1 of y_d is where the blend begins, not
    # an excursion (the band holds from its end on); the blend moving farther away is one
    offset = abs(float(path[0][0][0] - plain.yd_derivatives(float(times[0]))[0]))
    allowed, bound = kb1, f"+-kb_1 = {kb1:.4g}"
    if offset >= kb1:
        allowed = offset + START_SLACK * kb1
        bound = (
            f"+-(|x1(0) - y_d(0)| + {START_SLACK:g} kb_1) = {allowed:.4g} (x(0) itself is "
            f"beyond kb_1 = {kb1:.4g})"
        )
    found: dict[str, Excursion] = {}
    for t, (X, _) in zip(times, path, strict=True):
        for name, value, box in zip(ch.chain_states, X, boxes, strict=True):
            if name not in found and not box.lo <= value <= box.hi:
                found[name] = Excursion(name, float(t), float(value), f"[{box.lo:g}, {box.hi:g}]")
        gap = float(X[0] - plain.yd_derivatives(float(t))[0])
        if "y_r - y_d" not in found and not abs(gap) < allowed:
            found["y_r - y_d"] = Excursion("y_r - y_d", float(t), gap, bound)
    return list(found.values())


def input_box(ch) -> dict[str, tuple[float, float]]:
    """The chain's box with the input's: its own, else +-actuator.max, else the default."""
    if ch.input in ch.box or ch.u_max is None:
        return ch.box
    return {**ch.box, ch.input: (-ch.u_max, ch.u_max)}


def value_only(law: Law) -> Law:
    """``law`` with the value-only blend (`transition_match: value`): derived again."""
    ch = with_spec_start(replace(law.chain, transition_match="value"))
    return derive_parametric(ch).evaluator(ch)


def describe(law: Law, x0=None) -> tuple[str, bool]:
    """One line on the predicted start from ``x0`` (default the spec's x(0)) and whether it is
    a warning; where the derivative-matching blend leaves its bounds, whether the value-only
    blend keeps them."""
    ch = law.chain
    where = "x(0)" if x0 is None else f"x(0) = ({', '.join(f'{v:.4g}' for v in x0)})"
    found = excursions(law, x0)
    span = f"[0, {min(ch.t_final, ch.transition + 1.0):g}] s"
    if found is None:
        start = _start_path(law, x0)
        why = path_failure(*start) if start is not None else None
        return f"start: the predicted path from {where} is not defined" + (
            f": {why}" if why else " (no reference expression, or compensation other than model)"
        ), False
    if not found:
        from fxtgen.reference import Reference

        x1 = ch.initial_state[0] if x0 is None else float(x0[0])
        plain = Reference(replace(ch, transition=0.0, transition_offset=()))
        gap = abs(x1 - float(plain.yd_derivatives(0.0)[0]))
        near = (
            f"within kb_1 of y_d over {span}"
            if gap < ch.steps[0].kb
            else f"approaches y_d from x1(0), {gap:.4g} away (beyond kb_1 = "
            f"{ch.steps[0].kb:.4g}: the band on y_d holds from the end of the smooth start, "
            f"{ch.transition:g} s, on), over {span}"
        )
        return (
            f"start: the predicted path from {where} (every z_i = 0) stays in the box and {near}",
            False,
        )
    text = f"the smooth start from {where} leaves its bounds: " + "; ".join(map(str, found))
    if ch.start_order > 1:
        other = excursions(value_only(law), x0)
        if other == []:
            text += "; `transition_match: value` (the value-only blend) keeps it inside"
        elif other:
            text += "; the value-only blend too: " + "; ".join(map(str, other))
    return text, True
