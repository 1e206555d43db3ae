"""Checking a spec's sections (docs/spec.md) into a :class:`~fxtgen.model.problem.Spec`: the
model (states, input, parameters, dynamics, plant, box, reference) and the typed settings
(controller, simulation, actuator, sensors, robustness, campaign). All problems found in one
pass are raised together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from fxtgen.errors import SpecError
from fxtgen.model import tunable as tun
from fxtgen.model.cases import Settings as RobustnessSettings
from fxtgen.model.expr import Expr
from fxtgen.model.problem import Spec, Where
from fxtgen.model.settings import (
    ActuatorSettings,
    CampaignSettings,
    ControllerSettings,
    SensorSettings,
    SimulationSettings,
)
from fxtgen.spec import limits
from fxtgen.spec.leaves import fmt, kind_of, suggest
from fxtgen.spec.names import controller_name_problem
from fxtgen.spec.schema import (
    REQUIRED,
    SIZE,
    TOP_KEYS,
    name_problem,
    positive,
)
from fxtgen.spec.settings import SettingsChecker
from fxtgen.spec.tree import Item

#: `tunable:`: each key's admissible values (its range in `controller:` or `actuator:`), the
#: default range of a setter
TUNABLE_RANGES = {
    "k": tun.Range(0.5, limits.GAIN, lo_open=True),
    **{
        key: tun.Range(0.0, limits.GAIN, lo_open=True)
        for key in ("kp", "kq", "mu", "rho_p", "rho_q")
    },
    "kb": tun.Range(0.0, limits.MAGNITUDE, lo_open=True),
    "actuator.max": tun.Range(limits.ACTUATOR_MIN, limits.MAGNITUDE),
    "actuator.rate": tun.Range(limits.ACTUATOR_MIN, limits.MAGNITUDE),
}


def parameter_range(value: float) -> tun.Range:
    """The default range of a tunable parameter of the model or the reference: a factor of
    PARAMETER_FACTOR either way of its value, keeping its sign ([-1, 1] for 0)."""
    if value == 0.0:
        return tun.Range(-1.0, 1.0)
    a, b = value / PARAMETER_FACTOR, value * PARAMETER_FACTOR
    return tun.Range(min(a, b), max(a, b))


#: a tunable parameter's default range spans this factor either way of its value
PARAMETER_FACTOR = 10.0


class Checker(SettingsChecker):
    """The model sections of a spec (states, input, parameters, dynamics, box), each from its
    :class:`Item`; the settings sections from :class:`SettingsChecker`."""

    def names_list(self, item: Item) -> list[str] | None:
        if not isinstance(item.value, list) or not item.value:
            self.err(
                item.where,
                f"expected a non-empty list of state names such as [x1, x2], got {kind_of(item)}",
            )
            return None
        out: list[str] = []
        ok = True
        for child in item.value:
            name = self.identifier(child, "state name")
            if name is None:
                ok = False
            elif name in out:
                self.err(child.where, f"duplicate state '{name}'")
                ok = False
            else:
                out.append(name)
        self.at(item.where.key, item.where)
        return out if ok else None

    def parameters(self, item: Item | None, taken: set[str]) -> tuple[dict[str, float], set[str]]:
        """Parameter values, and every parameter name written (valid or not)."""
        if item is None:
            return {}, set()
        found = {} if item.value is None else item.value
        if not isinstance(found, dict):
            self.err(item.where, f"expected a mapping name -> number, got {kind_of(item)}")
            return {}, set()
        values: dict[str, float] = {}
        for key, child in found.items():
            kw = child.key_where or child.where
            problem = name_problem(key, False)
            if problem:
                self.err(kw, f"parameter name: {problem}")
            elif key in taken:
                self.err(kw, f"parameter '{key}' has the name of a state or of the input")
            value = self.real(child)
            if value is not None and not problem and key not in taken:
                values[key] = value
        self.at(item.where.key, item.where)
        return values, set(found)

    def exprs_per_state(
        self,
        item: Item,
        states: list[str],
        allowed: set[str],
        hints: dict[str, str],
        complete: bool,
    ) -> dict[str, Expr] | None:
        """One expression per state (all of them when ``complete``)."""
        if not isinstance(item.value, dict):
            self.err(
                item.where,
                f"expected a mapping state -> expression for "
                f"{', '.join(states)}, got {kind_of(item)}",
            )
            return None
        out: dict[str, Expr] = {}
        ok = True
        for key, child in item.value.items():
            if key not in states:
                self.err(
                    child.key_where or child.where,
                    f"'{key}' is not a state{suggest(key, states)}; states: {', '.join(states)}",
                )
                ok = False
                continue
            tree = self.expression(child, allowed, hints)
            if tree is None:
                ok = False
            else:
                out[key] = tree
        missing = [s for s in states if s not in item.value]
        if complete and missing:
            self.err(
                item.where,
                f"missing an expression for {', '.join(missing)} (one entry "
                f"per state: {', '.join(states)})",
            )
            ok = False
        self.at(item.where.key, item.where)
        return out if ok else None

    def number_list(self, item: Item, count: int, what: str) -> list[float] | None:
        if not isinstance(item.value, list) or len(item.value) != count:
            got = f"{len(item.value)} values" if isinstance(item.value, list) else kind_of(item)
            self.err(item.where, f"expected {count} numbers ({what}), got {got}")
            return None
        values = [self.real(child, SIZE) for child in item.value]
        self.at(item.where.key, item.where)
        return [v for v in values if v is not None] if None not in values else None

    def constraints(
        self, item: Item | None, states: list[str]
    ) -> dict[str, float | tuple[float, float]]:
        """The `constraints:` section: what the loop must hold, per state: the output x_1 a band
        b > 0 (|x_1 - y_d| < b), any state an interval [lo, hi]; mapped to kb by the analysis
        (docs/spec.md, "constraints:"). {} when absent."""
        if item is None or item.value is None or not states:
            return {}
        found = self.mapping(item, states, what="keys (the states)") or {}
        out: dict[str, float | tuple[float, float]] = {}
        for key, child in found.items():
            if isinstance(child.value, list):
                pair = self.number_list(child, 2, "[lo, hi]")
                if pair is not None and not pair[0] < pair[1]:
                    self.err(child.where, f"[{fmt(pair[0])}, {fmt(pair[1])}]: need lo < hi")
                elif pair is not None:
                    out[key] = (float(pair[0]), float(pair[1]))
            elif key != states[0]:
                self.err(
                    child.where,
                    f"a band (one number) bounds the output's error |{states[0]} - y_d| only; "
                    f"give {key} an interval [lo, hi]",
                )
            else:
                band = self.real(child, positive(None, cap=limits.MAGNITUDE))
                if band is not None:
                    out[key] = float(band)
        return out

    def tunable(
        self, item: Item | None, actuator: ActuatorSettings, parameters: dict[str, float]
    ) -> dict[str, tun.Range]:
        """The `tunable:` section: which quantities stay run-time parameters (docs/spec.md,
        "tunable:"): gains, kb, actuator limits and the spec's parameters (of the model and the
        reference), as a list of keys or a mapping key -> [lo, hi] (null: the key's default
        range, :data:`TUNABLE_RANGES`, :func:`parameter_range`); {} when absent."""
        if item is None or item.value is None:
            return {}
        valid = [*tun.KEYS, *(k for k in parameters if k not in tun.KEYS)]
        what = "tunable keys (and the parameters)"
        places: dict[str, Where] = {}
        if isinstance(item.value, list):
            found: dict[str, Item | None] = {}
            for child in item.value:
                key = child.raw.strip() if isinstance(child.raw, str) else None
                if key not in valid:
                    got = repr(key) if key else kind_of(child)
                    self.err(
                        child.where,
                        f"{got} cannot be tunable{suggest(key or '', valid)}; {what}: "
                        f"{', '.join(valid)}",
                    )
                elif key in found:
                    self.err(child.where, f"'{key}' is listed twice")
                else:
                    found[key], places[key] = None, child.where
        else:
            found = dict(self.mapping(item, valid, what=what) or {})
        self.at(item.where.key, item.where)
        out: dict[str, tun.Range] = {}
        for key, child in found.items():
            where = places.get(key, item.where) if child is None else child.key_where or child.where
            if key in tun.KEYS and key in parameters:
                self.err(where, f"'{key}' names both a gain and a parameter: rename the parameter")
                continue
            if key in tun.ACTUATOR and getattr(actuator, key.split(".")[1]) is None:
                self.err(where, f"{key} is tunable but not declared: give {key} its default")
                continue
            default = TUNABLE_RANGES.get(key) or parameter_range(parameters[key])
            if child is None or child.value is None:
                out[key] = default
                continue
            pair = self.number_list(child, 2, "[lo, hi]")
            if pair is None:
                continue
            lo, hi = float(pair[0]), float(pair[1])
            within = TUNABLE_RANGES.get(key, tun.Range(-limits.MAGNITUDE, limits.MAGNITUDE))
            if not lo < hi:
                self.err(child.where, f"[{fmt(lo)}, {fmt(hi)}]: need lo < hi")
            elif not (within.holds(lo) and within.holds(hi)):
                self.err(child.where, f"[{fmt(lo)}, {fmt(hi)}] is not within {key}'s {within}")
            else:
                out[key] = tun.Range(lo, hi)
        return out

    def box(self, item: Item, states: list[str], inp: str) -> dict[str, tuple[float, float]]:
        valid = [*states, "yd", inp]
        found = self.mapping(item, valid, what="keys (the states, yd, the input)")
        out: dict[str, tuple[float, float]] = {}
        if found is None:
            return out
        missing = [s for s in states if s not in found]
        if missing:
            self.err(
                item.where, f"missing the box of {', '.join(missing)} (every state needs [lo, hi])"
            )
        for key, child in found.items():
            pair = self.number_list(child, 2, "[lo, hi]")
            if pair is None:
                continue
            if not pair[0] < pair[1]:
                self.err(child.where, f"[{fmt(pair[0])}, {fmt(pair[1])}]: need lo < hi")
                continue
            out[key] = (pair[0], pair[1])
        return out


@dataclass
class _Model:
    """The model sections as checked (None / empty where a problem was reported)."""

    name: str | None = None
    states: list[str] | None = None
    input: str | None = None
    parameters: dict[str, float] = field(default_factory=dict)
    parameter_names: set[str] = field(default_factory=set)  # every name written, valid or not
    dynamics: dict[str, Expr] | None = None
    plant: dict[str, Expr] | None = None
    plant_parameters: dict[str, float] = field(default_factory=dict)
    initial: list[float] | None = None
    box: dict[str, tuple[float, float]] = field(default_factory=dict)
    reference: Expr | None = None


def _model(ck: Checker, top: dict[str, Item]) -> _Model:
    """name, states, input, parameters, dynamics, plant, initial_state, box, reference."""
    m = _Model()
    if (item := top.get("name")) is not None:
        m.name = ck.identifier(item, "name", c_only=True)
        if m.name and controller_name_problem(m.name):
            ck.err(item.where, f"name: {controller_name_problem(m.name)}")
            m.name = None
    if (item := top.get("states")) is not None:
        m.states = ck.names_list(item)
    if (item := top.get("input")) is not None:
        m.input = ck.identifier(item, "input name")
        if m.states and m.input in m.states:
            ck.err(item.where, f"the input '{m.input}' has the name of a state")
            m.input = None
    taken = set(m.states or ()) | ({m.input} if m.input else set())
    m.parameters, m.parameter_names = ck.parameters(top.get("parameters"), taken)
    if m.states and m.input:
        _equations(ck, top, m, m.states, m.input)
    if (ref := top.get("reference")) is not None:
        if not (isinstance(ref.raw, str) and ref.raw.strip() == "input"):
            why = "the reference may depend only on t and the parameters"
            hints = {s: why for s in [*(m.states or ()), m.input] if s}
            m.reference = ck.expression(ref, {"t"} | m.parameter_names, hints)
        else:
            ck.at("reference", ref.where)
    return m


def _equations(ck: Checker, top: dict[str, Item], m: _Model, states: list[str], inp: str) -> None:
    """dynamics, plant, initial_state and box, once the states and the input are known."""
    model = set(states) | {inp} | m.parameter_names
    if (item := top.get("dynamics")) is not None:
        m.dynamics = ck.exprs_per_state(
            item,
            states,
            model,
            {
                "t": "the nominal model (dynamics) must be time-invariant; time-varying "
                "disturbances belong in plant:"
            },
            complete=True,
        )
    if (item := top.get("plant")) is not None and item.value is not None:
        m.plant, m.plant_parameters = _plant(ck, item, states, model | {"t"}, m.parameters)
    if (item := top.get("initial_state")) is not None:
        m.initial = ck.number_list(item, len(states), f"one per state {', '.join(states)}")
    if (item := top.get("box")) is not None:
        m.box = ck.box(item, states, inp)


def check(root: Item, problems: list[tuple[Where, str]], source: str, text_hash: str) -> Spec:
    """Validate the whole tree; raise every problem at once."""
    ck = Checker(problems, source)
    top = ck.mapping(root, TOP_KEYS, REQUIRED)
    if top is None:
        raise SpecError.many(problems)
    m = _model(ck, top)
    states = m.states or []
    controller = ck.controller(top.get("controller"))
    simulation = ck.simulation(top.get("simulation"))
    actuator = ck.actuator(top.get("actuator"))
    sensors = ck.sensors(top.get("sensors"), states)
    units = ck.units(top.get("units"), [*states, *([m.input] if m.input else [])])
    constraints = ck.constraints(top.get("constraints"), states)
    tunable = ck.tunable(top.get("tunable"), actuator, m.parameters)
    _sampling(ck, controller, simulation)
    robustness = ck.robustness(top.get("robustness"), states)
    campaign = ck.campaign(
        top.get("campaign"), states, m.parameters, m.initial, m.plant_parameters, tunable
    )
    _costs(ck, controller, simulation, sensors, m.box, states, robustness, campaign,
           top.get("campaign"))  # fmt: skip
    if problems:
        raise SpecError.many(problems)
    name, inp, dynamics, initial, plant = m.name, m.input, m.dynamics, m.initial, m.plant
    assert name and states and inp and dynamics is not None and initial is not None
    return Spec(
        name=name,
        states=tuple(states),
        input=inp,
        parameters=m.parameters,
        dynamics=tuple(dynamics[s] for s in states),
        plant=None if plant is None else tuple(plant.get(s, dynamics[s]) for s in states),
        plant_parameters=m.plant_parameters,
        reference=m.reference,
        initial_state=tuple(initial),
        box=m.box,
        controller=controller,
        simulation=simulation,
        source=source,
        text_hash=text_hash,
        where=ck.where,
        robustness=robustness,
        campaign=campaign,
        actuator=actuator,
        sensors=sensors,
        units=units,
        constraints=constraints,
        tunable=tunable,
    )


def _sampling(ck: Checker, controller: ControllerSettings, simulation: SimulationSettings) -> None:
    """The closed loop has at least one and at most :data:`limits.SAMPLES` samples."""
    h, t_final = controller.sample_time, simulation.t_final
    if not isinstance(h, float | int) or not isinstance(t_final, float | int):
        return
    where = ck.where["controller.sample_time"]
    if not where.line:
        where = ck.where["simulation.t_final"]
    if h > t_final:
        ck.err(
            where,
            f"sample_time = {fmt(h)} is longer than simulation.t_final = "
            f"{fmt(t_final)}: not one sample would be simulated",
        )
    elif t_final / h > limits.SAMPLES:
        ck.err(
            where,
            f"simulation.t_final / sample_time = {t_final / h:.3g} samples, beyond "
            f"the limit of {limits.SAMPLES:g} (docs/spec.md, Limits)",
        )


def _costs(
    ck: Checker,
    controller: ControllerSettings,
    simulation: SimulationSettings,
    sensors: SensorSettings,
    box: dict[str, tuple[float, float]],
    states: list[str],
    rob: RobustnessSettings | None,
    c: CampaignSettings | None,
    campaign_item: Item | None,
) -> None:
    """Values each valid alone that together fail or cost without bound: a transition longer
    than the run, sensor noise as wide as a state's box, a robustness plant step or a campaign
    beyond the run limits (docs/spec.md, Limits)."""
    h, t_final = controller.sample_time, simulation.t_final
    if not isinstance(h, float | int) or not isinstance(t_final, float | int):
        return
    T = controller.transition
    if isinstance(T, float | int) and not isinstance(T, bool) and T > t_final:
        ck.err(
            ck.where["controller.transition"],
            f"transition = {fmt(T)} s is longer than simulation.t_final = {fmt(t_final)} s: "
            f"the loop would never leave the smooth start",
        )
    for s, sigma in zip(states, sensors.noise or (), strict=False):
        if s in box and sigma >= box[s][1] - box[s][0]:
            ck.err(
                ck.where["sensors.noise"],
                f"noise {fmt(sigma)} on {s} is as wide as its box [{fmt(box[s][0])}, "
                f"{fmt(box[s][1])}]: the measurement would carry no information",
            )
    if rob is not None and rob.plant_step is not None:
        t_run = rob.t_final or t_final
        if t_run / rob.plant_step > limits.RUN_STEPS or h / rob.plant_step > limits.SUBSTEPS:
            ck.err(
                ck.where["robustness.plant_step"],
                f"plant_step = {fmt(rob.plant_step)}: {t_run / rob.plant_step:.3g} RK4 steps "
                f"per run, {math.ceil(h / rob.plant_step - 1e-9):g} per sample, beyond the "
                f"limits {limits.RUN_STEPS:g} and {limits.SUBSTEPS:g} (docs/spec.md, Limits)",
            )
    for i, case in enumerate(rob.cases if rob is not None else (), 1):
        t_run = (rob.t_final if rob is not None else None) or t_final
        step = rob.plant_step if rob is not None else None
        if case.sample_time is not None and step and case.sample_time / step > limits.SUBSTEPS:
            ck.err(
                ck.where.get(f"robustness.cases[{i}].sample_time", ck.where["robustness"]),
                f"sample_time = {fmt(case.sample_time)}: {case.sample_time / step:.3g} plant "
                f"steps per sample, beyond the limit of {limits.SUBSTEPS:g} (docs/spec.md, "
                f"Limits)",
            )
        elif case.sample_time is not None and t_run / case.sample_time > limits.SAMPLES:
            ck.err(
                ck.where.get(f"robustness.cases[{i}].sample_time", ck.where["robustness"]),
                f"sample_time = {fmt(case.sample_time)}: {t_run / case.sample_time:.3g} "
                f"samples per run, beyond the limit of {limits.SAMPLES:g} (docs/spec.md, Limits)",
            )
    if (
        c is not None
        and campaign_item is not None
        and all(isinstance(v, float | int) for v in (c.samples, c.substeps))
    ):
        problem = limits.run_cost_problem(c.samples, c.t_final or t_final, h, c.substeps)
        if problem is not None:
            ck.err(campaign_item.where, f"{problem} (docs/spec.md, Limits)")


def _plant(
    ck: Checker, item: Item, states: list[str], allowed: set[str], params: dict[str, float]
) -> tuple[dict[str, Expr] | None, dict[str, float]]:
    """The `plant:` section: short form state -> expr, or {parameters, dynamics}."""
    if not isinstance(item.value, dict):
        ck.err(
            item.where,
            f"expected a mapping (state -> expression, or parameters: and "
            f"dynamics:), got {kind_of(item)}",
        )
        return None, {}
    if not ({"parameters", "dynamics"} & set(item.value)):
        return ck.exprs_per_state(item, states, allowed, {}, complete=False), {}
    found = ck.mapping(item, ("parameters", "dynamics")) or {}
    overrides: dict[str, float] = {}
    if "parameters" in found:
        p_item = found["parameters"]
        if not isinstance(p_item.value, dict):
            ck.err(p_item.where, f"expected a mapping parameter -> number, got {kind_of(p_item)}")
        else:
            for key, child in p_item.value.items():
                if key not in params:
                    listing = (
                        f"parameters: {', '.join(params)}"
                        if params
                        else "the model has no parameters"
                    )
                    ck.err(
                        child.key_where or child.where,
                        f"'{key}' is not a parameter of the model{suggest(key, params)}; "
                        f"the plant can only override existing ones ({listing})",
                    )
                    continue
                value = ck.real(child)
                if value is not None:
                    overrides[key] = value
            ck.at(p_item.where.key, p_item.where)
    plant = None
    if "dynamics" in found:
        plant = ck.exprs_per_state(found["dynamics"], states, allowed, {}, complete=False)
        for key in plant or {}:
            ck.where[f"plant.{key}"] = ck.where[f"plant.dynamics.{key}"]
    return plant, overrides
