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
compiling; the objects are compiled, on the first miss only, in a private temporary folder of
this process (removed with the :class:`SampleTimes`). The constant is
read-only and per library, so loops at different h never share state; the same arithmetic runs
as in the C built at that h (tests/targets/test_sim_h.py compares them bit for bit).
"""

from __future__ import annotations

import subprocess
import tempfile
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from fxtgen.codegen.build import STRICT_FLAGS, BuildError, _compiler
from fxtgen.derive.law import Law
from fxtgen.model.problem import Spec
from fxtgen.targets import sim_cache
from fxtgen.targets.sim import MODELS, SimCodegen, Sources


class LinkTimeCodegen(SimCodegen):
    """The simulator's files with ``<NAME>_SAMPLE_TIME`` the external constant
    ``<name>_sample_time`` (templates/controller.h.j2, ``link_time_h``)."""

    def context(self) -> dict:
        return {**super().context(), "link_time_h": True}


#: the objects' optimisation: gcc -O1 runs these loops as fast as -O2 for 70 % of the compile
#: (paper example: objects 1.3 -> 0.9 s CPU; the same metrics bit for bit)
OPT = "-O1"


def compile_objects(directory: Path, name: str) -> None:
    """``<name>.o`` and ``<name>_sim.o`` (position independent) in ``directory``."""
    cmd = [_compiler(None), *STRICT_FLAGS, OPT, "-fPIC", "-c", f"{name}.c", f"{name}_sim.c"]
    proc = subprocess.run(cmd, cwd=directory, capture_output=True, text=True)
    if proc.returncode != 0:
        raise BuildError(f"compiling {name}.c failed ({' '.join(cmd)}):\n{proc.stderr}")


def sample_time_source(name: str, h: float) -> str:
    """The one-line C file defining the sample time h of a library."""
    return (
        f'#include "{name}.h"\n'
        f"/* the sample time of this library (fxtgen.targets.sim_h) */\n"
        f"const double {name}_sample_time = {h!r};\n"
    )


def link_at(objects: Path, directory: Path, name: str) -> Path:
    """``lib<name>_sim.so`` in ``directory``: the objects of ``objects`` with
    ``directory/sample_time.c`` (one link per h)."""
    lib = directory / f"lib{name}_sim.so"
    cmd = [
        _compiler(None),
        *STRICT_FLAGS,
        "-I.",
        "-fPIC",
        "-shared",
        "-Wl,-Bsymbolic",
        "-o",
        lib.name,
        str(objects / f"{name}.o"),
        str(objects / f"{name}_sim.o"),
        "sample_time.c",
        "-lm",
    ]
    proc = subprocess.run(cmd, cwd=directory, capture_output=True, text=True)
    if proc.returncode != 0:
        raise BuildError(f"linking {lib.name} failed ({' '.join(cmd)}):\n{proc.stderr}")
    return lib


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
        self._objects: tempfile.TemporaryDirectory | None = None  # compiled on the first miss
        self._sims: dict[float, Any] = {}  # h -> Simulator of the generated module

    def _link(self, directory: Path, name: str) -> Path:
        """The cache's build of one entry: the objects (compiled once, privately), linked with
        the entry's sample_time.c."""
        if self._objects is None:
            self._objects = tempfile.TemporaryDirectory(prefix="fxtgen-sim-h-")  # 0700
            for fname, text in self.files.items():
                (Path(self._objects.name) / fname).write_text(text)
            compile_objects(Path(self._objects.name), name)
        return link_at(Path(self._objects.name), directory, name)

    def scenarios(self, count: int, model: str = "true") -> np.ndarray:
        """``count`` scenarios at the spec's defaults on ``model`` ("true" or "nominal")."""
        return self.module.Simulator.scenarios(count, MODELS[model])

    def run(self, h: float, scenarios: np.ndarray) -> np.ndarray:
        """Metrics of every scenario with the controller and the loop at sample time h."""
        if h not in self._sims:
            src = Sources(
                self.name, {**self.files, "sample_time.c": sample_time_source(self.name, h)}
            )
            lib = sim_cache.library(src.key, self.name, src.files, self._link)
            self._sims[h] = self.module.Simulator(lib)
        return self._sims[h].run(scenarios)
