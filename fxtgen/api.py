"""The Python front door: plants and controllers written with CasADi SX directly, or read from
a spec file; every command of the CLI as a call that returns typed data.

    import casadi as ca
    from fxtgen import Plant, Controller

    x1, x2, u, M = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u"), ca.SX.sym("M")
    plant = Plant("robot", states=[x1, x2], input=u,
                  dynamics=[x2, u / M - 9.8 * ca.sin(x1)], parameters={"M": 0.5},
                  true_parameters={"M": 0.55},
                  box={"x1": (-0.5, 0.5), "x2": (-1, 1)}, initial_state=[0, 0])
    ctrl = Controller(plant, reference=lambda t: 0.1 * ca.sin(t), kb="auto",
                      actuator={"max": 2})
    report = ctrl.check()            # what `fxtgen check` prints, as data
    run = ctrl.simulate(t_final=5)   # trajectory + metrics
    same = Controller.from_yaml("examples/robot_link.yaml").simulate(t_final=5)

The SX expressions are turned into the spec language's trees and validated by the same code as
a YAML file (:func:`fxtgen.spec.load.spec_from_dict`), so both doors produce the same ``Spec``.
Anything that is not what a call expects (None, an MX, a string where SX is expected, a
symbol that is neither a state, the input, t nor a parameter) is an
:class:`~fxtgen.errors.FxtError` naming the argument, never a CasADi traceback.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from fxtgen.analysis.analyze import Analysis
from fxtgen.derive.law import Law
from fxtgen.derive.symbolic import from_sx
from fxtgen.errors import FxtError
from fxtgen.model.problem import Spec
from fxtgen.model.trajectory import Trajectory
from fxtgen.spec.load import load_spec, spec_from_dict


def _symbol(value, what: str) -> ca.SX:
    """A scalar SX symbol (``ca.SX.sym``), or FxtError."""
    if not (isinstance(value, ca.SX) and value.is_scalar() and value.is_symbolic()):
        raise FxtError(f"{what}: expected a scalar symbol ca.SX.sym(name), got {_kind(value)}")
    return value


def _kind(value) -> str:
    if isinstance(value, ca.SX):
        return f"the SX expression {value}" if value.is_scalar() else f"an SX of {value.shape}"
    if isinstance(value, ca.MX):
        return "an MX (fxtgen reads SX only: build the expressions from ca.SX.sym)"
    if isinstance(value, str):
        return f"the string {value!r} (a string is a spec expression only for `reference`)"
    return "None" if value is None else f"a {type(value).__name__}"


def _expression(value, what: str, allowed: Mapping[str, ca.SX]) -> ca.SX:
    """A scalar SX expression over the ``allowed`` symbols (a plain number is a constant)."""
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        return ca.SX(float(value))
    if not (isinstance(value, ca.SX) and value.is_scalar()):
        raise FxtError(f"{what}: expected a scalar CasADi SX expression, got {_kind(value)}")
    symbols = ca.symvar(value)
    free = sorted({s.name() for s in symbols} - set(allowed))
    if free:
        raise FxtError(
            f"{what}: uses {', '.join(free)}, which is not a state, the input, t or a parameter "
            f"(known: {', '.join(allowed)}; give its value in Plant(parameters={{...}}))"
        )
    twins = sorted({s.name() for s in symbols if not ca.is_equal(s, allowed[s.name()])})
    if twins:
        raise FxtError(
            f"{what}: uses a second symbol named {', '.join(twins)} (ca.SX.sym called twice "
            "with one name): build the expressions from the symbols given to Plant"
        )
    return value


def _plain(value, what: str):
    """Settings as YAML would give them: numpy arrays and scalars as lists and floats."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _plain(v, f"{what}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{what}[{i}]") for i, v in enumerate(value, 1)]
    if isinstance(value, (ca.SX, ca.MX, ca.DM)):
        raise FxtError(f"{what}: expected numbers or words, got {_kind(value)}")
    return value


@dataclass
class Plant:
    """A pure-feedback plant (eq. 1): one SX expression f_i per state, in the states, the input
    and the named ``parameters`` (SX symbols of those names, as `parameters:` in YAML). The
    simulated plant (`plant:`): ``true_dynamics`` (may use t) and/or ``true_parameters`` (the
    parameters it changes)."""

    name: str
    states: Sequence[ca.SX]
    input: ca.SX
    dynamics: Sequence[ca.SX]
    box: Mapping[str, tuple[float, float]]
    initial_state: Sequence[float]
    true_dynamics: Sequence[ca.SX] | None = None
    parameters: Mapping[str, float] = field(default_factory=dict)
    true_parameters: Mapping[str, float] | None = None
    t: ca.SX = field(default_factory=lambda: ca.SX.sym("t"))

    def symbols(self) -> dict[str, ca.SX]:
        """Every symbol an expression may use, by name: states, input, t, parameters."""
        states = self.states if isinstance(self.states, Sequence) else None
        if not states or isinstance(states, str):
            raise FxtError(f"Plant.states: expected a list of ca.SX.sym, got {_kind(states)}")
        out = {}
        for i, s in enumerate(states, 1):
            out[_symbol(s, f"Plant.states[{i}]").name()] = s
        out[_symbol(self.input, "Plant.input").name()] = self.input
        out["t"] = _symbol(self.t, "Plant.t")
        used = {}  # the parameters' symbols as the expressions hold them (by name)
        for e in [*_sequence(self.dynamics), *_sequence(self.true_dynamics)]:
            if isinstance(e, ca.SX):
                used.update({s.name(): s for s in ca.symvar(e) if s.name() in self.parameters})
        for name in self.parameters:
            out[str(name)] = used.get(str(name), ca.SX.sym(str(name)))
        return out

    def spec_data(self) -> dict:
        """The plant's part of a spec mapping (docs/spec.md): name .. box, parameters, plant."""
        syms = self.symbols()
        names = [s.name() for s in self.states]
        model = {k: v for k, v in syms.items() if k != "t"}

        def exprs(values, what: str, allowed) -> list:
            if (
                values is None
                or isinstance(values, (str, ca.SX, ca.MX))
                or not isinstance(values, Sequence)
            ):
                raise FxtError(
                    f"Plant.{what}: expected one SX expression per state, got {_kind(values)}"
                )
            if len(values) != len(names):
                raise FxtError(f"Plant.{what}: {len(values)} expressions for {len(names)} states")
            checked = [
                _expression(v, f"Plant.{what}[{i}] ({names[i - 1]}')", allowed)
                for i, v in enumerate(values, 1)
            ]
            return _from_sx(checked, syms, f"Plant.{what}")

        data = {
            "name": self.name,
            "states": names,
            "input": self.input.name(),
            "dynamics": dict(zip(names, exprs(self.dynamics, "dynamics", model), strict=True)),
            "initial_state": _plain(self.initial_state, "Plant.initial_state"),
            "box": {str(k): _plain(v, f"Plant.box.{k}") for k, v in dict(self.box).items()},
        }
        if self.parameters:
            data["parameters"] = _plain(dict(self.parameters), "Plant.parameters")
        plant: dict = {}
        if self.true_dynamics is not None:
            plant["dynamics"] = dict(
                zip(names, exprs(self.true_dynamics, "true_dynamics", syms), strict=True)
            )
        if self.true_parameters:
            plant["parameters"] = _plain(dict(self.true_parameters), "Plant.true_parameters")
        if plant:
            data["plant"] = plant
        return data


def _sequence(values) -> list:
    """The items of a list or tuple (nothing for anything else)."""
    return list(values) if isinstance(values, (list, tuple)) else []


def _from_sx(exprs: list[ca.SX], syms: Mapping[str, ca.SX], what: str) -> list:
    try:
        return from_sx(exprs, syms)
    except ValueError as err:
        raise FxtError(f"{what}: {err}") from None


class Controller:
    """Controller settings for a :class:`Plant`: the keys of `controller:` as keywords, the
    other sections (`actuator:`, `sensors:`, `robustness:`, `campaign:`, `units:`, `tunable:`,
    `simulation:`, whose `t_final` the argument of that name sets unless given there) as
    mappings written as in YAML (docs/spec.md). :meth:`from_yaml` reads a spec file instead."""

    def __init__(
        self,
        plant: Plant,
        reference: Callable[[ca.SX], ca.SX] | str,
        t_final: float = 20.0,
        *,
        actuator: Mapping | None = None,
        sensors: Mapping | None = None,
        robustness: Mapping | None = None,
        campaign: Mapping | None = None,
        units: Mapping[str, str] | None = None,
        simulation: Mapping | None = None,
        tunable: Sequence[str] | Mapping | None = None,
        **settings,
    ):
        if not isinstance(plant, Plant):
            raise FxtError(f"Controller: expected a fxtgen.Plant, got {_kind(plant)}")
        self.plant: Plant | None = plant  # None: from_yaml (the spec is the whole problem)
        self.reference: Callable[[ca.SX], ca.SX] | str | None = reference
        self.t_final = t_final
        self.settings, self.simulation = settings, dict(simulation or {})
        self.sections = {
            k: v
            for k, v in (
                ("actuator", actuator),
                ("sensors", sensors),
                ("robustness", robustness),
                ("campaign", campaign),
                ("units", units),
                ("tunable", tunable),
            )
            if v is not None
        }
        self._spec: Spec | None = None
        self._source = f"<python: {plant.name}>"

    @classmethod
    def from_yaml(cls, path: str | Path) -> Controller:
        """The controller of a spec file (what every CLI command reads); ``plant`` is None,
        the spec is the whole problem."""
        ctrl = cls.__new__(cls)
        ctrl.plant, ctrl.reference, ctrl.settings, ctrl.sections = None, None, {}, {}
        ctrl.simulation = {}
        ctrl._spec = load_spec(path)
        ctrl._source = Path(path).name
        ctrl.t_final = float(ctrl._spec.simulation.t_final)
        return ctrl

    @property
    def spec(self) -> Spec:
        if self._spec is not None:
            return self._spec
        assert self.plant is not None  # only from_yaml leaves it out, with its _spec
        data = self.plant.spec_data()
        data["reference"] = self._reference(self.plant, self.plant.symbols())
        data["controller"] = _plain(dict(self.settings), "controller")
        data["simulation"] = {"t_final": self.t_final, **_plain(self.simulation, "simulation")}
        data["simulation"]["t_final"] = _plain(data["simulation"]["t_final"], "t_final")
        for key, value in self.sections.items():
            data[key] = _plain(value, key)
        return spec_from_dict(data, source=self._source)

    def _reference(self, plant: Plant, syms: dict[str, ca.SX]):
        if isinstance(self.reference, str):
            return self.reference
        if not callable(self.reference):
            raise FxtError(
                f"Controller.reference: expected a function of t returning SX, or a spec "
                f"expression (string), got {_kind(self.reference)}"
            )
        t = syms["t"]
        allowed = {"t": t, **{k: v for k, v in syms.items() if k in plant.parameters}}
        value = _expression(self.reference(t), "Controller.reference(t)", allowed)
        return _from_sx([value], syms, "Controller.reference")[0]

    @property
    def source(self) -> str:
        return self._source

    def prepare(self, *, nominal: bool = False, adaptation: bool = True):
        """spec -> analysis -> law (fxtgen.pipeline), as every command starts."""
        from fxtgen.pipeline import prepare_spec

        return prepare_spec(self.spec, nominal=nominal, adaptation=adaptation)

    def analyze(self) -> Analysis:
        return self.prepare().analysis

    def derive(self) -> Law:
        return self.prepare().law

    def check(self) -> CheckReport:
        """What `fxtgen check` reports (without the sample-time margins); a spec mistake
        raises :class:`fxtgen.errors.SpecError`."""
        an = self.analyze()
        ch = an.chain
        return CheckReport(
            name=ch.name,
            states=tuple(ch.plant_states),
            input=ch.input,
            law=ch.law,
            N=ch.N,
            mode=ch.mode,
            steps=step_rows(an),
            bounds=dict(an.bounds),
            warnings=list(an.warnings),
            analysis=an,
        )

    def simulate(
        self,
        t_final: float | None = None,
        *,
        model: str = "true",
        mode: str = "sampled",
        adaptation: bool = True,
        noise: float | Sequence[float] | None = None,
        seed: int = 0,
        saturation: float | None = None,
        engine: str = "c",
    ) -> Simulation:
        """The closed loop (`fxtgen simulate`): ``model`` "true" (the plant's true_dynamics,
        if given) or "nominal"; sensor ``noise`` (std, one value or one per state, seeded by
        ``seed``) and input ``saturation`` (|u| clipped) as in the robustness battery
        (:class:`fxtgen.sim.closed_loop.Conditions`); ``engine`` "c" (the generated C) or
        "casadi". ``warnings``: what `fxtgen simulate` warns about (chatter, theta at its
        cap, a state leaving the box)."""
        from fxtgen.report.metrics import box_warnings, metrics, run_warnings
        from fxtgen.sim.closed_loop import Conditions, simulate

        for name, value, valid in (
            ("model", model, ("true", "nominal")),
            ("mode", mode, ("sampled", "continuous")),
            ("engine", engine, ("c", "casadi")),
        ):
            if value not in valid:
                raise FxtError(
                    f"simulate: {name} must be {' or '.join(map(repr, valid))}, not {value!r}"
                )
        if saturation is not None and not (
            isinstance(saturation, numbers.Real) and math.isfinite(saturation) and saturation > 0
        ):
            raise FxtError(f"simulate: saturation is a level > 0 (|u| clipped), got {saturation!r}")
        _, an, law = self.prepare(nominal=model == "nominal", adaptation=adaptation)
        n = law.chain.n
        if noise is not None:
            values = _plain(noise, "noise")
            values = values if isinstance(values, list) else [values] * n
            if len(values) != n or not all(isinstance(v, numbers.Real) for v in values):
                raise FxtError(f"simulate: noise needs 1 or {n} numbers, got {noise!r}")
            noise = tuple(float(v) for v in values)
            if not all(math.isfinite(v) and v >= 0 for v in noise):
                raise FxtError(
                    f"simulate: noise needs finite standard deviations >= 0, got {noise}"
                )
        conditions = Conditions(noise=noise, seed=seed, u_limit=saturation)
        controller = None
        if engine == "c":
            from fxtgen.codegen.loader import build_temporary

            controller = build_temporary(law, "double", self.source).Controller()
        traj = simulate(
            law,
            t_final=t_final,
            mode=mode,
            bounds=an.bounds,
            controller=controller,
            conditions=conditions,
        )
        m = metrics(traj)
        return Simulation(traj, m, [*box_warnings(m), *run_warnings(traj)])

    def verify(
        self,
        precision: str = "double",
        points: int = 1000,
        t_final: float | None = None,
        full: bool = False,
    ) -> Verification:
        """The generated C against the numpy reference (`fxtgen verify`, docs/verification.md)."""
        from fxtgen.evaluate.verify import verify

        rows = verify(
            self.derive(),
            self.source,
            precision=precision,
            points=points,
            t_final=t_final,
            full=full,
            spec=self.spec,
        )
        return Verification(rows, all(r["pass"] for r in rows))

    def robustness(
        self, cases: Sequence[str] | None = None, law: str = "fxt", margin: bool = False
    ) -> Robustness:
        """The robustness battery (`fxtgen robustness`, docs/robustness.md) for ``law`` "fxt",
        "blf" or "both"; ``margin``: also the sample-time margins (slow)."""
        from fxtgen.evaluate.robustness import battery, row_warnings

        if law not in ("fxt", "blf", "both"):
            raise FxtError(f"robustness: law must be 'fxt', 'blf' or 'both', not {law!r}")
        laws = ["fxt", "blf"] if law == "both" else [law]
        data = battery(
            self.spec, laws, self.source, cases=list(cases) if cases else None, margin=margin
        )
        return Robustness(
            rows={k: v["rows"] for k, v in data["laws"].items()},
            margins={k: v.get("margins", []) for k, v in data["laws"].items()},
            warnings=row_warnings(data),
            data=data,
        )

    def campaign(
        self,
        samples: int | None = None,
        *,
        vary: Mapping[str, str] | Sequence[str] = (),
        seed: int | None = None,
        model: str | None = None,
        t_final: float | None = None,
        substeps: int | None = None,
        workers: int | None = 0,
        out: str | Path | None = None,
    ) -> CampaignResult:
        """Monte-Carlo closed loops in C (`fxtgen campaign`, docs/campaign.md): the spec's
        `campaign:` section overridden by the arguments (``vary``: {name: law} or
        "NAME=LAW" strings); ``workers`` 0 runs in this process, None on a local Dask
        cluster; ``out``: also write the results folder as the CLI does."""
        from fxtgen.evaluate.campaign import (
            Campaign,
            campaign_files,
            check_out,
            run_campaign,
            write_campaign,
        )

        flags = [f"{k}={v}" for k, v in vary.items()] if isinstance(vary, Mapping) else list(vary)
        spec, _, law = self.prepare()
        cfg = Campaign.from_spec(
            spec,
            samples=samples,
            seed=seed,
            vary=flags,
            model=model,
            t_final=t_final,
            substeps=substeps,
        )
        if out is not None:
            check_out(Path(out))
        result = run_campaign(spec, law, self.source, cfg, workers=workers)
        if out is not None:
            write_campaign(Path(out), campaign_files(spec, cfg, result))
        return CampaignResult(result.columns, result.summary, None if out is None else Path(out))

    def build(
        self,
        directory: str | Path = "generated",
        precision: str = "double",
        compile_lib: bool = True,
    ) -> Path:
        """Generate (and compile) the controller into ``directory/<name>/`` (`fxtgen build`)."""
        from fxtgen.codegen.build import Codegen, write_atomically

        law = self.derive()
        gen = Codegen(law, precision, self.source)
        return write_atomically(
            gen.render(), Path(directory) / law.chain.name, compile_lib, law.chain.name, measure=gen
        )

    def fmu(self, directory: str | Path = ".", plant: bool = True, fmi: str = "2") -> list[Path]:
        """``<name>.fmu`` (and ``<name>_plant.fmu``) in ``directory`` (`fxtgen fmu`); ``fmi``:
        "2", "3" (``<name>_fmi3.fmu``, ..) or "both"."""
        from fxtgen.targets.fmu import export, standards_of

        standards = standards_of(fmi)
        return list(export(self.derive(), Path(directory), self.source, plant, standards=standards))


@dataclass(frozen=True)
class CheckReport:
    """:meth:`Controller.check`: the chain, the step table, the settling-time bounds
    (paper eq. 63 and exact coupling; empty for an asymptotic law) and the warnings."""

    name: str
    states: tuple[str, ...]
    input: str
    law: str
    N: int
    mode: str
    steps: list[dict]
    bounds: dict[str, float]
    warnings: list[str]
    analysis: Analysis


@dataclass(frozen=True)
class Simulation:
    """:meth:`Controller.simulate`: the trajectory, its metrics
    (fxtgen.report.metrics.metrics, what `--json` writes) and the warnings."""

    trajectory: Trajectory
    metrics: dict
    warnings: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class Verification:
    """:meth:`Controller.verify`: one dict per check (check, max_error, tolerance, pass,
    detail) and whether all passed."""

    rows: list[dict]
    passed: bool


@dataclass(frozen=True)
class Robustness:
    """:meth:`Controller.robustness`: per law, its rows (one dict per case, the keys of
    docs/robustness.md) and sample-time margins; the warnings; ``data``: what `--json`
    writes."""

    rows: dict[str, list[dict]]
    margins: dict[str, list[dict]]
    warnings: list[str]
    data: dict

    def held(self, law: str = "fxt") -> int:
        """Rows of ``law`` whose constraint held throughout."""
        return sum(bool(r.get("constraint_held")) for r in self.rows[law])


@dataclass(frozen=True)
class CampaignResult:
    """:meth:`Controller.campaign`: one column per scenario input and metric (the Parquet
    file's), the summary (summary.json) and the folder written (None without ``out``)."""

    columns: dict[str, np.ndarray]
    summary: dict
    directory: Path | None


def step_rows(an: Analysis) -> list[dict]:
    """One row per backstepping step: index, state, next, affine, g_range (min, max of g_i over
    the box), z0 = z_i(0), kb, |z_i(0)| / kb_i."""
    rows = []
    for st, z0 in zip(an.chain.steps, an.z0, strict=True):
        g = an.slopes[st.index - 1] if st.index <= len(an.slopes) else (1.0, 1.0)
        rows.append(
            {
                "index": st.index,
                "state": st.state,
                "next": st.next,
                "affine": st.affine,
                "g_range": (float(g[0]), float(g[1])),
                "z0": float(z0),
                "kb": float(st.kb),
                "z0_over_kb": abs(float(z0)) / st.kb,
            }
        )
    return rows
