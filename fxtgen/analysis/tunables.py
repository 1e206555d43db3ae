"""The run-time parameters of `tunable:` (docs/spec.md): which step gains and actuator limits
the generated code lets a caller set, and their defaults within the ranges given."""

from __future__ import annotations

from fxtgen.errors import SpecError
from fxtgen.laws import FAMILIES
from fxtgen.model import tunable
from fxtgen.model.problem import Chain, Spec, Where
from fxtgen.model.tunable import Tunable


def _where(spec: Spec, key: str) -> Where:
    return spec.place(f"tunable.{key}" if f"tunable.{key}" in spec.where else "tunable")


def spec_tunables(spec: Spec, N: int) -> tuple[Tunable, ...]:
    """The run-time parameters of `tunable:` (docs/spec.md): one per step of a gain, in the
    order of the section; a gain the law family does not have is an error."""
    excluded = FAMILIES[spec.controller.law].excluded
    out: list[Tunable] = []
    for key, rng in spec.tunable.items():
        if key in excluded:
            raise SpecError(
                _where(spec, key),
                f"{key} cannot be tunable under law {spec.controller.law}: {excluded[key]}",
            )
        steps = (0,) if key in tunable.ACTUATOR else range(1, N + 1)
        out += [Tunable(key, i, rng) for i in steps]
    return tuple(out)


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
