"""The steps of the chain from the `controller:` settings (docs/control-law.md section 2):
per-step values, k_i (its family's `auto` and the open-loop rate floor), the NN layout
(grid or centres) and the robust option's admissibility."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from fxtgen.analysis.structure import Structure
from fxtgen.errors import SpecError
from fxtgen.laws import FAMILIES
from fxtgen.model.expr import NONSMOOTH, Var, calls
from fxtgen.model.problem import PER_STEP_KEYS, STEP_NUMBERS, Spec, Step
from fxtgen.spec import limits


def per_step(spec: Spec, key: str, n_steps: int) -> list:
    """controller.``key`` for each of the ``n_steps`` steps (one value for all, or one each)."""
    value = getattr(spec.controller, key)
    if isinstance(value, (list, tuple)):
        if len(value) != n_steps:
            raise SpecError(
                spec.place(f"controller.{key}"),
                f"{len(value)} values given but the chain has N = {n_steps} steps "
                f"(give one value, or exactly {n_steps})",
            )
        return list(value)
    return [value] * n_steps


def open_loop_rates(st: Structure) -> list[float]:
    """|d f_i / d x_i| of the model where it is a constant (a linear time constant of step i,
    such as R/L of a current loop), else 0 (i = 1..n): the floor of k_i under `k_rate`
    (docs/control-law.md section 6)."""
    rates = []
    for f, s in zip(st.sx, st.states, strict=True):
        d = ca.jacobian(f, st.syms[s])
        rates.append(abs(float(ca.evalf(d))) if d.is_constant() else 0.0)
    return rates


def _gains_k(spec: Spec, st: Structure, per: dict[str, list]) -> tuple[list, list[str]]:
    """k_i: the family's setting (its `auto` values where `auto`), at least k_rate x the
    open-loop rate of step i for a fixed-time family (section 6); and a line for each k_i
    that floor raised (printed by `fxtgen check`)."""
    ctl, N = spec.controller, len(st.chain_states)
    family = FAMILIES[ctl.law]
    k = [
        family.k_auto[min(i, len(family.k_auto) - 1)] if v == "auto" else v
        for i, v in enumerate(per[family.k_setting])
    ]
    if not family.fixed_time:
        return k, []
    rates = open_loop_rates(st) + [0.0] * (N - len(st.states))
    floors = [float(ctl.k_rate) * r for r in rates]
    notes = [
        f"k_{i} = {f:.4g} (k_rate {float(ctl.k_rate):g} x the model's open-loop rate "
        f"|d f_{i}/d {st.chain_states[i - 1]}| = {r:.4g}/s; was {float(v):.4g})"
        for i, (v, f, r) in enumerate(zip(k, floors, rates, strict=True), start=1)
        if f > float(v)
    ]
    return [max(float(v), f) for v, f in zip(k, floors, strict=True)], notes


def _check_robust(spec: Spec, n_steps: int) -> None:
    """`sign` is discontinuous: not under compensation `model` with steps to differentiate."""
    ctl = spec.controller
    if ctl.robust == "sign" and ctl.compensation == "model" and n_steps > 1:
        raise SpecError(
            spec.place("controller.robust"),
            "'sign' is discontinuous, and with compensation 'model' steps 1.."
            f"{n_steps - 1} are differentiated to form alpha'; use robust 'tanh' or "
            "'young', or compensation 'none' or 'filter'",
        )


def smoothness_warnings(spec: Spec, st: Structure) -> list[str]:
    """(A3): a warning per f_i (i < N) that uses a non-smooth function and is differentiated
    along the closed loop (compensation `model`)."""
    if spec.controller.compensation != "model":
        return []
    warnings = []
    for i, f in enumerate(st.nominal[: len(st.chain_states) - 1], start=1):
        bad = sorted(calls(f) & NONSMOOTH)
        if bad:
            warnings.append(
                f"{spec.place(f'dynamics.{st.states[i - 1]}')}: f_{i} uses "
                f"{', '.join(bad)}, which is not smooth, and is differentiated "
                "along the closed loop (A3)"
            )
    return warnings


def _check_centres(spec: Spec, n: int) -> None:
    """controller.nn.centres within the limit, each with n + 1 coordinates (x_1..x_n, yd)."""
    centres = spec.controller.centres
    assert centres is not None
    if len(centres) > limits.CENTRES:
        raise SpecError(
            spec.place("controller.nn.centres"),
            f"{len(centres)} centres, beyond the limit of {limits.CENTRES} "
            "(docs/spec.md, Limits); a grid (nn.nodes) costs nodes x "
            "features, not one term per centre",
        )
    for c in centres:
        if len(c) != n + 1:
            raise SpecError(
                spec.place("controller.nn.centres"),
                f"each centre needs {n + 1} coordinates "
                f"({', '.join(spec.states)}, yd); got {len(c)}",
            )


def _nn_layout(spec: Spec, i: int, nodes) -> tuple[tuple | None, tuple | None]:
    """(grid, centres) of step i's RBF network over its features x_1..x_min(i,n) and yd: a
    tensor grid of ``nodes`` per feature over its box, or the listed centres."""
    states, n = list(spec.states), len(spec.states)
    cols = list(range(min(i, n))) + [n]
    centres = spec.controller.centres
    if centres is not None:
        _check_centres(spec, n)
        return None, tuple(tuple(float(c[j]) for j in cols) for c in centres)
    yd_box = spec.box.get("yd", spec.box[states[0]])
    feature_box = [spec.box[s] for s in states] + [yd_box]
    grid = tuple(tuple(float(v) for v in np.linspace(*feature_box[j], int(nodes))) for j in cols)
    return grid, None


def spec_steps(spec: Spec, st: Structure) -> tuple[tuple[Step, ...], list[str]]:
    """The N steps as the spec sets them (kb NaN where `auto`, before any `gains: auto`), and
    the lines saying which k_i the k_rate floor raised."""
    ctl, n, N = spec.controller, len(st.states), len(st.chain_states)
    per = {key: per_step(spec, key, N) for key in PER_STEP_KEYS}
    per["k"], floors = _gains_k(spec, st, per)
    _check_robust(spec, N)
    steps = []
    for i in range(1, N + 1):
        grid, centres = _nn_layout(spec, i, per["nodes"][i - 1])
        numbers = {key: per[key][i - 1] for key in STEP_NUMBERS}
        theta_max = per["theta_max"][i - 1]
        steps.append(
            Step(
                index=i,
                state=st.chain_states[i - 1],
                next=st.nexts[i - 1] if i <= n else "v",
                f=st.law[i - 1] if i <= n else Var("v"),
                affine=st.affine[i - 1] if i <= n else True,
                **{k: math.nan if v == "auto" else float(v) for k, v in numbers.items()},
                theta_max=None if theta_max == "none" else float(theta_max),
                features=tuple(st.chain_states[: min(i, n)]) + ("yd",),
                grid=grid,
                centres=centres,
                robust=ctl.robust,
                patched=ctl.nonsingular_eps is not None and ctl.compensation == "model" and i < N,
            )
        )
    return tuple(steps), floors
