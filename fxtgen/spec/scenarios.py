"""Scenario distributions of a Monte-Carlo campaign, and drawing scenarios from them.

A distribution is written ``uniform(lo, hi)``, ``normal(mean, std)``, ``normal(mean, std, lo,
hi)`` (truncated to [lo, hi]), ``around(delta)`` (uniform within +-delta of the spec's value) or
a constant; every argument is a constant expression of the spec language (parsed by
:mod:`fxtgen.spec.parser`, never evaluated by Python). What it varies is named by a state (x_i(0)),
a
parameter of the plant, ``noise`` / ``noise.<state>`` (standard deviation of the measurement
noise), ``jitter`` (measurement delay, fraction of h), ``disturbance`` (amplitude of the input
disturbance), ``disturbance.omega|phase|bias``, ``saturation`` (|u| <= value), or a run-time
parameter of the controller, ``tunable.<key>`` (every step's) or ``tunable.<key>_<i>``.

Scenario k of a campaign with seed S depends only on (S, k): its own generator
``numpy.random.default_rng([S, k])`` gives one uniform per varied name in sorted order (a
distribution maps it through its inverse CDF), then the seed of the C's noise generator. So the
scenarios are the same whatever the chunking or the number of workers.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

import numpy as np

from fxtgen.errors import FxtError, SpecError
from fxtgen.model.expr import FUNCTIONS
from fxtgen.model.problem import Where
from fxtgen.model.settings import Distribution
from fxtgen.model.tunable import ACTUATOR, Range
from fxtgen.spec import limits
from fxtgen.spec.parser import constant_value, parse_expr

_FORM = re.compile(r"\s*([A-Za-z_]+)\s*\((.*)\)\s*\Z", re.S)
_ARITY = {"uniform": (2,), "normal": (2, 4), "around": (1,)}
#: Names that are not states or parameters: (what, support lo, support hi, hi open).
_SPECIAL = {
    "noise": ("the measurement noise std (all states)", 0.0, math.inf, False),
    "jitter": ("the measurement delay as a fraction of h", 0.0, 1.0, True),
    "disturbance": ("the input disturbance amplitude", -math.inf, math.inf, False),
    "disturbance.omega": ("the disturbance frequency (rad/s)", -math.inf, math.inf, False),
    "disturbance.phase": ("the disturbance phase (rad)", -math.inf, math.inf, False),
    "disturbance.bias": ("the disturbance bias", -math.inf, math.inf, False),
    "saturation": ("the input saturation |u| <= value", 0.0, math.inf, False),
}


def _split_args(text: str) -> list[str]:
    depth, start, out = 0, 0, []
    for i, ch in enumerate(text):
        depth += (ch == "(") - (ch == ")")
        if ch == "," and depth == 0:
            out.append(text[start:i])
            start = i + 1
    out.append(text[start:])
    return out


def _bounded(args: tuple[float, ...], text: str, where: Where) -> tuple[float, ...]:
    """``args`` unless one is beyond :data:`limits.MAGNITUDE` (then every draw of
    uniform(-1e308, 1e308) would be non-finite, and a wider start overflows the plant)."""
    if any(not abs(a) <= limits.MAGNITUDE for a in args):
        raise SpecError(
            where,
            f"{text}: every argument must be finite with |value| <= {limits.MAGNITUDE:g} "
            f"(docs/spec.md, Limits)",
        )
    return args


def parse_distribution(text: str, where: Where) -> Distribution:
    """A :class:`Distribution` from its text, or SpecError at ``where``."""
    text = str(text).strip()
    m = _FORM.match(text)
    if m is None or m.group(1) in FUNCTIONS:
        value = constant_value(parse_expr(text, set(), where), where)
        return Distribution("constant", _bounded((value,), text, where), text)
    kind, body = m.group(1), m.group(2)
    if kind not in _ARITY:
        raise SpecError(
            where,
            f"unknown distribution '{kind}': write uniform(lo, hi), "
            f"normal(mean, std), normal(mean, std, lo, hi), around(delta) "
            f"or a number",
        )
    args = tuple(constant_value(parse_expr(a, set(), where), where) for a in _split_args(body))
    _bounded(args, text, where)
    if len(args) not in _ARITY[kind]:
        raise SpecError(
            where, f"{kind} takes {' or '.join(map(str, _ARITY[kind]))} arguments, got {len(args)}"
        )
    if kind == "uniform" and not args[0] < args[1]:
        raise SpecError(where, f"{text}: need lo < hi")
    if kind == "normal" and not args[1] > 0:
        raise SpecError(where, f"{text}: the standard deviation must be > 0")
    if kind == "normal" and len(args) == 4 and not args[2] < args[3]:
        raise SpecError(where, f"{text}: need lo < hi")
    if kind == "around" and not args[0] >= 0:
        raise SpecError(where, f"{text}: delta must be >= 0")
    return Distribution(kind, args, text)


def varied_names(states, parameters, tunable: Mapping[str, Range] | None = None) -> list[str]:
    """Every name a campaign can vary, for messages: ``tunable.<key>`` sets a run-time
    parameter of every step (``tunable.<key>_<i>``: of step i; ``tunable.u_max``)."""
    keys = [_TUNABLE_NAMES.get(k, k) for k in tunable or {}]
    return [
        *states,
        *parameters,
        *_SPECIAL,
        *(f"noise.{s}" for s in states),
        *(f"tunable.{k}" for k in keys),
    ]


#: `tunable:` keys by their names in a campaign (those of the C parameters)
_TUNABLE_NAMES = {key: names[1] for key, names in ACTUATOR.items()}
_STEP_SUFFIX = re.compile(r"_([1-9][0-9]{0,3})\Z")


def tunable_key(name: str, tunable: Mapping[str, Range]) -> str | None:
    """The `tunable:` key a varied ``tunable.<..>`` name sets (None: no such parameter)."""
    rest = name[len("tunable.") :]
    by_name = {_TUNABLE_NAMES.get(k, k): k for k in tunable}
    if rest in by_name:
        return by_name[rest]
    m = _STEP_SUFFIX.search(rest)
    if m is not None and rest[: m.start()] in tunable and rest[: m.start()] not in ACTUATOR:
        return rest[: m.start()]
    return None


def check_varied(
    name: str,
    dist: Distribution,
    states,
    parameters,
    x0,
    values,
    where: Where,
    tunable: Mapping[str, Range] | None = None,
) -> None:
    """SpecError unless ``name`` can be varied and ``dist`` stays in its admissible range (a
    run-time parameter's: the range of `tunable:`; ``around`` is centred on a default the
    analysis chooses, so the C's setter judges it: a refused value is an invalid scenario)."""
    import difflib

    valid = varied_names(states, parameters, tunable)
    if name.startswith("tunable.") and tunable:
        key = tunable_key(name, tunable)
        if key is not None:
            a, b = dist.support(math.nan)
            rng = tunable[key]
            if not (math.isnan(a) or (rng.holds(a) and rng.holds(b))):
                raise SpecError(where, f"{dist.text} leaves the range of {name}: {rng}")
            return
    if name not in valid:
        close = difflib.get_close_matches(name, valid, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise SpecError(where, f"cannot vary '{name}'{hint}; valid names: {', '.join(valid)}")
    special = _SPECIAL.get("noise" if name.startswith("noise.") else name)
    if special is None:
        return
    what, lo, hi, hi_open = special
    a, b = dist.support(nominal_value(name, states, parameters, x0, values))
    if a < lo or b > hi or (hi_open and b >= hi):
        raise SpecError(
            where,
            f"{dist.text} leaves the range of {what}: [{lo:g}, {hi:g}{')' if hi_open else ']'}",
        )


def nominal_value(name: str, states, parameters, x0, values) -> float:
    """The spec's value of a varied quantity (what ``around`` is centred on)."""
    if name in states:
        return float(x0[list(states).index(name)])
    if name in parameters:
        return float(values[name])
    return {"disturbance.omega": 1.0, "saturation": math.inf}.get(name, 0.0)


def _parameter_columns(name: str, mod) -> list[int]:
    """The columns of SCENARIO["params"] a varied ``tunable.<..>`` name sets: one parameter,
    or a key's parameter of every step."""
    names = list(getattr(mod, "CONTROLLER_PARAMETERS", {}))
    rest = name[len("tunable.") :]
    cols = [j for j, p in enumerate(names) if p == rest or _STEP_SUFFIX.sub("", p) == rest]
    if not cols:
        raise FxtError(
            f"campaign: cannot vary {name}: the controller's run-time parameters are "
            f"{', '.join(names) or 'none (the spec has no tunable: section)'}"
        )
    return cols


def draw(
    sim,
    seed: int,
    start: int,
    stop: int,
    vary: dict[str, Distribution],
    *,
    model: str = "true",
    t_final: float | None = None,
    substeps: int = 1,
) -> np.ndarray:
    """Scenarios ``start..stop-1`` of a campaign as the simulator's structured array."""
    mod = sim.module
    sc = sim.scenarios(stop - start, model)
    if t_final is not None:
        sc["t_final"] = t_final
    sc["substeps"] = substeps
    params = mod.TRUE_PARAMETERS if model == "true" else mod.NOMINAL_PARAMETERS
    names = sorted(vary)
    r = np.zeros((stop - start, len(names)))
    for row, k in enumerate(range(start, stop)):
        rng = np.random.default_rng([seed, k])
        r[row] = rng.random(len(names))
        sc["seed"][row] = rng.integers(0, 2**64, dtype=np.uint64)
    for j, name in enumerate(names):
        if name.startswith("tunable."):
            nominal = mod.CONTROLLER_PARAMETERS[
                list(mod.CONTROLLER_PARAMETERS)[_parameter_columns(name, mod)[0]]
            ]
        else:
            nominal = nominal_value(name, mod.STATES, mod.PARAMETERS, mod.X0, params)
        _assign(sc, name, vary[name].value(r[:, j], nominal), mod)
    return sc


def _assign(sc: np.ndarray, name: str, values: np.ndarray, mod) -> None:
    if name.startswith("tunable."):
        sc["params"][:, _parameter_columns(name, mod)] = values[:, None]
    elif name in mod.STATES:
        sc["x0"][:, mod.STATES.index(name)] = values
    elif name in mod.PARAMETERS:
        sc["p"][:, mod.PARAMETERS.index(name)] = values
    elif name == "noise":
        sc["noise"][:] = values[:, None]
    elif name.startswith("noise."):
        sc["noise"][:, mod.STATES.index(name[6:])] = values
    elif name == "saturation":
        sc["u_min"], sc["u_max"] = -values, values
    else:
        sc[
            {
                "jitter": "jitter",
                "disturbance": "d_amp",
                "disturbance.omega": "d_omega",
                "disturbance.phase": "d_phase",
                "disturbance.bias": "d_bias",
            }[name]
        ] = values
