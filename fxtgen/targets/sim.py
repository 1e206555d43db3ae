"""The closed-loop simulator target: ``<name>_sim.c/.h/.py`` beside the controller.

The true plant, the nominal model and y_d(t) are printed to C beside the controller
(:mod:`fxtgen.targets.sim_codegen`); ``templates/sim.c.j2`` closes the loop around the
generated ``<name>_step``: RK4 with the input held over each sample (substeps configurable),
measurement noise from a seeded xoshiro256** generator, sample-time jitter, input saturation
and an input disturbance, all per scenario, and the figures of merit of
:func:`fxtgen.report.metrics.metrics` computed on the fly. ``lib<name>_sim.so`` links
``<name>_sim.c`` with ``<name>.c``; the firmware library never sees the simulator. Loading a
compiled simulator (:meth:`Engine.from_sources`, what a campaign's Dask workers do) imports
numpy and the binding only: the code generator and CasADi are imported when a simulator is
rendered or compiled.

:class:`Engine` is the Python API (what ``fxtgen campaign`` and the robustness tools use)::

    eng = Engine.build(law, spec)          # render, compile (cached by content), load
    sc = eng.scenarios(1000)               # structured array: spec defaults, true plant
    sc["x0"][:, 0] = np.linspace(-1, 1, 1000)
    m = eng.run(sc)                        # structured array of metrics, one row per scenario
    traj, m0 = eng.trajectory(sc[0])       # one run with every sample (a Trajectory)
"""

from __future__ import annotations

import hashlib
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from fxtgen import progress
from fxtgen.codegen.loader import import_file
from fxtgen.model.status import STATUS_TEXT
from fxtgen.model.trajectory import RunContext, Trajectory
from fxtgen.targets import sim_cache

if TYPE_CHECKING:
    from fxtgen.derive.law import Law
    from fxtgen.model.expr import Expr
    from fxtgen.model.problem import Spec

MODELS = {"true": 0, "nominal": 1}

#: the simulator's optimisation (the last -O on gcc's command line wins): as fast a loop as
#: -O2 for a fraction of the compile, which a battery of a dozen builds pays each time
#: (measured, gcc 12: paper example compile 1.26 -> 0.89 s CPU, 20 s loop 33 -> 30 ms;
#: three-mass 7.4 -> 4.1 s, 123 -> 94 ms; the same bits)
SIM_OPT = "-O1"


#: the objects this process compiled, by the sha256 of the code each includes (a battery's rows
#: whose simulators differ only in the loop or only in a link-time h share one compile of the
#: controller, and law variants whose headers differ only in comments one of the loop), in a
#: private temporary folder removed at exit
_OBJECTS: dict[str, Path] = {}
_OBJECT_DIR: list[tempfile.TemporaryDirectory] = []


#: a string or character literal (kept), a block comment, a line comment
_TOKENS = re.compile(r'"(?:\\.|[^"\\\n])*"|\'(?:\\.|[^\'\\\n])*\'|/\*.*?\*/|//[^\n]*', re.DOTALL)


def code_of(text: str) -> str:
    """C ``text`` with every comment replaced by one space: two files equal here compile to
    the same object (the battery's law variants print their gains into the header's comments,
    which the loop includes; no debug information is compiled in, so lines may move). ``text``
    itself where a comment holds what gcc warns about (``/*`` inside a block comment, a line
    comment continued by a backslash) or does not end, or where ``__LINE__`` is used."""
    warned = False

    def blank(m: re.Match) -> str:
        nonlocal warned
        token = m.group()
        if token.startswith("/*"):
            warned = warned or "/*" in token[2:-2]
            return " "
        if token.startswith("//"):
            warned = warned or token.endswith("\\")
            return " "
        return token

    code = _TOKENS.sub(blank, text)
    return text if warned or "/*" in code or "__LINE__" in code else code


def compile_object(directory: Path, source: str, headers: tuple[str, ...]) -> Path:
    """``source`` of ``directory`` compiled (position independent, :data:`SIM_OPT`) once per
    process and code (:func:`code_of`) of it and ``headers``."""
    h = hashlib.sha256()
    for fname in (source, *headers):
        code = code_of((directory / fname).read_text())
        h.update(fname.encode() + b"\0" + code.encode() + b"\0")
    key = h.hexdigest()
    if key not in _OBJECTS:
        from fxtgen.codegen.build import STRICT_FLAGS, BuildError, _compiler

        if not _OBJECT_DIR:
            _OBJECT_DIR.append(tempfile.TemporaryDirectory(prefix="fxtgen-objects-"))  # 0700
        folder = Path(_OBJECT_DIR[0].name) / key[:20]
        folder.mkdir()
        for fname in (source, *headers):
            shutil.copyfile(directory / fname, folder / fname)
        cmd = [_compiler(None), *STRICT_FLAGS, SIM_OPT, "-fPIC", "-c", source]
        with progress.stage(f"compile {source} ({SIM_OPT})"):
            proc = subprocess.run(cmd, cwd=folder, capture_output=True, text=True)
        if proc.returncode != 0:
            raise BuildError(f"compiling {source} failed ({' '.join(cmd)}):\n{proc.stderr}")
        _OBJECTS[key] = folder / (Path(source).stem + ".o")
    return _OBJECTS[key]


def compile_sim(directory: Path, name: str) -> Path:
    """``lib<name>_sim.so`` from ``<name>.c`` and ``<name>_sim.c`` in ``directory``, and its
    ``sample_time.c`` when the sample time is a link-time constant
    (:mod:`fxtgen.targets.sim_h`): each object compiled once per process and content
    (:func:`compile_object`; the same bytes as one command), then linked; a simulator large
    enough for gcc's parallel LTO (:func:`fxtgen.codegen.build.compile_plan`) in one command."""
    from fxtgen.codegen.build import (
        STRICT_FLAGS,
        BuildError,
        _compiler,
        compile_plan,
        compile_shared,
    )

    with open(directory / f"{name}_sim.c", "rb") as f:
        if compile_plan(sum(1 for _ in f))[1] > 1:
            return compile_shared(directory, f"{name}_sim", extra=(f"{name}.c", SIM_OPT))
    objects = [
        compile_object(directory, f"{name}_sim.c", (f"{name}_sim.h", f"{name}.h")),
        compile_object(directory, f"{name}.c", (f"{name}.h",)),
    ]
    h = ["sample_time.c", "-Wl,-Bsymbolic"] if (directory / "sample_time.c").exists() else []
    lib = directory / f"lib{name}_sim.so"
    cmd = [_compiler(None), *STRICT_FLAGS, "-I.", "-fPIC", "-shared", "-o", lib.name]
    cmd += [*map(str, objects), *h, "-lm"]
    proc = subprocess.run(cmd, cwd=directory, capture_output=True, text=True)
    if proc.returncode != 0:
        raise BuildError(f"linking {lib.name} failed ({' '.join(cmd)}):\n{proc.stderr}")
    return lib


@dataclass(frozen=True)
class Sources:
    """The rendered files of one simulator, keyed by their content hash: what a Dask worker
    needs to compile and load its own copy."""

    name: str
    files: dict[str, str]

    @property
    def key(self) -> str:
        h = hashlib.sha256()
        for fname in sorted(self.files):
            h.update(fname.encode() + b"\0" + self.files[fname].encode() + b"\0")
        return h.hexdigest()[:20]


def load_module(directory: Path, name: str) -> ModuleType:
    """Import ``<name>_sim.py`` of a build directory (the user's own ``fxtgen build --sim``;
    fxtgen's own runs never import from a folder, see :mod:`fxtgen.targets.sim_cache`)."""
    return import_file(directory / f"{name}_sim.py", f"fxtgen_sim_{name}_{directory.name}")


def sources(
    law: Law, spec: Spec, spec_file: str = "<python>", disturbance: Expr | None = None
) -> Sources:
    """The rendered simulator of ``law`` (not compiled: :meth:`Engine.from_sources` does that)."""
    from fxtgen.targets.sim_codegen import SimCodegen

    return Sources(law.chain.name, SimCodegen(law, spec, spec_file, disturbance).render())


_ENGINES: dict[str, Engine] = {}


class Engine:
    """One compiled closed-loop simulator (see the module docstring)."""

    def __init__(self, module: ModuleType, sources: Sources | None = None, sim=None):
        self.module = module
        self.sim = module.Simulator() if sim is None else sim
        self.sources = sources
        self.context = RunContext()  # what the figures say about its runs (set by build)

    @classmethod
    def build(
        cls, law: Law, spec: Spec, spec_file: str = "<python>", disturbance: Expr | None = None
    ) -> Engine:
        engine = cls.from_sources(sources(law, spec, spec_file, disturbance))
        from fxtgen.sim.closed_loop import run_context

        engine.context = run_context(law.chain)
        return engine

    @staticmethod
    def compile(src: Sources) -> None:
        """Build ``src``'s cache entry (:mod:`fxtgen.targets.sim_cache`) without loading it:
        local workers then only load it, and the objects stay shared in this process."""
        sim_cache.library(src.key, src.name, src.files, compile_sim)

    @classmethod
    def from_sources(cls, src: Sources) -> Engine:
        """Compile (once per machine and content, :mod:`fxtgen.targets.sim_cache`) and load;
        cached per process."""
        if src.key not in _ENGINES:
            module, sim = sim_cache.load(src.key, src.name, src.files, compile_sim)
            _ENGINES[src.key] = cls(module, src, sim)
        return _ENGINES[src.key]

    @property
    def name(self) -> str:
        return self.module.NAME

    def scenarios(self, count: int, model: str = "true") -> np.ndarray:
        """``count`` scenarios at the spec's defaults on ``model`` ("true" or "nominal")."""
        return self.sim.scenarios(count, MODELS[model])

    def run(self, scenarios: np.ndarray) -> np.ndarray:
        """Metrics of every scenario (one C call; the GIL is released while it runs)."""
        return self.sim.run(scenarios)

    def _context(self, scenario, context: RunContext | None) -> RunContext:
        """The run's context (``context``, else the engine's): the simulated model is the
        scenario's (a spec without `plant:` has only the nominal one)."""
        context = context or self.context
        if int(scenario["model"]) == MODELS["nominal"]:
            return replace(context, plant="nominal model")
        return context

    def kb_of(self, scenario) -> np.ndarray:
        """kb_1..kb_N of a scenario: the spec's, or its run-time parameters' (`tunable: [kb]`)."""
        mod = self.module
        kb = np.array(mod.KB, dtype=float)
        names = list(getattr(mod, "CONTROLLER_PARAMETERS", {}))
        for i in range(mod.N):
            if f"kb_{i + 1}" in names:
                kb[i] = float(np.asarray(scenario)["params"][names.index(f"kb_{i + 1}")])
        return kb

    def trajectory(
        self,
        scenario,
        bounds: dict[str, float] | None = None,
        context: RunContext | None = None,
    ) -> tuple[Trajectory, np.void]:
        """One scenario with every sample: (Trajectory as :func:`fxtgen.sim.closed_loop.simulate`
        records it, the C's metrics); ``context``: what its figures say (default: the
        engine's, from :meth:`build`)."""
        m, rows = self.sim.trajectory(scenario)
        mod = self.module
        nx, n = mod.NX, mod.N
        status = int(m["status"])
        message = None
        if status != 0:  # a fault at sample k, or the plant lost after sample k - 1
            message = (
                f"stopped at t = {int(m['samples']) * mod.SAMPLE_TIME:.4f} s: "
                f"{STATUS_TEXT.get(status, f'status {status}')}"
            )
        elif int(m["violations"]) and not int(np.asarray(scenario)["hold"]):
            # the words of fxtgen.sim.closed_loop for the fallback (a hold run records its
            # faults in the status column instead)
            message = (
                f"constraint violated at t = {float(m['t_violation']):.4f} s "
                f"(|z_i| >= kb_i): fallback output while outside"
            )
        return Trajectory(
            name=mod.NAME,
            state_names=tuple(mod.STATES),
            t=rows[:, 0],
            x=rows[:, 1 : 1 + nx],
            u=rows[:, 1 + nx],
            yd=rows[:, 2 + nx],
            z=rows[:, 3 + nx : 3 + nx + n],
            zeta=rows[:, 3 + nx + n : 3 + nx + 2 * n],
            theta=rows[:, 3 + nx + 2 * n : 3 + nx + 3 * n],
            kb=self.kb_of(scenario),
            settle_eps=mod.SETTLE_EPS,
            bounds=dict(bounds or {}),
            status=rows[:, -1].astype(int),
            box={k: tuple(v) for k, v in mod.BOX.items()},
            message=message,
            context=self._context(scenario, context),
        ), m
