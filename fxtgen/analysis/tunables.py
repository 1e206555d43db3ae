"""The run-time parameters of `tunable:` (docs/spec.md): which step gains and actuator limits
the generated code lets a caller set, and their defaults within the ranges given."""

from __future__ import annotations

from fxtgen.analysis.structure import inline_parameters
from fxtgen.errors import SpecError
from fxtgen.laws import FAMILIES
from fxtgen.model import tunable
from fxtgen.model.expr import Expr
from fxtgen.model.problem import Chain, Spec, Where
from fxtgen.model.tunable import Tunable


def _where(spec: Spec, key: str) -> Where:
    return spec.place(f"tunable.{key}" if f"tunable.{key}" in spec.where else "tunable")


def spec_tunables(spec: Spec, N: int) -> tuple[Tunable, ...]:
    """The run-time parameters of `tunable:` (docs/spec.md): one per step of a gain, in the
    order of the section; a gain the law family does not have is an error."""
    family = FAMILIES[spec.controller.law]
    # k is every family's k_i (blf: blf.k); the adaptation's gains only where theta adapts
    excluded = {k: v for k, v in family.excluded.items() if k != "k"}
    if not family.adaptive:
        excluded.update(dict.fromkeys(("mu", "rho_p", "rho_q"), "the law has no adaptation"))
    out: list[Tunable] = []
    for key, rng in spec.tunable.items():
        if key in excluded:
            raise SpecError(
                _where(spec, key),
                f"{key} cannot be tunable under law {spec.controller.law}: {excluded[key]}",
            )
        steps = (0,) if key in tunable.ACTUATOR or key in spec.parameters else range(1, N + 1)
        out += [Tunable(key, i, rng) for i in steps]
    names = [t.name for t in out]
    macros = [t.macro for t in out]
    for t in out:
        if names.count(t.name) > 1 or macros.count(t.macro) > 1:
            raise SpecError(
                _where(spec, t.key),
                f"two run-time parameters named {t.name} (in C, <NAME>_P_{t.macro}): a "
                "parameter of the spec has the name of a gain's or an actuator limit's; "
                "rename it",
            )
    return tuple(out)


def law_reference(spec: Spec) -> Expr:
    """y_d(t) as the law reads it: the spec's parameters inlined, the tunable ones kept by
    name."""
    assert spec.reference is not None  # called for a reference expression
    fixed = {k: v for k, v in spec.parameters.items() if k not in spec.tunable}
    return inline_parameters(spec.reference, fixed)


def check_defaults(spec: Spec, chain: Chain) -> None:
    """Each run-time parameter's default (the spec's value, or what `gains: auto` or `kb: auto`
    chose) within the range its setter accepts."""
    for t in chain.tunables:
        value = chain.parameter_value(t)
        if not t.range.holds(value):
            raise SpecError(
                _where(spec, t.key),
                f"{t.name}'s default {value:.6g} (the value the chain uses) is outside the "
                f"range {t.range} given for it",
            )
