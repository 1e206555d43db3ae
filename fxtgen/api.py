"""The Python front door: plants and controllers written with CasADi SX directly.

    import casadi as ca
    from fxtgen import Plant, Controller

    x1, x2, u = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u")
    plant = Plant("robot", states=[x1, x2], input=u,
                  dynamics=[x2, 2 * u - 9.8 * ca.sin(x1)],
                  box={"x1": (-0.5, 0.5), "x2": (-1, 1)}, initial_state=[0, 0])
    ctrl = Controller(plant, reference=lambda t: 0.1 * ca.sin(t), kb="auto")
    ctrl.build("generated")          # same output as `fxtgen build` on the equivalent YAML

The SX expressions are turned into the spec language's trees and validated by the same code as
a YAML file (:func:`fxtgen.spec.spec_from_dict`), so both doors produce the same ``Spec``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca

from .problem import Spec
from .spec import spec_from_dict
from .symbolic import from_sx


@dataclass
class Plant:
    """A pure-feedback plant (eq. 1): one SX expression f_i per state, in states and input."""

    name: str
    states: Sequence[ca.SX]
    input: ca.SX
    dynamics: Sequence[ca.SX]
    box: Mapping[str, tuple[float, float]]
    initial_state: Sequence[float]
    true_dynamics: Sequence[ca.SX] | None = None   # true plant for simulation (may use t)
    t: ca.SX = field(default_factory=lambda: ca.SX.sym("t"))

    def symbols(self) -> dict[str, ca.SX]:
        out = {s.name(): s for s in self.states}
        out[self.input.name()] = self.input
        out["t"] = self.t
        return out


@dataclass
class Controller:
    """Controller settings for a :class:`Plant` (keys as under `controller:` in YAML)."""

    plant: Plant
    reference: Callable[[ca.SX], ca.SX] | str
    settings: dict = field(default_factory=dict)
    t_final: float = 20.0

    def __init__(self, plant: Plant, reference, t_final: float = 20.0, **settings):
        self.plant, self.reference, self.t_final, self.settings = (plant, reference, t_final,
                                                                   settings)

    @property
    def spec(self) -> Spec:
        p = self.plant
        syms = p.symbols()
        names = [s.name() for s in p.states]
        dyn = from_sx(list(p.dynamics), syms)
        ref = self.reference if isinstance(self.reference, str) else \
            from_sx([self.reference(p.t)], syms)[0]
        data = {"name": p.name, "states": names, "input": p.input.name(),
                "dynamics": dict(zip(names, dyn, strict=True)), "reference": ref,
                "initial_state": list(p.initial_state),
                "box": {k: list(v) for k, v in p.box.items()},
                "controller": dict(self.settings), "simulation": {"t_final": self.t_final}}
        if p.true_dynamics is not None:
            data["plant"] = dict(zip(names, from_sx(list(p.true_dynamics), syms), strict=True))
        return spec_from_dict(data, source=f"<python: {p.name}>")

    def analyze(self):
        from .analysis import analyze

        return analyze(self.spec)

    def derive(self):
        return self.analyze().law

    def build(self, directory: str | Path = "generated", precision: str = "double",
              compile_lib: bool = True) -> Path:
        """Generate (and compile) the controller into ``directory/<name>/``."""
        from .codegen import Codegen, write_atomically

        law = self.derive()
        return write_atomically(Codegen(law, precision, f"<python: {self.plant.name}>").render(),
                                Path(directory) / law.chain.name, compile_lib, law.chain.name)
