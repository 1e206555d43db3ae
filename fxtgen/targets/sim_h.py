"""The closed-loop simulator at any sample time h, for the sample-time margin's bisection.

The generated controller takes h from its header (``<NAME>_SAMPLE_TIME``), so a loop at another
h needs the C built at that h: a compile per h (paper example 0.9-1.3 s CPU, three-mass ~4 s)
where the loop itself takes milliseconds. Here the controller and the simulator
(:mod:`fxtgen.targets.sim`) are compiled once into objects with h an external constant
``<name>_sample_time`` (the header's ``<NAME>_SAMPLE_TIME`` names it; nothing else of the C
changes), and each h is one link of those objects with a one-line file defining the constant
(~30 ms). Each linked library is an entry of the shared simulator cache
(:mod:`fxtgen.targets.sim_cache`: private, verified by sha256, keyed by the sources and the
one-line file), so a second `check` of the same spec loads its margin's libraries without
compiling; the objects are compiled on the first miss only, once per process
(:func:`fxtgen.targets.sim.compile_sim`, shared with the battery's rows). The constant is
read-only and per library, so loops at different h never share state; the same arithmetic runs
as in the C built at that h (tests/targets/test_sim_h.py compares them bit for bit).
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np

from fxtgen.derive.law import Law
from fxtgen.model.expr import Expr
from fxtgen.model.problem import Spec
from fxtgen.targets import sim_cache
from fxtgen.targets.sim import MODELS, Sources, compile_sim
from fxtgen.targets.sim_codegen import SimCodegen


class LinkTimeCodegen(SimCodegen):
    """The simulator's files with ``<NAME>_SAMPLE_TIME`` the external constant
    ``<name>_sample_time`` (templates/controller.h.j2, ``link_time_h``)."""

    def context(self) -> dict:
        return {**super().context(), "link_time_h": True}


def sample_time_source(name: str, h: float) -> str:
    """The one-line C file defining the sample time h of a library."""
    return (
        f'#include "{name}.h"\n'
        f"/* the sample time of this library (fxtgen.targets.sim_h) */\n"
        f"const double {name}_sample_time = {h!r};\n"
    )


def link_time_sources(
    law: Law, spec: Spec, spec_file: str = "<python>", disturbance: Expr | None = None
) -> Sources:
    """:func:`fxtgen.targets.sim.sources` with the sample time ``law.chain.sample_time`` a
    link-time constant: simulators of one law at several h (a battery's rows) share the
    compile of the controller and of the loop, each h one link."""
    name = law.chain.name
    files = LinkTimeCodegen(law, spec, spec_file, disturbance).render()
    return Sources(
        name, {**files, "sample_time.c": sample_time_source(name, law.chain.sample_time)}
    )


class SampleTimes:
    """One law's closed loop in C at any sample time: ``run(h, scenarios)`` -> metrics (the
    structured arrays of :class:`fxtgen.targets.sim.Engine`)."""

    def __init__(self, law: Law, spec: Spec, spec_file: str = "<python>"):
        self.name = law.chain.name
        files = LinkTimeCodegen(law, spec, spec_file).render()
        self.files = {
            f: files[f] for f in (f"{self.name}{ext}" for ext in (".c", ".h", "_sim.c", "_sim.h"))
        }
        self.module = ModuleType(f"fxtgen_sim_h_{self.name}")  # the binding rendered here
        code = compile(files[f"{self.name}_sim.py"], f"<{self.name}_sim.py>", "exec")
        exec(code, self.module.__dict__)
        self._sims: dict[float, Any] = {}  # h -> Simulator of the generated module

    def scenarios(self, count: int, model: str = "true") -> np.ndarray:
        """``count`` scenarios at the spec's defaults on ``model`` ("true" or "nominal")."""
        return self.module.Simulator.scenarios(count, MODELS[model])

    def run(self, h: float, scenarios: np.ndarray) -> np.ndarray:
        """Metrics of every scenario with the controller and the loop at sample time h."""
        if h not in self._sims:
            src = Sources(
                self.name, {**self.files, "sample_time.c": sample_time_source(self.name, h)}
            )
            lib = sim_cache.library(src.key, self.name, src.files, compile_sim)
            self._sims[h] = self.module.Simulator(lib)
        return self._sims[h].run(scenarios)
