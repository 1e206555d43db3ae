"""Checking a spec's settings sections (docs/spec.md) into their typed values
(:mod:`fxtgen.model.settings`): controller (flattened, per-step lists, the law family's
exclusions), simulation, actuator, sensors, robustness (its cases) and campaign (its
distributions).
"""

from __future__ import annotations

import numbers
import re
from typing import Any

from fxtgen.errors import SpecError
from fxtgen.laws import FAMILIES
from fxtgen.model.cases import CASE_KEYS, PRESETS, REFERENCE_SHAPES, Case, Settings
from fxtgen.model.problem import PER_STEP_KEYS, Where
from fxtgen.model.settings import (
    ActuatorSettings,
    CampaignSettings,
    ControllerSettings,
    Distribution,
    SensorSettings,
    SimulationSettings,
)
from fxtgen.model.tunable import Range
from fxtgen.spec import limits
from fxtgen.spec.leaves import LeafChecker, kind_of, suggest
from fxtgen.spec.schema import (
    ACTUATOR,
    CAMPAIGN,
    CASE,
    CONTROLLER,
    CONTROLLER_KEYS,
    DELAY,
    NOISE,
    RESOLUTION,
    ROBUSTNESS,
    SIMULATION,
    SIZE,
    SWEEP,
    UNIT_LENGTH,
    ChoiceLeaf,
    Entry,
    NumLeaf,
    positive,
)
from fxtgen.spec.tree import Item


class SettingsChecker(LeafChecker):
    """The settings sections, each from its :class:`Item` (None: absent: the defaults)."""

    def controller(self, item: Item | None) -> ControllerSettings:
        """The `controller:` section, flattened (the keys of :class:`ControllerSettings`)."""
        flat: dict[str, Any] = {}
        self._section(item, CONTROLLER, "controller", flat)
        for key in CONTROLLER_KEYS:
            self.where.setdefault(
                f"controller.{key}", Where(self.source, 0, 0, f"controller.{key}")
            )
        if item is not None and flat["law"] is not None:
            self._law_options(item, flat)
        return ControllerSettings(**flat)

    def _law_options(self, item: Item, flat: dict[str, Any]) -> None:
        """Keys the chosen law family has no use for are errors, not silently ignored."""
        family = FAMILIES[flat["law"]]
        given = item.value if isinstance(item.value, dict) else {}
        for key, why in family.excluded.items():
            if key in given:
                self.err(
                    given[key].key_where or given[key].where,
                    f"does not apply to law {family.name}: {why}",
                )
        comp = flat["compensation"]
        if comp is not None and comp not in family.compensations:
            self.err(
                self.where["controller.compensation"],
                f"{comp!r} is not available with law {family.name} (use "
                f"{', '.join(family.compensations)})",
            )

    def _section(
        self, item: Item | None, schema: dict[str, Entry], path: str, flat: dict[str, Any]
    ) -> None:
        found = {} if item is None else self.mapping(item, schema) or {}
        for key, entry in schema.items():
            child = found.get(key)
            sub = f"{path}.{key}"
            if isinstance(entry, dict):
                self._section(child, entry, sub, flat)
            elif entry is None:
                getattr(self, f"_{key}")(child, flat)
            else:
                name, leaf = entry
                flat[name] = leaf.default if child is None else self._leaf(child, name, leaf)
                if child is not None:
                    self.where[f"controller.{name}"] = child.where

    def _leaf(self, item: Item, name: str, leaf: NumLeaf | ChoiceLeaf) -> object:
        if isinstance(leaf, ChoiceLeaf):
            return self.choice(item, leaf)
        if name in PER_STEP_KEYS and isinstance(item.value, list):
            if not item.value:
                self.err(item.where, "expected a number or a non-empty list (one value per step)")
                return None
            values = [self.number(child, leaf) for child in item.value]
            for i, child in enumerate(item.value, 1):
                self.where[f"controller.{name}[{i}]"] = child.where
            self.at(item.where.key, item.where)
            return tuple(values)
        return self.number(item, leaf)

    def _nonsingular(self, item: Item | None, flat: dict[str, Any]) -> None:
        leaf = positive(0.05, cap=limits.NONSINGULAR_EPS)
        flat["nonsingular_eps"] = leaf.default
        if item is None or item.value is None:
            return
        self.where["controller.nonsingular_eps"] = item.where
        if isinstance(item.raw, str) and item.raw.strip() == "none":
            self.at(item.where.key, item.where)
            flat["nonsingular_eps"] = None
            return
        if not isinstance(item.value, dict):
            self.err(
                item.where, f"expected {{eps: <number > 0>}} or the word none, got {kind_of(item)}"
            )
            return
        found = self.mapping(item, ("eps",)) or {}
        if "eps" in found:
            flat["nonsingular_eps"] = self.number(found["eps"], leaf)
            self.where["controller.nonsingular_eps"] = found["eps"].where

    def _centres(self, item: Item | None, flat: dict[str, Any]) -> None:
        flat["centres"] = None
        if item is None or item.value is None:
            return
        self.where["controller.centres"] = item.where
        rows = item.value
        if (
            not isinstance(rows, list)
            or not rows
            or not all(isinstance(r.value, list) and r.value for r in rows)
        ):
            self.err(
                item.where,
                "expected a non-empty list of centres, each a non-empty list "
                "of numbers (one coordinate per feature), e.g. [[0, 0], [1, 1]]",
            )
            return
        width = len(rows[0].value)
        centres = []
        for row in rows:
            if len(row.value) != width:
                self.err(
                    row.where,
                    f"this centre has {len(row.value)} coordinates, the first "
                    f"has {width}: all centres need the same number",
                )
            centres.append(tuple(self.number(c, SIZE) for c in row.value))
        self.at(item.where.key, item.where)
        if not any(v is None for row in centres for v in row):
            flat["centres"] = tuple(centres)

    def actuator(self, item: Item | None) -> ActuatorSettings:
        """The `actuator:` section: {max: U, rate: R}, both optional (None: no limit)."""
        found = {} if item is None or item.value is None else (self.mapping(item, ACTUATOR) or {})
        values = {
            key: None if key not in found else self.real(found[key], leaf)
            for key, leaf in ACTUATOR.items()
        }
        return ActuatorSettings(**values)

    def sensors(self, item: Item | None, states: list[str]) -> SensorSettings:
        """The `sensors:` section: noise: sigma or [sigma_1..sigma_n] (absolute std of each
        measured state; no noise when absent or every sigma 0), resolution (the quantum, one
        or one per state) and delay (s) of the loop-gain budget."""
        if item is None or item.value is None:
            return SensorSettings()
        found = self.mapping(item, ["noise", "resolution", "delay"]) or {}
        noise = res = delay = None
        if "noise" in found:
            sigma = self._noise(found["noise"], states)
            if sigma is not None and any(sigma if isinstance(sigma, tuple) else (sigma,)):
                noise = sigma if isinstance(sigma, tuple) else (sigma,) * len(states)
        if "resolution" in found:
            q = self._noise(found["resolution"], states, RESOLUTION)
            res = None if q is None else q if isinstance(q, tuple) else (q,) * len(states)
        if "delay" in found:
            delay = self.real(found["delay"], DELAY)
        return SensorSettings(noise, res, delay)

    def units(self, item: Item | None, names: list[str]) -> dict[str, str]:
        """The `units:` section: {state or input: unit text}, for figures and tables only
        (nothing is converted); {} when absent."""
        if item is None or item.value is None:
            return {}
        found = self.mapping(item, names, what="states or input") or {}
        out = {}
        for key, child in found.items():
            text = child.raw if isinstance(child.raw, str) else None
            if text is None or isinstance(child.value, (dict, list)):
                self.err(
                    child.where,
                    f"a unit is a short text such as m, rad/s or V, got {kind_of(child)}",
                )
            elif not (0 < len(text.strip()) <= UNIT_LENGTH and text.isprintable()):
                self.err(
                    child.where,
                    f"a unit is 1..{UNIT_LENGTH} printable characters, got {text!r} "
                    f"({len(text.strip())} after trimming"
                    f"{'' if text.isprintable() else ', with a non-printable character'})",
                )
            else:
                out[key] = text.strip()
        return out

    def simulation(self, item: Item | None) -> SimulationSettings:
        """The `simulation:` section."""
        return SimulationSettings(**self._settings(item, SIMULATION, "simulation"))

    def _settings(
        self, item: Item | None, schema: dict, path: str, extra: tuple[str, ...] = ()
    ) -> dict[str, Any]:
        """The leaves of a flat section, the schema's defaults for those not given."""
        found = {} if item is None else self.mapping(item, [*schema, *extra]) or {}
        out: dict[str, Any] = {}
        for key, leaf in schema.items():
            child = found.get(key)
            if child is None:
                out[key] = leaf.default
                self.where.setdefault(f"{path}.{key}", Where(self.source, 0, 0, f"{path}.{key}"))
            elif isinstance(leaf, ChoiceLeaf):
                out[key] = self.choice(child, leaf)
            else:
                out[key] = self.number(child, leaf)
        return out

    def robustness(self, item: Item | None, states: list[str]) -> Settings | None:
        """The `robustness:` section: settings, and optionally the list of cases."""
        if item is None:
            return None
        found = self.mapping(item, [*ROBUSTNESS, "cases"]) or {}
        values: dict[str, Any] = {
            key: self.number(found[key], leaf) if key in found else leaf.default
            for key, leaf in ROBUSTNESS.items()
        }
        settings = Settings(**values)
        if "cases" not in found:
            return settings
        cases_item = found["cases"]
        if not isinstance(cases_item.value, list) or not cases_item.value:
            self.err(
                cases_item.where,
                f"expected a non-empty list of cases (names of the "
                f"defaults: {', '.join(PRESETS)}, or mappings with "
                f"name: and {', '.join(CASE_KEYS)}), got "
                f"{kind_of(cases_item)}",
            )
            return settings
        cases: list[Case] = []
        for child in cases_item.value:
            case = self._case(child, states)
            if case is not None and case.name in [c.name for c in cases]:
                self.err(child.where, f"duplicate case name '{case.name}'")
            elif case is not None:
                cases.append(case)
        self.at(cases_item.where.key, cases_item.where)
        return Settings(**{**values, "cases": tuple(cases)})

    def _case(self, item: Item, states: list[str]) -> Case | None:
        """A default case by name, or a mapping {name, <departures>} (fields of Case)."""
        if not isinstance(item.value, (dict, list)):
            word = str(item.raw if item.raw is not None else item.value).strip()
            if word not in PRESETS:
                self.err(
                    item.where,
                    f"unknown case '{word}'{suggest(word, PRESETS)}; the "
                    f"default cases: {', '.join(PRESETS)} (or a mapping with "
                    f"name: and {', '.join(CASE_KEYS)})",
                )
                return None
            return PRESETS[word]
        found = self.mapping(item, ["name", *CASE_KEYS], ["name"])
        if found is None or "name" not in found:
            return None
        name_item = found["name"]
        name = str(name_item.raw if name_item.raw is not None else name_item.value).strip()
        if isinstance(name_item.value, (dict, list)) or not re.fullmatch(r"[A-Za-z0-9_.+-]+", name):
            self.err(name_item.where, "a case name is letters, digits and _ . + - (it names files)")
            return None
        out: dict[str, Any] = {"name": name}
        ok = True
        for key, child in found.items():
            if key == "name":
                continue
            value: Any
            if key in CASE:
                value = self.number(child, CASE[key])
            elif key == "plant":
                value = self.choice(child, ChoiceLeaf("true", ("true", "nominal")))
            elif key == "noise":
                value = self._noise(child, states)
            elif key == "resolution":
                value = self._noise(child, states, RESOLUTION)
            elif key == "disturbance":
                value = self.expression(
                    child, {"t"}, {s: "a disturbance depends on t only" for s in states}
                )
            elif key == "reference":
                word = str(child.raw if child.raw is not None else child.value).strip()
                value = (
                    word
                    if word in REFERENCE_SHAPES
                    else self.expression(
                        child, {"t"}, {s: "a reference depends on t only" for s in states}
                    )
                )
            else:
                value = self._sweep(child)
            ok = ok and value is not None
            out[key] = value
        if "adc_bits" in out and "resolution" in out:
            self.err(item.where, "give adc_bits (over the box) or resolution (a quantum), not both")
            ok = False
        given = [k for k in ("saturation", "saturation_factor", "actuator_factor") if k in out]
        if "saturation" in given and len(given) > 1:
            self.err(
                item.where, f"give saturation (a level) or a factor, not both ({', '.join(given)})"
            )
            ok = False
        return Case(**out) if ok else None

    def _noise(
        self, item: Item, states: list[str], leaf: NumLeaf = NOISE
    ) -> float | tuple[float, ...] | None:
        """One value per state, or one for all, of ``leaf`` (sigma, or a resolution)."""
        if not isinstance(item.value, list):
            return self.real(item, leaf)
        if len(item.value) != len(states):
            what = "quantum" if leaf is RESOLUTION else "sigma"
            self.err(
                item.where,
                f"expected one {what} per state ({', '.join(states)}), "
                f"got {len(item.value)} values",
            )
            return None
        values = [self.real(child, leaf) for child in item.value]
        self.at(item.where.key, item.where)
        return tuple(v for v in values if v is not None) if None not in values else None

    def _sweep(self, item: Item) -> tuple[int, float] | None:
        found = self.mapping(item, SWEEP)
        if found is None:
            return None
        values: list[Any] = [
            self.real(found[k], leaf) if k in found else leaf.default for k, leaf in SWEEP.items()
        ]
        count, span = values
        return None if count is None or span is None else (int(count), float(span))

    def campaign(
        self,
        item: Item | None,
        states: list[str],
        params: dict[str, float],
        initial: list[float] | None,
        plant_params: dict[str, float],
        tunable: dict[str, Range] | None = None,
    ) -> CampaignSettings:
        """The `campaign:` section: the settings of CAMPAIGN and `vary: {name: law}`."""
        out = self._settings(item, CAMPAIGN, "campaign", ("vary",))
        vary = self._vary(item, states, params, initial, plant_params, out["model"], tunable)
        return CampaignSettings(**out, vary=vary)

    def _vary(
        self,
        item: Item | None,
        states: list[str],
        params: dict[str, float],
        initial: list[float] | None,
        plant_params: dict[str, float],
        model: str | None,
        tunable: dict[str, Range] | None = None,
    ) -> dict[str, Distribution]:
        """`campaign.vary: {name: law}`, each law checked against what it varies."""
        from fxtgen.spec.scenarios import check_varied, parse_distribution

        vary_item = item.value.get("vary") if item and isinstance(item.value, dict) else None
        out: dict[str, Distribution] = {}
        if vary_item is None or vary_item.value is None or not states:
            return out
        if not isinstance(vary_item.value, dict):
            self.err(
                vary_item.where,
                f"expected a mapping name -> distribution, got {kind_of(vary_item)}",
            )
            return out
        values = {**params, **plant_params} if model == "true" else params
        for key, child in vary_item.value.items():
            text = child.raw if isinstance(child.raw, str) else None
            if (
                text is None
                and isinstance(child.value, numbers.Real)
                and not isinstance(child.value, bool)
            ):
                text = repr(float(child.value))
            where = child.text_where or child.where
            try:
                if text is None:
                    raise SpecError(
                        child.where,
                        f"expected a distribution such as "
                        f"uniform(0, 1) or a number, got "
                        f"{kind_of(child)}",
                    )
                dist = parse_distribution(text, where)
                check_varied(
                    key,
                    dist,
                    states,
                    params,
                    initial or [0.0] * len(states),
                    values,
                    child.key_where or child.where,
                    tunable,
                )
            except SpecError as exc:
                self.problems.extend(exc.problems)
                continue
            self.at(child.where.key, child.where)
            out[key] = dist
        return out
