"""The Python front door: plants and controllers written with CasADi SX directly.

    import casadi as ca
    from fxtgen import Plant, Controller

    x1, x2, u = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u")
    plant = Plant("robot", states=[x1, x2], input=u,
                  dynamics=[x2, 2 * u - 9.8 * ca.sin(x1)],
                  box={"x1": (-0.5, 0.5), "x2": (-1, 1)}, initial_state=[0, 0])
    ctrl = Controller(plant, reference=lambda t: 0.1 * ca.sin(t), kb="auto")
    ctrl.build("generated")          # same output as `fxtgen build` on the equivalent YAML
    report = ctrl.check()            # what `fxtgen check` prints, as data
    run = ctrl.simulate(t_final=5, noise=1e-4, saturation=5)   # trajectory + metrics
    result = ctrl.verify(points=200)                            # rows + passed

The SX expressions are turned into the spec language's trees and validated by the same code as
a YAML file (:func:`fxtgen.spec.load.spec_from_dict`), so both doors produce the same ``Spec``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca

from fxtgen.analysis.analyze import Analysis
from fxtgen.derive.symbolic import from_sx
from fxtgen.model.problem import Spec
from fxtgen.model.trajectory import Trajectory
from fxtgen.spec.load import spec_from_dict


@dataclass
class Plant:
    """A pure-feedback plant (eq. 1): one SX expression f_i per state, in states and input."""

    name: str
    states: Sequence[ca.SX]
    input: ca.SX
    dynamics: Sequence[ca.SX]
    box: Mapping[str, tuple[float, float]]
    initial_state: Sequence[float]
    true_dynamics: Sequence[ca.SX] | None = None  # true plant for simulation (may use t)
    t: ca.SX = field(default_factory=lambda: ca.SX.sym("t"))

    def symbols(self) -> dict[str, ca.SX]:
        out = {s.name(): s for s in self.states}
        out[self.input.name()] = self.input
        out["t"] = self.t
        return out


@dataclass
class Controller:
    """Controller settings for a :class:`Plant` (keys as under `controller:` in YAML;
    ``sensors`` as the `sensors:` section, e.g. {"noise": 1e-3})."""

    plant: Plant
    reference: Callable[[ca.SX], ca.SX] | str
    settings: dict = field(default_factory=dict)
    t_final: float = 20.0
    sensors: Mapping | None = None

    def __init__(
        self,
        plant: Plant,
        reference,
        t_final: float = 20.0,
        sensors: Mapping | None = None,
        **settings,
    ):
        self.plant, self.reference, self.t_final, self.settings = (
            plant,
            reference,
            t_final,
            settings,
        )
        self.sensors = sensors

    @property
    def spec(self) -> Spec:
        p = self.plant
        syms = p.symbols()
        names = [s.name() for s in p.states]
        dyn = from_sx(list(p.dynamics), syms)
        ref = (
            self.reference
            if isinstance(self.reference, str)
            else from_sx([self.reference(p.t)], syms)[0]
        )
        data = {
            "name": p.name,
            "states": names,
            "input": p.input.name(),
            "dynamics": dict(zip(names, dyn, strict=True)),
            "reference": ref,
            "initial_state": list(p.initial_state),
            "box": {k: list(v) for k, v in p.box.items()},
            "controller": dict(self.settings),
            "simulation": {"t_final": self.t_final},
        }
        if self.sensors is not None:
            data["sensors"] = dict(self.sensors)
        if p.true_dynamics is not None:
            data["plant"] = dict(zip(names, from_sx(list(p.true_dynamics), syms), strict=True))
        return spec_from_dict(data, source=f"<python: {p.name}>")

    @property
    def source(self) -> str:
        return f"<python: {self.plant.name}>"

    def analyze(self) -> Analysis:
        from fxtgen.analysis.analyze import analyze

        return analyze(self.spec)

    def derive(self):
        return self.analyze().law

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
        "casadi"."""
        from fxtgen.pipeline import prepare_spec
        from fxtgen.report.metrics import metrics
        from fxtgen.sim.closed_loop import Conditions, simulate

        if model not in ("true", "nominal"):
            raise ValueError(f"model must be 'true' or 'nominal', not {model!r}")
        if engine not in ("c", "casadi"):
            raise ValueError(f"engine must be 'c' or 'casadi', not {engine!r}")
        _, an, law = prepare_spec(self.spec, nominal=model == "nominal", adaptation=adaptation)
        n = len(self.plant.states)
        if noise is not None:
            noise = tuple(float(v) for v in (noise if isinstance(noise, Sequence) else [noise] * n))
            if len(noise) != n:
                raise ValueError(f"noise needs 1 or {n} values, not {len(noise)}")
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
        return Simulation(traj, metrics(traj))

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
    ) -> dict:
        """The robustness battery (`fxtgen robustness`, docs/robustness.md) for one law family
        (``law``: "fxt", "blf"); its JSON-ready result. ``margin``: also the sample-time
        margins (slow)."""
        from fxtgen.evaluate.robustness import battery

        return battery(
            self.spec, [law], self.source, cases=list(cases) if cases else None, margin=margin
        )

    def build(
        self,
        directory: str | Path = "generated",
        precision: str = "double",
        compile_lib: bool = True,
    ) -> Path:
        """Generate (and compile) the controller into ``directory/<name>/``."""
        from fxtgen.codegen.build import Codegen, write_atomically

        law = self.derive()
        gen = Codegen(law, precision, self.source)
        return write_atomically(
            gen.render(), Path(directory) / law.chain.name, compile_lib, law.chain.name, measure=gen
        )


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
    """:meth:`Controller.simulate`: the trajectory and its metrics
    (fxtgen.report.metrics.metrics)."""

    trajectory: Trajectory
    metrics: dict


@dataclass(frozen=True)
class Verification:
    """:meth:`Controller.verify`: one dict per check (check, max_error, tolerance, pass,
    detail) and whether all passed."""

    rows: list[dict]
    passed: bool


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
