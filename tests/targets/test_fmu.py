"""Tests of the FMI 2.0 and FMI 3.0 co-simulation FMUs (fxtgen/targets/fmu.py, templates/fmu/,
docs/fmu.md), run by FMPy, each test for both standards: model descriptions valid, contents
deterministic and rebuildable from the sources, the controller FMU equal to the ctypes
binding, controller + plant FMUs coupled by a master written against FMU2Slave / FMU3Slave
equal to `fxtgen simulate`, and the documented behaviour on a wrong step size, NaN inputs,
reset and FMU state save/restore."""

from __future__ import annotations

import ctypes
import functools
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest
import run_cache
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
)
from fmpy.fmi3 import FMU3Slave
from fmpy.logging import addLoggerProxy
from fmpy.validation import validate_fmu
from specs import analyze_text, spec_text, write_spec
from toolchain import SANITIZE, fmu_build, sanitizer_libs

from fxtgen.cli import main
from fxtgen.codegen.build import Codegen
from fxtgen.codegen.loader import build_temporary
from fxtgen.pipeline import prepare
from fxtgen.sim.closed_loop import plant_rk4, simulate
from fxtgen.targets.fmu import STANDARDS, export

pytestmark = pytest.mark.slow  # FMU builds and FMPy co-simulations

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "paper_example_a.yaml"
T_FINAL = 0.3
#: The 34 functions of FMI 2.0 co-simulation (FMI 2.0.4 standard, sections 2.1 and 4.2).
FMI2_FUNCTIONS = (
    "GetTypesPlatform GetVersion SetDebugLogging Instantiate FreeInstance SetupExperiment "
    "EnterInitializationMode ExitInitializationMode Terminate Reset GetReal GetInteger "
    "GetBoolean GetString SetReal SetInteger SetBoolean SetString GetFMUstate SetFMUstate "
    "FreeFMUstate SerializedFMUstateSize SerializeFMUstate DeSerializeFMUstate "
    "GetDirectionalDerivative SetRealInputDerivatives GetRealOutputDerivatives DoStep "
    "CancelStep GetStatus GetRealStatus GetIntegerStatus GetBooleanStatus GetStringStatus"
).split()
#: The 75 functions of FMI 3.0 (FMI 3.0.1 standard, section 2.3; fmi3Functions.h).
FMI3_FUNCTIONS = (
    "GetVersion SetDebugLogging InstantiateModelExchange InstantiateCoSimulation "
    "InstantiateScheduledExecution FreeInstance EnterInitializationMode ExitInitializationMode "
    "EnterEventMode Terminate Reset "
    + " ".join(
        f"{io}{t}"
        for io in ("Get", "Set")
        for t in (
            "Float32 Float64 Int8 UInt8 Int16 UInt16 Int32 UInt32 Int64 UInt64 Boolean String "
            "Binary Clock"
        ).split()
    )
    + " GetNumberOfVariableDependencies GetVariableDependencies GetFMUState SetFMUState "
    "FreeFMUState SerializedFMUStateSize SerializeFMUState DeserializeFMUState "
    "GetDirectionalDerivative GetAdjointDerivative EnterConfigurationMode "
    "ExitConfigurationMode GetIntervalDecimal GetIntervalFraction GetShiftDecimal "
    "GetShiftFraction SetIntervalDecimal SetIntervalFraction SetShiftDecimal SetShiftFraction "
    "EvaluateDiscreteStates UpdateDiscreteStates EnterContinuousTimeMode "
    "CompletedIntegratorStep SetTime SetContinuousStates GetContinuousStateDerivatives "
    "GetEventIndicators GetContinuousStates GetNominalsOfContinuousStates "
    "GetNumberOfEventIndicators GetNumberOfContinuousStates EnterStepMode "
    "GetOutputDerivatives DoStep ActivateModelPartition"
).split()
FUNCTIONS = {"2": FMI2_FUNCTIONS, "3": FMI3_FUNCTIONS}


@functools.cache
def law_of(spec: Path):
    return prepare(str(spec)).law


@pytest.fixture(scope="module", params=sorted(STANDARDS))
def fmi(request) -> str:
    """The FMI version under test: "2" or "3"."""
    return request.param


@pytest.fixture(scope="module")
def example_fmus(tmp_path_factory, fmi) -> tuple[Path, Path]:
    """The example's controller and plant FMUs, exported once per run for all workers (into
    the run's folder, tests/run_cache.py: a private folder renamed into place whole); the
    tests only read them."""
    base = run_cache.ROOT or tmp_path_factory.mktemp("fmu")
    folder = base / f"fmus-{EXAMPLE.stem}-fmi{fmi}"
    if not folder.exists():
        tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=base))
        export(law_of(EXAMPLE), tmp, EXAMPLE.name, standards=(STANDARDS[fmi],))
        try:
            os.rename(tmp, folder)
        except OSError:  # another worker got there first
            shutil.rmtree(tmp, ignore_errors=True)
    ctrl, plant = sorted(folder.glob("*.fmu"), key=lambda p: "_plant" in p.name)
    return ctrl, plant


@pytest.fixture(scope="module")
def recorded():
    """A closed loop of the example by `fxtgen simulate` (sampled, C controller)."""
    law = law_of(EXAMPLE)
    ctrl = build_temporary(law, "double", EXAMPLE.name).Controller()
    return simulate(law, t_final=T_FINAL, controller=ctrl)


class Slave:
    """An FMU2Slave or FMU3Slave instantiated with a logger that keeps the messages, plus name
    lookup and the calls both standards have, under one name."""

    def __init__(self, path: Path, directory: Path | None = None):
        self.md = read_model_description(str(path))
        self.fmi3 = self.md.fmiVersion.startswith("3")
        self.unzipped = directory or extract(str(path))
        ident = self.md.coSimulation.modelIdentifier
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.messages: list[tuple[int, str]] = []
        args = {"guid": self.md.guid, "unzipDirectory": self.unzipped, "modelIdentifier": ident}
        if self.fmi3:
            self.fmu = FMU3Slave(instanceName=ident, **args)
            self.fmu.instantiate(logMessage=self._log3)
        else:
            self.callbacks = fmi2CallbackFunctions()
            self.callbacks.logger = fmi2CallbackLoggerTYPE(self._log)
            self.callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
            self.callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)
            addLoggerProxy(ctypes.byref(self.callbacks))
            self.fmu = FMU2Slave(instanceName=ident, **args)
            self.fmu.instantiate(callbacks=self.callbacks)
        self.start()

    def _log(self, env, name, status, category, message):
        self.messages.append((status, message.decode()))

    def _log3(self, env, status, category, message):
        self.messages.append((status, message.decode()))

    def enter(self, start_time: float = 0.0) -> None:
        """Into initialization mode at start_time."""
        if self.fmi3:
            self.fmu.enterInitializationMode(startTime=start_time)
        else:
            self.fmu.setupExperiment(startTime=start_time)
            self.fmu.enterInitializationMode()

    def start(self, start_time: float = 0.0) -> None:
        self.enter(start_time)
        self.fmu.exitInitializationMode()

    def get(self, *names: str) -> list[float]:
        refs = [self.vr[n] for n in names]
        return self.fmu.getFloat64(refs) if self.fmi3 else self.fmu.getReal(refs)

    def set(self, names, values) -> None:
        refs, values = [self.vr[n] for n in names], [float(v) for v in values]
        if self.fmi3:
            self.fmu.setFloat64(refs, values)
        else:
            self.fmu.setReal(refs, values)

    def status(self) -> int:
        refs = [self.vr["status"]]
        return (self.fmu.getInt32(refs) if self.fmi3 else self.fmu.getInteger(refs))[0]

    def state(self, call: str, *args):
        """An FMU state function by its FMI 3 name (getFMUState, serializeFMUState, ..)."""
        if not self.fmi3:
            call = call.replace("FMUState", "FMUstate").replace("deserialize", "deSerialize")
        return getattr(self.fmu, call)(*args)


def controller_outputs(chain) -> tuple[str, ...]:
    N = chain.N
    return (chain.input, *(f"{k}_{i}" for k in ("z", "zeta", "theta") for i in range(1, N + 1)))


def drive(slave: Slave, chain, xs, t0: float = 0.0, k0: int = 0, yds=None) -> np.ndarray:
    """Feed states xs[k] (and y_d rows yds[k]) at t_k; rows of (u, z, zeta, theta, status)."""
    h, rows = chain.sample_time, []
    for k, x in enumerate(xs):
        slave.set(chain.plant_states, x)
        if yds is not None:
            slave.set(
                [v.name for v in slave.md.modelVariables if v.causality == "input"][chain.n :],
                yds[k],
            )
        rows.append([*slave.get(*controller_outputs(chain)), slave.status()])
        slave.fmu.doStep(t0 + (k0 + k) * h, h)
    return np.array(rows)


# --------------------------------------------------------------------------------------------
# model description, contents, sources
# --------------------------------------------------------------------------------------------


def test_model_descriptions_valid(example_fmus, fmi, capsys):
    ctrl, plant = example_fmus
    assert validate_fmu(str(ctrl)) == []
    assert validate_fmu(str(plant)) == []
    fmpy.dump(str(ctrl))
    fmpy.dump(str(plant))
    out = capsys.readouterr().out
    assert out.count("Co-Simulation") == 2 and out.count(f"FMI Version        {fmi}.0") == 2
    ch = law_of(EXAMPLE).chain
    md = read_model_description(str(ctrl))
    by = {v.name: v for v in md.modelVariables}
    assert [v.name for v in md.modelVariables if v.causality == "input"] == ["x1", "x2", "x3"]
    assert [v.name for v in md.modelVariables if v.causality == "output"] == [
        *controller_outputs(ch),
        "status",
    ]
    assert not [v for v in md.modelVariables if v.causality == "parameter"]
    assert by["status"].type == {"2": "Integer", "3": "Int32"}[fmi]
    assert by["u"].type == {"2": "Real", "3": "Float64"}[fmi]
    pmd = read_model_description(str(plant))
    for m in (md, pmd):  # no aliases: one reference each (FMI 3: one across all types)
        keys = [(fmi == "2" and v.type, v.valueReference) for v in m.modelVariables]
        assert len(set(keys)) == len(keys)
        time = [v.name for v in m.modelVariables if v.causality == "independent"]
        assert time == (["time"] if fmi == "3" else [])
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
    assert not md.coSimulation.canHandleVariableCommunicationStepSize
    assert float(md.defaultExperiment.stepSize) == ch.sample_time
    feed = {o.variable.name: {d.name for d in o.dependencies} for o in md.outputs}
    assert feed["u"] == {"x1", "x2", "x3"} and feed["theta_1"] == set()
    names = ["u", "x1", "x2", "x3", "x1_0", "x2_0", "x3_0"]
    assert [v.name for v in pmd.modelVariables] == (["time"] if fmi == "3" else []) + names
    assert pmd.coSimulation.canHandleVariableCommunicationStepSize
    assert all(not o.dependencies for o in pmd.outputs)  # no direct feedthrough of u


def test_contents_deterministic_and_sources_are_the_build(example_fmus, fmi, tmp_path):
    ctrl, plant = example_fmus
    again = export(law_of(EXAMPLE), tmp_path, EXAMPLE.name, standards=(STANDARDS[fmi],))
    built = Codegen(law_of(EXAMPLE), "double", EXAMPLE.name).render()
    for first, second in zip((ctrl, plant), again, strict=True):
        with zipfile.ZipFile(first) as a, zipfile.ZipFile(second) as b:
            names = a.namelist()
            assert names == b.namelist() and names[0] == "modelDescription.xml"
            for n in names:
                if not n.startswith("binaries/"):
                    assert a.read(n) == b.read(n), n
                assert a.getinfo(n).date_time == (1980, 1, 1, 0, 0, 0)
    with zipfile.ZipFile(ctrl) as z:
        for n in ("paper_example_a.c", "paper_example_a.h"):
            assert z.read(f"sources/{n}").decode() == built[n]
        folder, ident = {"2": (fmpy.platform, ctrl.stem), "3": (fmpy.platform_tuple, ctrl.stem)}[
            fmi
        ]
        assert f"binaries/{folder}/{ident}{fmpy.sharedLibraryExtension}" in z.namelist()


@pytest.mark.parametrize("compiler", ["gcc", "clang"])
def test_rebuild_from_sources_strict(example_fmus, fmi, compiler, tmp_path):
    """The sources inside each FMU are complete: they build with the FMI headers alone (and
    math.h; FMI 3: stdarg.h, and stdlib.h for calloc), strictly, and the library exports all 34
    FMI 2.0 co-simulation functions, or all 75 of FMI 3.0."""
    if shutil.which(compiler) is None:
        pytest.skip(f"{compiler} not installed")
    include = Path(fmpy.__file__).parent / "c-code"
    for path in example_fmus:
        out = tmp_path / path.stem
        with zipfile.ZipFile(path) as z:
            z.extractall(out)
        sources = sorted(str(p) for p in (out / "sources").glob("*.c"))
        lib = out / "rebuilt.so"
        includes = {
            line
            for p in (out / "sources").iterdir()
            for line in p.read_text().splitlines()
            if line.startswith("#include")
        }
        assert includes <= {
            "#include <math.h>",
            f'#include "fmi{fmi}Functions.h"',
            '#include "paper_example_a.h"',
            # FMI 3: stdio.h only under -DFMU_LOG_VSNPRINTF, stdlib.h unless FMU_CALLOC is given
            *(["#include <stdarg.h>", "#include <stdlib.h>", "#include <stdio.h>"] * (fmi == "3")),
        }, includes
        headers = subprocess.run(
            [compiler, "-M", f"-I{include}", f"-I{out / 'sources'}", *sources],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        assert "stdio.h" not in headers
        strict = ["-Wall", "-Wextra", "-Wpedantic", "-Werror", "-Wshadow", "-Wconversion"]
        strict += ["-Wcast-qual", "-Wmissing-prototypes", "-O2"]
        proc = subprocess.run(fmu_build(out, lib, strict, compiler), capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        so = ctypes.CDLL(str(lib))
        missing = [f for f in FUNCTIONS[fmi] if not hasattr(so, f"fmi{fmi}{f}")]
        assert missing == []
        if fmi == "3":  # FMI 3: the allocator of your own, by -DFMU_CALLOC / -DFMU_FREE
            mine = out / "mine.c"
            mine.write_text(
                "#include <stdlib.h>\nvoid *my_calloc(size_t n, size_t size);\n"
                "void my_free(void *p);\n"
                "void *my_calloc(size_t n, size_t size) { return calloc(n, size); }\n"
                "void my_free(void *p) { free(p); }\n"
            )
            own = ["-DFMU_CALLOC=my_calloc", "-DFMU_FREE=my_free", "-Wredundant-decls"]
            cmd = fmu_build(out, out / "own.so", [*strict, *own], compiler, extra=[mine])
            proc = subprocess.run(cmd, capture_output=True, text=True)
            assert proc.returncode == 0, proc.stderr
            assert (
                "my_calloc"
                in subprocess.run(
                    ["nm", str(out / "own.so")], capture_output=True, text=True
                ).stdout
            )


# --------------------------------------------------------------------------------------------
# numbers: against the binding and `fxtgen simulate`
# --------------------------------------------------------------------------------------------


def test_controller_fmu_equals_binding(example_fmus, recorded):
    """Driven by a recorded closed-loop input, the FMU outputs the binding's u, z, zeta, theta."""
    ch = law_of(EXAMPLE).chain
    rows = drive(Slave(example_fmus[0]), ch, recorded.x)
    N = ch.N
    assert np.max(np.abs(rows[:, 0] - recorded.u)) <= 1e-12
    assert np.max(np.abs(rows[:, 1 : 1 + N] - recorded.z)) <= 1e-12
    assert np.max(np.abs(rows[:, 1 + N : 1 + 2 * N] - recorded.zeta)) <= 1e-12
    assert np.max(np.abs(rows[:, 1 + 2 * N : 1 + 3 * N] - recorded.theta)) <= 1e-12
    assert np.all(rows[:, -1] == 0)
    # the adaptation does move theta (5.1e-7 over the recording with the budget's leakage)
    assert np.ptp(recorded.theta[:, 0]) > 1e-7


def cosimulate(ctrl: Slave, plant: Slave, chain, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The master of docs/fmu.md: x from the plant, u from the controller (direct feedthrough,
    same instant), then both step over h."""
    h, us, xs = chain.sample_time, [], []
    for k in range(steps + 1):
        x = plant.get(*chain.plant_states)
        ctrl.set(chain.plant_states, x)
        (u,) = ctrl.get(chain.input)
        us.append(u)
        xs.append(x)
        if k == steps:
            break
        plant.set([chain.input], [u])
        ctrl.fmu.doStep(k * h, h)
        plant.fmu.doStep(k * h, h)
    return np.array(us), np.array(xs)


def test_cosimulation_reproduces_simulate(example_fmus, recorded):
    ch = law_of(EXAMPLE).chain
    us, xs = cosimulate(Slave(example_fmus[0]), Slave(example_fmus[1]), ch, len(recorded.t) - 1)
    assert np.max(np.abs(us - recorded.u)) <= 1e-9
    assert np.max(np.abs(xs - recorded.x)) <= 1e-9
    assert np.max(np.abs(recorded.x[-1] - recorded.x[0])) > 0.05  # the plant did move


def test_loop_with_delay_lag_and_coarse_sensor(tmp_path, fmi):
    """A plant the examples do not have (N = 3, a non-affine step solved by Newton) in a loop
    with a sensor delayed by 2 samples and quantised to 1e-3 and an actuator lag of 5 ms,
    mastered around both FMUs: u and x equal the same loop run by the binding and CasADi's
    RK4 step (measured: 0)."""
    text = spec_text("mixed3", name="rig3", reference="0.3*sin(t)", t_final=0.5)
    law = prepare(str(write_spec(tmp_path, text, "rig3.yaml"))).law
    ch, h = law.chain, law.chain.sample_time
    ctrl_path, plant_path = export(law, tmp_path, "rig3.yaml", standards=(STANDARDS[fmi],))
    ctrl, plant = Slave(ctrl_path), Slave(plant_path)
    binding = build_temporary(law, "double", "rig3.yaml").Controller()
    rk4 = plant_rk4(ch, h)
    steps, delay, tau, q = 500, 2, 0.005, 1e-3

    def loop(measure, control, advance):
        history, lag, us, xs = [], 0.0, [], []
        for k in range(steps):
            history.append(measure())
            sensed = np.round(np.asarray(history[max(0, k - delay)]) / q) * q
            u = control(k, sensed)
            lag += (h / tau) * (u - lag)
            advance(k, lag)
            us.append(u)
            xs.append(history[-1])
        return np.array(us), np.array(xs)

    def fmu_control(k, sensed):
        ctrl.set(ch.plant_states, sensed)
        (u,) = ctrl.get(ch.input)
        ctrl.fmu.doStep(k * h, h)
        return u

    def fmu_advance(k, lag):
        plant.set([ch.input], [lag])
        plant.fmu.doStep(k * h, h)

    x_ref = [np.array(ch.initial_state, dtype=float)]

    def ref_advance(k, lag):
        x_ref[0] = np.asarray(rk4(k * h, x_ref[0], lag), dtype=float).ravel()

    u_fmu, x_fmu = loop(lambda: plant.get(*ch.plant_states), fmu_control, fmu_advance)
    u_ref, x_ref_run = loop(
        lambda: x_ref[0].tolist(), lambda k, x: binding.step(k * h, x), ref_advance
    )
    assert np.max(np.abs(u_fmu - u_ref)) <= 1e-9 and np.max(np.abs(x_fmu - x_ref_run)) <= 1e-9
    assert np.ptp(x_fmu[:, 0]) > 0.05 and len(set(np.round(u_fmu, 12))) > 100


def test_plant_substeps_and_initial_state(example_fmus):
    """A step of 3 h is three RK4 sub-steps (against CasADi's RK4); x(0) is a parameter."""
    ch = law_of(EXAMPLE).chain
    h = ch.sample_time
    plant = Slave(example_fmus[1])
    plant.fmu.reset()
    plant.enter()
    plant.set(["x1_0", "x2_0"], [0.5, -0.25])
    plant.fmu.exitInitializationMode()
    x = np.array(plant.get(*ch.plant_states))
    assert x.tolist() == [0.5, -0.25, 0.0]
    plant.set(["u"], [0.7])
    plant.fmu.doStep(0.0, 3 * h)
    rk4 = plant_rk4(ch, h)
    for k in range(3):
        x = np.asarray(rk4(k * h, x, 0.7), dtype=float).ravel()
    assert np.max(np.abs(np.array(plant.get(*ch.plant_states)) - x)) <= 1e-13
    with pytest.raises(FMICallException):
        plant.set(["x1_0"], [1.0])  # a parameter only before the end of initialization


def test_reference_input_extended_matches_binding(tmp_path, fmi):
    """`reference: input` under `extend`: inputs x, y_d, y_d_der1.., equal to the binding."""
    text = spec_text("nonaffine2", name="refin", reference="input")
    law = prepare(str(write_spec(tmp_path, text, "refin.yaml"))).law
    ch = law.chain
    (path,) = export(law, tmp_path, "refin.yaml", plant=False, standards=(STANDARDS[fmi],))
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    assert [v.name for v in md.modelVariables if v.causality == "input"] == [
        "x1",
        "x2",
        "y_d",
        "y_d_der1",
        "y_d_der2",
        "y_d_der3",
    ]
    assert ch.extended and analyze_text(text).chain.N == 3
    t = np.arange(200) * ch.sample_time
    yds = np.stack([0.3 * np.sin(t), 0.3 * np.cos(t), -0.3 * np.sin(t), -0.3 * np.cos(t)], 1)
    xs = np.stack([0.3 + 0.2 * np.sin(2 * t), 0.1 * np.cos(3 * t)], 1)
    rows = drive(Slave(path), ch, xs, yds=yds)
    ctrl = build_temporary(law, "double", "refin.yaml").Controller()
    ref = []
    for k in range(len(t)):
        theta = np.array(ctrl.theta)
        ref.append([ctrl.step(t[k], xs[k], yd=yds[k]), *ctrl.z, *ctrl.zeta, *theta, ctrl.status])
    assert np.max(np.abs(rows - np.array(ref))) <= 1e-12
    assert np.all(rows[:, -1] == 0)


# --------------------------------------------------------------------------------------------
# documented behaviour: step size, NaN, reset, FMU state
# --------------------------------------------------------------------------------------------


def test_wrong_step_size_refused_state_unchanged(example_fmus, recorded):
    ch = law_of(EXAMPLE).chain
    h = ch.sample_time
    s = Slave(example_fmus[0])
    s.set(ch.plant_states, recorded.x[0])
    for t, step in ((0.0, 2 * h), (0.0, 0.5 * h), (h, h)):
        with pytest.raises(FMICallException, match="error"):
            s.fmu.doStep(t, step)
    errors = [m for st, m in s.messages if st == 3]
    assert errors[0] == (
        f"fmi{s.md.fmiVersion[0]}DoStep: communication step size {2 * h:.17g} is not the "
        f"controller's sample time {h:.17g} (fixed step, no sub-stepping)"
    )
    assert "currentCommunicationPoint" in errors[2]
    rows = drive(s, ch, recorded.x[:20])  # the refused steps changed nothing
    assert np.array_equal(rows[:, 0], recorded.u[:20])


def test_faults_nan_and_constraint_as_the_binding(example_fmus, recorded):
    """A NaN input holds the last output and every internal state; a state outside the
    constrained set gives the fallback (theta held); both logged, doStep -> fmi2Warning, and
    the run equals the binding fed the same inputs."""
    ch = law_of(EXAMPLE).chain
    N, k_nan, k_out = ch.N, 10, 15
    xs = recorded.x[:20].copy()
    xs[k_nan, 1] = np.nan
    xs[k_out, 0] = 5.0  # |z_1| = |x1 - y_d| > kb_1 = 1.5
    s = Slave(example_fmus[0])
    rows = drive(s, ch, xs)
    assert rows[k_nan, -1] == 1 and rows[k_out, -1] == 2
    assert np.all(np.delete(rows[:, -1], [k_nan, k_out]) == 0)
    assert rows[k_nan, 0] == rows[k_nan - 1, 0] == recorded.u[k_nan - 1]
    theta = rows[:, 1 + 2 * N : 1 + 3 * N]
    assert np.array_equal(theta[k_nan + 1], theta[k_nan])  # no state advanced
    assert np.array_equal(theta[k_out + 1], theta[k_out])  # theta held on the fallback
    assert np.isfinite(rows[k_out, 0]) and rows[k_out, 0] != rows[k_out - 1, 0]
    warnings = [m for st, m in s.messages if st == 1]
    assert len(warnings) == 2 and "status 1" in warnings[0] and "NONFINITE" in warnings[0]
    assert "status 2" in warnings[1] and "fallback" in warnings[1]
    binding = build_temporary(law_of(EXAMPLE), "double", EXAMPLE.name).Controller()
    ref = [binding.step(k * ch.sample_time, x) for k, x in enumerate(xs)]
    assert np.array_equal(rows[:, 0], ref)


def test_reset_mid_run_restarts(example_fmus, recorded):
    ch = law_of(EXAMPLE).chain
    s = Slave(example_fmus[0])
    drive(s, ch, recorded.x[:50])
    h = ch.sample_time
    if s.fmi3:  # the independent variable `time` and fmi3DoStep's lastSuccessfulTime
        assert s.get("time") == [49 * h + h]
        *flags, last = s.fmu.doStep(50 * h, h)
        assert flags == [False, False, False] and last == 50 * h + h == s.get("time")[0]
    s.fmu.reset()
    s.start()
    rows = drive(s, ch, recorded.x[:30])
    assert np.array_equal(rows[:, 0], recorded.u[:30])
    assert np.array_equal(rows[:, 1 + 2 * ch.N], recorded.theta[:30, 0])


def test_fmu_state_get_set_serialize(example_fmus, recorded):
    ch = law_of(EXAMPLE).chain
    s = Slave(example_fmus[0])
    drive(s, ch, recorded.x[:40])
    state = s.state("getFMUState")
    blob = s.state("serializeFMUState", state)
    tail = drive(s, ch, recorded.x[40:80], k0=40)
    s.state("setFMUState", state)
    assert np.array_equal(drive(s, ch, recorded.x[40:80], k0=40), tail)
    s.state("freeFMUState", state)
    other = Slave(example_fmus[0])  # a fresh instance continues from the serialized state
    restored = other.state("deserializeFMUState", blob)
    other.state("setFMUState", restored)
    assert np.array_equal(drive(other, ch, recorded.x[40:80], k0=40), tail)
    assert np.array_equal(tail[:, 0], recorded.u[40:80])
    with pytest.raises(FMICallException):
        other.state("deserializeFMUState", blob[:-1])
    with pytest.raises(FMICallException):
        other.state("deserializeFMUState", b"x" * len(blob))


def _doubles() -> np.ndarray:
    """Doubles that exercise %.17g: every binade by random bits, the specials, subnormals,
    powers of ten at the switch between fixed and scientific notation, carries and ties."""
    bits = np.random.default_rng(7).integers(0, 2**63, 6000, dtype=np.uint64) * np.uint64(2)
    special = [0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1.7976931348623157e308]
    special += [1e-5, 1e-4, 9.9999999999999995e-5, 1e16, 1e17, 99999999999999999.0, 0.1, 0.5]
    special += [2.0**k for k in range(-1074, 1024, 37)] + [10.0**k for k in range(-320, 309, 7)]
    special += [123456789012345678.0, 1.0000000000000002, 0.9999999999999999, 2.5, 0.003]
    values = np.concatenate([bits.view(np.float64), special, -np.asarray(special)])
    return values[np.isfinite(values)]


def test_fmi3_log_formatter_is_printf(tmp_path):
    """FMI 3's logger takes a finished string: the FMU formats its messages itself, without
    stdio.h. Every number of 6000 random-bit doubles and the edge cases, logged through the
    controller FMU (a refused step logs the step size), reads as Python's (and C's) %.17g;
    the build with -DFMU_LOG_VSNPRINTF (the platform's vsnprintf) logs the same bytes."""
    (path,) = export(
        law_of(EXAMPLE), tmp_path, EXAMPLE.name, plant=False, standards=(STANDARDS["3"],)
    )
    h = law_of(EXAMPLE).chain.sample_time
    values = [v for v in _doubles() if v != h]
    unzipped = tmp_path / "unzipped"
    logged = {}
    for flag in ("", "-DFMU_LOG_VSNPRINTF"):
        with zipfile.ZipFile(path) as z:
            z.extractall(unzipped)
        if flag:
            (lib,) = (unzipped / "binaries").glob("*/*")
            subprocess.run(fmu_build(unzipped, lib, ["-O2", flag]), check=True)
        s = Slave(path, unzipped)
        for v in values:
            with pytest.raises(FMICallException):
                s.fmu.doStep(0.0, float(v))
        logged[flag] = [m for _, m in s.messages]
        s.fmu.freeInstance()
    expected = [
        f"fmi3DoStep: communication step size {v:.17g} is not the controller's sample time "
        f"{h:.17g} (fixed step, no sub-stepping)"
        for v in values
    ]
    assert logged[""] == expected
    assert logged["-DFMU_LOG_VSNPRINTF"] == expected
    s = Slave(path, unzipped)
    with pytest.raises(FMICallException):
        s.fmu.doStep(0.0, float("nan"))
    assert "step size nan is not" in s.messages[-1][1]


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------


def test_cli_fmu_and_build_fmu(tmp_path, capsys):
    spec = write_spec(tmp_path, spec_text("scalar1", name="one"), "one.yaml")
    out = tmp_path / "fmus"
    assert main(["fmu", str(spec), "-o", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["one.fmu", "one_plant.fmu"]
    assert main(["fmu", str(spec), "-o", str(out), "--no-plant"]) == 0  # replaces its own
    (out / "one_plant.fmu").write_text("not ours")
    before = (out / "one.fmu").read_bytes()
    assert main(["fmu", str(spec), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "refusing to overwrite" in err and "one_plant.fmu" in err
    assert (out / "one_plant.fmu").read_text() == "not ours"
    assert (out / "one.fmu").read_bytes() == before
    assert sorted(p.name for p in out.iterdir()) == ["one.fmu", "one_plant.fmu"]  # no temp
    clash = write_spec(
        tmp_path, spec_text("scalar1", name="clash").replace("x1", "theta_1"), "clash.yaml"
    )
    assert main(["fmu", str(clash), "-o", str(out)]) == 1
    assert "two variables named 'theta_1'" in capsys.readouterr().err
    assert main(["build", str(spec), "-o", str(tmp_path / "gen"), "--fmu", "--no-compile"]) == 0
    assert validate_fmu(str(tmp_path / "gen" / "one" / "one.fmu")) == []
    assert (tmp_path / "gen" / "one" / "one_plant.fmu").exists()
    # the FMUs are fxtgen's files of the build folder: a rebuild replaces it (and drops them)
    assert main(["build", str(spec), "-o", str(tmp_path / "gen"), "--no-compile"]) == 0
    assert not (tmp_path / "gen" / "one" / "one.fmu").exists()
    assert main(["fmu", str(spec), "-o", str(tmp_path / "both"), "--fmi", "both"]) == 0
    assert sorted(p.name for p in (tmp_path / "both").iterdir()) == [
        "one.fmu",
        "one_fmi3.fmu",
        "one_plant.fmu",
        "one_plant_fmi3.fmu",
    ]
    gen = ["build", str(spec), "-o", str(tmp_path / "gen"), "--no-compile", "--fmu"]
    assert main([*gen, "--fmi", "3"]) == 0
    assert validate_fmu(str(tmp_path / "gen" / "one" / "one_fmi3.fmu")) == []
    assert not (tmp_path / "gen" / "one" / "one.fmu").exists()
    assert main([*gen, "--fmi", "both"]) == 0  # the FMI 3 FMUs are fxtgen's too: replaced
    assert (tmp_path / "gen" / "one" / "one_plant_fmi3.fmu").exists()
    assert (tmp_path / "gen" / "one" / "one_plant.fmu").exists()


SANITIZED_RUN = """
import sys
import numpy as np
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave

def start(directory):
    md = read_model_description(directory + "/modelDescription.xml")
    fmi3 = md.fmiVersion.startswith("3")
    fmu = (FMU3Slave if fmi3 else FMU2Slave)(
        guid=md.guid, unzipDirectory=directory,
        modelIdentifier=md.coSimulation.modelIdentifier, instanceName="x" * 100)
    fmu.instantiate()
    if fmi3:  # FMI 3 names under the FMI 2 ones
        fmu.enterInitializationMode(startTime=0.0)
        fmu.getReal, fmu.setReal, fmu.getInteger = fmu.getFloat64, fmu.setFloat64, fmu.getInt32
        fmu.getFMUstate, fmu.setFMUstate = fmu.getFMUState, fmu.setFMUState
        fmu.freeFMUstate, fmu.serializeFMUstate = fmu.freeFMUState, fmu.serializeFMUState
        fmu.deSerializeFMUstate = fmu.deserializeFMUState
    else:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    return fmu, {v.name: v.valueReference for v in md.modelVariables}

(ctrl, cv), (plant, pv) = start(sys.argv[1]), start(sys.argv[2])
X, h = ["x1", "x2", "x3"], float(sys.argv[3])
outs = [cv[n] for n in ("u", "z_1", "zeta_3", "theta_3")]
for k in range(60):
    x = plant.getReal([pv[s] for s in X])
    if k == 20:
        x[1] = float("nan")
    ctrl.setReal([cv[s] for s in X], x)
    u = ctrl.getReal(outs)[0]
    ctrl.getInteger([cv["status"]])
    plant.setReal([pv["u"]], [u])
    for step in (2 * h, h / 3):
        try:
            ctrl.doStep(k * h, step)
        except FMICallException:
            pass
    ctrl.doStep(k * h, h)
    plant.doStep(k * h, h)
    if k == 30:
        for fmu in (ctrl, plant):
            state = fmu.getFMUstate()
            blob = fmu.serializeFMUstate(state)
            fmu.setFMUstate(fmu.deSerializeFMUstate(blob, state))
            for bad in (blob[:-1], blob + b"x", b"{" * len(blob)):
                try:
                    fmu.deSerializeFMUstate(bad)
                except FMICallException:
                    pass
            fmu.freeFMUstate(state)
plant.doStep(60 * h, 7.5 * h)
for fmu in (ctrl, plant):
    fmu.terminate()
    fmu.reset()
    fmu.freeInstance()
print("clean")
"""


@pytest.mark.slow
def test_sanitized_run(example_fmus, tmp_path):
    """Both FMUs rebuilt with AddressSanitizer and UBSan (aborting on the first report) and run
    through faults, refused steps, FMU state round trips, reset and free, under FMPy (FMI 3:
    the refused steps log numbers through the FMU's own formatter)."""
    libs = sanitizer_libs()
    dirs = []
    for path in example_fmus:
        out = tmp_path / path.stem
        with zipfile.ZipFile(path) as z:
            z.extractall(out)
        (lib,) = (out / "binaries").glob("*/*")
        subprocess.run(fmu_build(out, lib, SANITIZE), check=True, capture_output=True)
        dirs.append(str(out))
    # PYTHONMALLOC=malloc: FMPy's buffers (the serialized state) from malloc, seen by ASan
    env = {
        **os.environ,
        "LD_PRELOAD": ":".join(libs),
        "ASAN_OPTIONS": "detect_leaks=0",
        "PYTHONMALLOC": "malloc",
        "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1",
    }
    h = law_of(EXAMPLE).chain.sample_time
    proc = subprocess.run(
        [sys.executable, "-c", SANITIZED_RUN, *dirs, repr(h)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 0 and proc.stdout.strip().endswith("clean"), proc.stderr[-3000:]
    assert "AddressSanitizer" not in proc.stderr and "runtime error" not in proc.stderr


# --------------------------------------------------------------------------------------------
# run-time parameters (`tunable:`)
# --------------------------------------------------------------------------------------------


@functools.cache
def tuned_law():
    from fxtgen.pipeline import prepare_spec
    from fxtgen.spec.load import spec_from_text

    text = (ROOT / "examples" / "robot_link.yaml").read_text()
    return prepare_spec(spec_from_text(text + "\ntunable: [k, kb, mu]\n", "tuned.yaml")).law


def test_tunable_parameters_of_the_fmu(tmp_path, fmi):
    """The run-time parameters are FMI tunable parameters (defaults, ranges): set between steps
    through fmi2SetReal, the FMU's u is the binding's with the same change; a value the setter
    refuses is fmi2Error, logged, nothing changed."""
    law = tuned_law()
    ch = law.chain
    (path,) = export(law, tmp_path, "tuned.yaml", plant=False, standards=(STANDARDS[fmi],))
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    params = [v for v in md.modelVariables if v.causality == "parameter"]
    names = [t.name for t in ch.tunables]
    assert [v.name for v in params] == names
    assert {v.variability for v in params} == {"tunable"}
    assert [float(v.start) for v in params] == ch.parameter_values()
    assert "in (0, 1e+12] and above |z_1|" in {v.name: v for v in params}["kb_1"].description
    # a recorded loop in which the binding's gains change at sample 150
    binding = build_temporary(law, "double", "tuned.yaml").Controller()
    step = plant_rk4(ch, ch.sample_time)
    x, xs, us = np.array(ch.initial_state), [], []
    change = {"k_1": 2.0, "mu_2": 5.0, "kb_2": 0.3}
    for k in range(300):
        if k == 150:
            binding.set_parameters(change)
        xs.append(x)
        us.append(binding.step(k * ch.sample_time, x))
        x = np.asarray(step(k * ch.sample_time, x, us[-1])).ravel()
    slave = Slave(path)
    first = drive(slave, ch, xs[:150])
    slave.set(list(change), list(change.values()))
    assert slave.get(*change) == list(change.values())
    second = drive(slave, ch, xs[150:], k0=150)
    u = np.concatenate([first[:, 0], second[:, 0]])
    assert np.max(np.abs(u - np.array(us))) <= 1e-12
    # refused: out of range, and kb_1 not above |z_1|
    z1 = abs(slave.get("z_1")[0])
    for name, value in (("k_2", 0.1), ("kb_1", 0.5 * z1)):
        with pytest.raises(FMICallException):
            slave.set([name], [value])
    assert slave.get("k_2", "kb_1") == [ch.steps[1].k, ch.steps[0].kb]
    assert any("kb_1" in m and "refused" in m for _, m in slave.messages)
    # reset restores the defaults
    slave.fmu.reset()
    slave.start()
    assert slave.get(*names) == ch.parameter_values()
