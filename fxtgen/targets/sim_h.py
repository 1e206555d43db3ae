"""The closed-loop simulator at any sample time h, for the sample-time margin's bisection.

The generated controller takes h from its header (``<NAME>_SAMPLE_TIME``), so a loop at another
h needs the C built at that h: a compile per h (paper example 0.9-1.3 s CPU, three-mass ~4 s)
where the loop itself takes milliseconds. Here the controller and the simulator
(:mod:`fxtgen.targets.sim`) are compiled once into objects with h an external constant
``<name>_sample_time`` (the header's ``<NAME>_SAMPLE_TIME`` names it; nothing else of the C
changes), and each h is one link of those objects with a one-line file defining the constant
(~30 ms): ``lib<name>_sim_h<bits>.so`` beside the objects, in a private temporary folder of
this process (removed with the :class:`SampleTimes`; not the shared simulator cache, whose
entries hold one verified library each, :mod:`fxtgen.targets.sim_cache`). The constant is
read-only and per library, so loops at different h never share state; the same arithmetic runs
as in the C built at that h (tests/targets/test_sim_h.py compares them bit for bit).
"""

from __future__ import annotations

import os
import struct
import subprocess
import tempfile
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from fxtgen.codegen.build import STRICT_FLAGS, BuildError, _compiler
from fxtgen.derive.law import Law
from fxtgen.model.problem import Spec
from fxtgen.targets.sim import MODELS, SimCodegen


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


def link_at(directory: Path, name: str, h: float) -> Path:
    """``lib<name>_sim_h<bits>.so``: the objects of ``directory`` with the sample time h
    (linked once per h)."""
    bits = struct.pack(">d", h).hex()
    lib = directory / f"lib{name}_sim_h{bits}.so"
    if lib.exists():
        return lib
    with tempfile.TemporaryDirectory(prefix=f".h{bits}.", dir=directory) as tmp:
        source = Path(tmp) / "sample_time.c"
        source.write_text(
            f'#include "{name}.h"\n'
            f"/* the sample time of this library (fxtgen.targets.sim_h) */\n"
            f"const double {name}_sample_time = {h!r};\n"
        )
        out = Path(tmp) / lib.name
        cmd = [
            _compiler(None),
            *STRICT_FLAGS,
            "-I.",
            "-fPIC",
            "-shared",
            "-Wl,-Bsymbolic",
            "-o",
            str(out),
            f"{name}.o",
            f"{name}_sim.o",
            str(source),
            "-lm",
        ]
        proc = subprocess.run(cmd, cwd=directory, capture_output=True, text=True)
        if proc.returncode != 0:
            raise BuildError(f"linking {lib.name} failed ({' '.join(cmd)}):\n{proc.stderr}")
        os.replace(out, lib)
    return lib


class SampleTimes:
    """One law's closed loop in C at any sample time: ``run(h, scenarios)`` -> metrics (the
    structured arrays of :class:`fxtgen.targets.sim.Engine`)."""

    def __init__(self, law: Law, spec: Spec, spec_file: str = "<python>"):
        name = law.chain.name
        files = LinkTimeCodegen(law, spec, spec_file).render()
        self._folder = tempfile.TemporaryDirectory(prefix="fxtgen-sim-h-")  # 0700
        self.directory = Path(self._folder.name)
        for fname in (f"{name}.c", f"{name}.h", f"{name}_sim.c", f"{name}_sim.h"):
            (self.directory / fname).write_text(files[fname])
        compile_objects(self.directory, name)
        self.module = ModuleType(f"fxtgen_sim_h_{name}")  # the binding rendered here
        exec(compile(files[f"{name}_sim.py"], f"<{name}_sim.py>", "exec"), self.module.__dict__)
        self._sims: dict[float, Any] = {}  # h -> Simulator of the generated module

    def scenarios(self, count: int, model: str = "true") -> np.ndarray:
        """``count`` scenarios at the spec's defaults on ``model`` ("true" or "nominal")."""
        return self.module.Simulator.scenarios(count, MODELS[model])

    def run(self, h: float, scenarios: np.ndarray) -> np.ndarray:
        """Metrics of every scenario with the controller and the loop at sample time h."""
        if h not in self._sims:
            lib = link_at(self.directory, self.module.NAME, h)
            self._sims[h] = self.module.Simulator(str(lib))
        return self._sims[h].run(scenarios)
