"""The plant as a backstepping chain (contract section 1): (A1) the pure-feedback structure,
(A0) the model defined on the operating box and at x(0), the steps that are affine in their
next state, and the input handling (a chain of N = n or, under `extend`, n + 1 steps)."""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from fxtgen.analysis import definedness
from fxtgen.derive.symbolic import to_sx
from fxtgen.errors import SpecError
from fxtgen.model.expr import Expr, Num, names, substitute
from fxtgen.model.problem import Spec
from fxtgen.model.scale import DEFAULT_INPUT_RANGE


def inline_parameters(e: Expr, params: dict[str, float]) -> Expr:
    """``e`` with every parameter name replaced by its value (the model's or the true plant's)."""
    return substitute(e, {k: Num(float(v)) for k, v in params.items()})


@dataclass(frozen=True)
class Structure:
    """The checked structure of a spec's plant: the model and the true plant with parameters
    inlined, the boxes, x(0), the model in CasADi, which steps are affine and the chain."""

    states: tuple[str, ...]  # x_1..x_n
    input: str  # u
    nominal: tuple[Expr, ...]  # f_1..f_n of the model
    law: tuple[Expr, ...]  # ... as the law reads it: the tunable parameters kept by name
    plant: tuple[Expr, ...]  # f_1..f_n of the true plant
    box: dict[str, tuple[float, float]]  # the spec's box, the input's following its limit
    operating: dict[str, tuple[float, float]]  # x_1..x_n and u (u's default range if unboxed)
    x0: dict[str, float]  # x(0) and u0
    syms: dict[str, ca.SX]  # one symbol per state and the input
    sx: tuple[ca.SX, ...]  # f_1..f_n of the model over ``syms``
    nexts: tuple[str, ...]  # x_2..x_n, u: the argument each f_i is inverted for
    affine: tuple[bool, ...]  # f_i affine in its next argument
    mode: str  # affine | extend | invert
    chain_states: tuple[str, ...]  # x_1..x_N
    warnings: tuple[str, ...]


def structure(spec: Spec) -> Structure:
    """(A1) and (A0) checked, the input handling chosen (`input_mode: auto`: affine when f_n
    is affine in u, else extend)."""
    states, u = tuple(spec.states), spec.input
    nominal = tuple(inline_parameters(f, spec.parameters) for f in spec.dynamics)
    plant_params = {**spec.parameters, **spec.plant_parameters}
    plant = tuple(inline_parameters(f, plant_params) for f in (spec.plant or spec.dynamics))
    _check_pure_feedback(spec, nominal)
    box = dict(spec.box)
    if u not in box and spec.actuator.max is not None:  # the input's box follows its limit
        box[u] = (-float(spec.actuator.max), float(spec.actuator.max))
    operating = {s: box[s] for s in states} | {u: box.get(u, DEFAULT_INPUT_RANGE)}
    x0 = dict(zip(states, spec.initial_state, strict=True)) | {u: float(spec.controller.u0)}
    warnings = _outside_box(spec, operating, x0)
    _check_defined(spec, nominal, plant, operating, x0)
    syms = {name: ca.SX.sym(name) for name in states + (u,)}
    sx = tuple(to_sx(f, syms) for f in nominal)
    nexts = states[1:] + (u,)
    # affine for every value of the tunable parameters (`tunable:`): they stay symbols here
    free = {k: ca.SX.sym(k) for k in spec.parameters if k in spec.tunable}
    fixed = {k: v for k, v in spec.parameters.items() if k not in free}
    law = tuple(inline_parameters(f, fixed) for f in spec.dynamics)
    affine = tuple(
        not ca.depends_on(ca.jacobian(f, syms[nx]), syms[nx])
        for f, nx in zip((to_sx(f, {**syms, **free}) for f in law), nexts, strict=True)
    )
    mode = spec.controller.input_mode
    if mode == "auto":
        mode = "affine" if affine[-1] else "extend"
    chain_states = states + ((u,) if mode == "extend" else ())
    return Structure(
        states=states,
        input=u,
        nominal=nominal,
        law=law,
        plant=plant,
        box=box,
        operating=operating,
        x0=x0,
        syms=syms,
        sx=sx,
        nexts=nexts,
        affine=affine,
        mode=mode,
        chain_states=chain_states,
        warnings=tuple(warnings),
    )


def _check_pure_feedback(spec: Spec, nominal: tuple[Expr, ...]) -> None:
    """(A1): f_i depends on x_1..x_(i+1) only (f_n on x_1..x_n and u)."""
    states, u, n = list(spec.states), spec.input, len(spec.states)
    for i, f in enumerate(nominal, start=1):
        allowed = set(states[: i + 1]) | ({u} if i == n else set())
        bad = sorted(names(f) - allowed)
        if bad:
            raise SpecError(
                spec.place(f"dynamics.{states[i - 1]}"),
                f"f_{i} depends on {', '.join(bad)}; in pure-feedback form "
                f"d{states[i - 1]}/dt may depend only on "
                f"{', '.join(states[: i + 1] + ([u] if i == n else []))}",
            )


def _outside_box(spec: Spec, operating: dict, x0: dict[str, float]) -> list[str]:
    """A warning per state whose x(0) is outside its box."""
    warnings = []
    for j, s in enumerate(spec.states):
        lo, hi = operating[s]
        if not lo <= x0[s] <= hi:
            warnings.append(
                f"{spec.place(f'initial_state[{j + 1}]')}: x(0) has {s} = "
                f"{x0[s]:g}, outside its box [{lo:g}, {hi:g}]: the checks on the box "
                "do not cover where the loop starts"
            )
    return warnings


def _check_defined(
    spec: Spec,
    nominal: tuple[Expr, ...],
    plant: tuple[Expr, ...],
    operating: dict,
    x0: dict[str, float],
) -> None:
    """(A0): the parsed trees of the model (and of the true plant) defined on the whole box
    and at x(0) (fxtgen.analysis.definedness)."""
    states, u = spec.states, spec.input
    env = definedness.box_points(operating, x0)
    definedness.check_model(
        [
            (spec.place(f"dynamics.{s}"), f"f_{i}", f)
            for i, (s, f) in enumerate(zip(states, nominal, strict=True), 1)
        ],
        env,
    )
    if spec.plant is None:
        return
    env["t"] = np.linspace(0.0, float(spec.simulation.t_final), env[u].size)
    definedness.check_model(
        [
            (
                spec.place(f"plant.{s}" if f"plant.{s}" in spec.where else "plant"),
                f"the true plant's f_{i}",
                f,
            )
            for i, (s, f) in enumerate(zip(states, plant, strict=True), 1)
        ],
        env,
    )
