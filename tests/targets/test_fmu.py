"""Tests of the FMI 2.0 co-simulation FMUs (fxtgen/targets/fmu.py, templates/fmu/, docs/fmu.md),
run by FMPy: model descriptions valid, contents deterministic and rebuildable from the sources,
the controller FMU equal to the ctypes binding, controller + plant FMUs coupled by a master
written against FMU2Slave equal to `fxtgen simulate`, and the documented behaviour on a wrong
step size, NaN inputs, reset and FMU state save/restore."""

from __future__ import annotations

import ctypes
import functools
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
)
from fmpy.logging import addLoggerProxy
from fmpy.validation import validate_fmu
from specs import analyze_text, spec_text, write_spec

from fxtgen.cli import main
from fxtgen.codegen.build import Codegen
from fxtgen.codegen.loader import build_temporary
from fxtgen.pipeline import prepare
from fxtgen.sim.closed_loop import plant_rk4, simulate
from fxtgen.targets.fmu import export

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


@functools.cache
def law_of(spec: Path):
    return prepare(str(spec)).law


@pytest.fixture(scope="module")
def example_fmus(tmp_path_factory) -> tuple[Path, Path]:
    ctrl, plant = export(law_of(EXAMPLE), tmp_path_factory.mktemp("fmu"), EXAMPLE.name)
    return ctrl, plant


@pytest.fixture(scope="module")
def recorded():
    """A closed loop of the example by `fxtgen simulate` (sampled, C controller)."""
    law = law_of(EXAMPLE)
    ctrl = build_temporary(law, "double", EXAMPLE.name).Controller()
    return simulate(law, t_final=T_FINAL, controller=ctrl)


class Slave:
    """An FMU2Slave instantiated with a logger that keeps the messages, plus name lookup."""

    def __init__(self, path: Path, directory: Path | None = None):
        self.md = read_model_description(str(path))
        self.unzipped = directory or extract(str(path))
        ident = self.md.coSimulation.modelIdentifier
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.messages: list[tuple[int, str]] = []
        self.callbacks = fmi2CallbackFunctions()
        self.callbacks.logger = fmi2CallbackLoggerTYPE(self._log)
        self.callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
        self.callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)
        addLoggerProxy(ctypes.byref(self.callbacks))
        self.fmu = FMU2Slave(
            guid=self.md.guid,
            unzipDirectory=self.unzipped,
            modelIdentifier=ident,
            instanceName=ident,
        )
        self.fmu.instantiate(callbacks=self.callbacks)
        self.start()

    def _log(self, env, name, status, category, message):
        self.messages.append((status, message.decode()))

    def start(self, start_time: float = 0.0) -> None:
        self.fmu.setupExperiment(startTime=start_time)
        self.fmu.enterInitializationMode()
        self.fmu.exitInitializationMode()

    def get(self, *names: str) -> list[float]:
        return self.fmu.getReal([self.vr[n] for n in names])

    def set(self, names, values) -> None:
        self.fmu.setReal([self.vr[n] for n in names], [float(v) for v in values])

    def status(self) -> int:
        return self.fmu.getInteger([self.vr["status"]])[0]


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


def test_model_descriptions_valid(example_fmus, capsys):
    ctrl, plant = example_fmus
    assert validate_fmu(str(ctrl)) == []
    assert validate_fmu(str(plant)) == []
    fmpy.dump(str(ctrl))
    fmpy.dump(str(plant))
    assert capsys.readouterr().out.count("Co-Simulation") == 2
    ch = law_of(EXAMPLE).chain
    md = read_model_description(str(ctrl))
    by = {v.name: v for v in md.modelVariables}
    assert [v.name for v in md.modelVariables if v.causality == "input"] == ["x1", "x2", "x3"]
    assert [v.name for v in md.modelVariables if v.causality == "output"] == [
        *controller_outputs(ch),
        "status",
    ]
    assert not [v for v in md.modelVariables if v.causality == "parameter"]
    assert by["status"].type == "Integer"
    for m in (md, read_model_description(str(plant))):  # no aliases: one reference each
        keys = [(v.type, v.valueReference) for v in m.modelVariables]
        assert len(set(keys)) == len(keys)
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
    assert not md.coSimulation.canHandleVariableCommunicationStepSize
    assert float(md.defaultExperiment.stepSize) == ch.sample_time
    feed = {o.variable.name: {d.name for d in o.dependencies} for o in md.outputs}
    assert feed["u"] == {"x1", "x2", "x3"} and feed["theta_1"] == set()
    pmd = read_model_description(str(plant))
    assert [v.name for v in pmd.modelVariables] == ["u", "x1", "x2", "x3", "x1_0", "x2_0", "x3_0"]
    assert pmd.coSimulation.canHandleVariableCommunicationStepSize
    assert all(not o.dependencies for o in pmd.outputs)  # no direct feedthrough of u


def test_contents_deterministic_and_sources_are_the_build(example_fmus, tmp_path):
    ctrl, plant = example_fmus
    again = export(law_of(EXAMPLE), tmp_path, EXAMPLE.name)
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
        assert (
            f"binaries/{fmpy.platform}/paper_example_a{fmpy.sharedLibraryExtension}" in z.namelist()
        )


@pytest.mark.parametrize("compiler", ["gcc", "clang"])
def test_rebuild_from_sources_strict(example_fmus, compiler, tmp_path):
    """The sources inside each FMU are complete: they build with the FMI headers alone (and
    math.h), strictly, and the library exports all 34 FMI 2.0 co-simulation functions."""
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
            '#include "fmi2Functions.h"',
            '#include "paper_example_a.h"',
        }, includes
        cmd = [
            compiler,
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Wpedantic",
            "-Werror",
            "-Wshadow",
            "-Wconversion",
            "-Wcast-qual",
            "-Wmissing-prototypes",
            "-O2",
            "-fPIC",
            "-shared",
            "-fvisibility=hidden",
            f"-I{include}",
            f"-I{out / 'sources'}",
            "-o",
            str(lib),
            *sources,
            "-lm",
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        so = ctypes.CDLL(str(lib))
        missing = [f for f in FMI2_FUNCTIONS if not hasattr(so, "fmi2" + f)]
        assert missing == []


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


def test_plant_substeps_and_initial_state(example_fmus):
    """A step of 3 h is three RK4 sub-steps (against CasADi's RK4); x(0) is a parameter."""
    ch = law_of(EXAMPLE).chain
    h = ch.sample_time
    plant = Slave(example_fmus[1])
    plant.fmu.reset()
    plant.fmu.setupExperiment(startTime=0.0)
    plant.fmu.enterInitializationMode()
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


def test_reference_input_extended_matches_binding(tmp_path):
    """`reference: input` under `extend`: inputs x, y_d, y_d_der1.., equal to the binding."""
    text = spec_text("nonaffine2", name="refin", reference="input")
    law = prepare(str(write_spec(tmp_path, text, "refin.yaml"))).law
    ch = law.chain
    (path,) = export(law, tmp_path, "refin.yaml", plant=False)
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
    assert "communication step size" in errors[0] and "sample time" in errors[0]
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
    s.fmu.reset()
    s.start()
    rows = drive(s, ch, recorded.x[:30])
    assert np.array_equal(rows[:, 0], recorded.u[:30])
    assert np.array_equal(rows[:, 1 + 2 * ch.N], recorded.theta[:30, 0])


def test_fmu_state_get_set_serialize(example_fmus, recorded):
    ch = law_of(EXAMPLE).chain
    s = Slave(example_fmus[0])
    drive(s, ch, recorded.x[:40])
    state = s.fmu.getFMUstate()
    blob = s.fmu.serializeFMUstate(state)
    tail = drive(s, ch, recorded.x[40:80], k0=40)
    s.fmu.setFMUstate(state)
    assert np.array_equal(drive(s, ch, recorded.x[40:80], k0=40), tail)
    s.fmu.freeFMUstate(state)
    other = Slave(example_fmus[0])  # a fresh instance continues from the serialized state
    restored = other.fmu.deSerializeFMUstate(blob)
    other.fmu.setFMUstate(restored)
    assert np.array_equal(drive(other, ch, recorded.x[40:80], k0=40), tail)
    assert np.array_equal(tail[:, 0], recorded.u[40:80])
    with pytest.raises(FMICallException):
        other.fmu.deSerializeFMUstate(blob[:-1])
    with pytest.raises(FMICallException):
        other.fmu.deSerializeFMUstate(b"x" * len(blob))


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


SANITIZED_RUN = """
import sys
import numpy as np
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave

def start(directory):
    md = read_model_description(directory + "/modelDescription.xml")
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=directory,
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="x" * 100)
    fmu.instantiate()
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
    through faults, refused steps, FMU state round trips, reset and free, under FMPy."""
    libs = [
        subprocess.run(
            ["gcc", f"-print-file-name={n}"], capture_output=True, text=True
        ).stdout.strip()
        for n in ("libasan.so", "libubsan.so")
    ]
    if shutil.which("gcc") is None or not all(Path(p).is_absolute() for p in libs):
        pytest.skip("gcc with libasan and libubsan needed")
    include = Path(fmpy.__file__).parent / "c-code"
    dirs = []
    for path in example_fmus:
        out = tmp_path / path.stem
        with zipfile.ZipFile(path) as z:
            z.extractall(out)
        (lib,) = (out / "binaries").glob("*/*")
        cmd = [
            "gcc",
            "-std=c99",
            "-g",
            "-O1",
            "-fPIC",
            "-shared",
            "-fvisibility=hidden",
            "-fsanitize=address,undefined",
            "-fno-sanitize-recover=undefined",
            "-fno-omit-frame-pointer",
            f"-I{include}",
            f"-I{out / 'sources'}",
            "-o",
            str(lib),
            *sorted(str(p) for p in (out / "sources").glob("*.c")),
            "-lm",
        ]
        subprocess.run(cmd, check=True, capture_output=True)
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
