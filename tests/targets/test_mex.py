"""The MATLAB / Octave MEX gateway (`fxtgen build --mex`, fxtgen/targets/mex.py,
templates/mex/, docs/fmu.md "MATLAB and Octave"), built by Octave's `mkoctfile --mex` and run by
`octave-cli`: over a recorded closed loop u, z, zeta, theta equal the ctypes binding's; the
gateway's own plant step closes the loop of `fxtgen simulate`; state save / restore, reset,
run-time parameters (set mid-run, refused by range and by the kb rule) as the binding; every
misuse a MATLAB error with its identifier; `reference: input`; the example script runs.
Skipped (with the reason) where Octave is not installed; CI installs it (.ci/run)."""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from specs import spec_text, write_spec
from toolchain import sanitizer_libs

from fxtgen.cli import main
from fxtgen.codegen.loader import build_temporary
from fxtgen.pipeline import prepare
from fxtgen.sim.closed_loop import simulate

pytestmark = [
    pytest.mark.slow,  # Octave builds and runs
    pytest.mark.skipif(
        shutil.which("mkoctfile") is None or shutil.which("octave-cli") is None,
        reason="Octave (mkoctfile, octave-cli: Debian octave liboctave-dev) not installed",
    ),
]

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "robot_link.yaml"
TUNED = EXAMPLE.read_text().replace("name: robot_link", "name: robot_tuned") + (
    "\ntunable: [k, kb, actuator.max]\n"
)
T_FINAL = 0.3


def octave(folder: Path, script: str) -> str:
    """Run ``script`` in ``folder`` by octave-cli; its standard output (it must succeed)."""
    (folder / "check_it.m").write_text(script)
    proc = subprocess.run(
        ["octave-cli", "--no-gui", "--norc", "-q", "check_it.m"],
        cwd=folder,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def matrix(text: str) -> np.ndarray:
    return np.array([[float(v) for v in line.split()] for line in text.strip().splitlines()])


@functools.cache
def law_of(spec: Path):
    return prepare(str(spec)).law


def built(tmp: Path, spec: Path) -> Path:
    """`fxtgen build SPEC --mex` into tmp; the build folder."""
    assert main(["-q", "build", str(spec), "-o", str(tmp), "--mex", "--no-footprint"]) == 0
    folder = tmp / law_of(spec).chain.name
    assert (folder / f"{law_of(spec).chain.name}_mex.mex").exists()
    return folder


@pytest.fixture(scope="module")
def robot(tmp_path_factory) -> Path:
    return built(tmp_path_factory.mktemp("mex"), EXAMPLE)


@pytest.fixture(scope="module")
def tuned(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("tuned")
    return built(tmp, write_spec(tmp, TUNED, "robot_tuned.yaml"))


@pytest.fixture(scope="module")
def recorded():
    """A closed loop of the robot link by `fxtgen simulate` (sampled, C controller)."""
    law = law_of(EXAMPLE)
    ctrl = build_temporary(law, "double", EXAMPLE.name).Controller()
    return simulate(law, t_final=T_FINAL, controller=ctrl)


RECORDED_LOOP = """
X = load('-ascii', 'x.txt'); h = robot_link_mex('info').sample_time;
[st, status] = robot_link_mex('init');
for k = 1:rows(X)
  s = robot_link_mex('inspect', st);
  [u, st, status] = robot_link_mex('step', st, (k - 1) * h, X(k, :));
  n = robot_link_mex('inspect', st);
  fprintf('%.17g ', u, n.z, n.zeta, s.theta, status); fprintf('\\n');
end
"""


def test_recorded_loop_equals_binding(robot, recorded):
    """Fed the states of a recorded `fxtgen simulate` run, the MEX function returns the
    binding's u, z, zeta and theta (measured: equal to the last bit)."""
    np.savetxt(robot / "x.txt", recorded.x, fmt="%.17g")
    rows = matrix(octave(robot, RECORDED_LOOP))
    N = law_of(EXAMPLE).chain.N
    assert rows.shape == (len(recorded.t), 3 * N + 2)
    assert np.max(np.abs(rows[:, 0] - recorded.u)) == 0.0
    assert np.max(np.abs(rows[:, 1 : 1 + N] - recorded.z)) == 0.0
    assert np.max(np.abs(rows[:, 1 + N : 1 + 2 * N] - recorded.zeta)) == 0.0
    assert np.max(np.abs(rows[:, 1 + 2 * N : 1 + 3 * N] - recorded.theta)) == 0.0
    assert np.all(rows[:, -1] == 0) and np.ptp(recorded.theta[:, 1]) > 1e-9  # theta moved


CLOSED_LOOP = """
info = robot_link_mex('info'); h = info.sample_time; x = [%s];
st = robot_link_mex('init');
for k = 0:%d
  [u, st] = robot_link_mex('step', st, k * h, x);
  fprintf('%%.17g ', u, x); fprintf('\\n');
  if k == 40
    saved = st;
  end
  x = robot_link_mex('plant', k * h, x, u);
end
[u1, st1] = robot_link_mex('step', saved, 41 * h, [0.01; -0.02]);
[u2, st2] = robot_link_mex('step', saved, 41 * h, [0.01; -0.02]);
fprintf('%%d %%d\\n', u1 == u2, isequal(st1, st2));
"""


def test_closed_loop_with_its_plant_is_simulate(robot, recorded):
    """The gateway's plant step (RK4 over h of the true plant) with the controller is the loop
    of `fxtgen simulate`; a saved state (the variable) replays the same sample."""
    ch = law_of(EXAMPLE).chain
    x0 = "; ".join(repr(v) for v in ch.initial_state)
    out = octave(robot, CLOSED_LOOP % (x0, len(recorded.t) - 1)).strip().splitlines()
    rows = matrix("\n".join(out[:-1]))
    assert np.max(np.abs(rows[:, 0] - recorded.u)) <= 1e-9  # measured: 0
    assert np.max(np.abs(rows[:, 1:] - recorded.x)) <= 1e-9
    assert np.max(np.abs(recorded.x[-1] - recorded.x[0])) > 1e-3  # the plant did move
    assert out[-1] == "1 1"


MISUSE = """
st = robot_link_mex('init'); other = robot_tuned_mex('init');
bad = st; bad(9) = bitxor(bad(9), uint8(1));
calls = {
  @() robot_link_mex(), @() robot_link_mex('nonsense'), @() robot_link_mex(3), ...
  @() robot_link_mex('step', st, 0, [1 2 3]), @() robot_link_mex('step', st, 'a', [0 0]), ...
  @() robot_link_mex('step', st, 0, single([0 0])), @() robot_link_mex('step', st, 0, [1i 0]), ...
  @() robot_link_mex('step', other, 0, [0 0]), @() robot_link_mex('step', bad, 0, [0 0]), ...
  @() robot_link_mex('step', double(st), 0, [0 0]), ...
  @() robot_link_mex('step', st(1:end-1), 0, [0 0]), ...
  @() robot_link_mex('step', st, 0), @() robot_link_mex('set_parameter', st, 'k_1', 2), ...
  @() robot_tuned_mex('set_parameter', other, 'k_9', 2), ...
  @() robot_tuned_mex('set_parameter', other, 'k_1', 0.4), ...
  @() robot_tuned_mex('set_parameter', other, 'k_1', NaN), ...
  @() robot_tuned_mex('set_parameter', other, 3, 2), ...
  @() robot_tuned_mex('set_parameters', other, struct('k_1', 2)), ...
  @() robot_tuned_mex('set_parameters', other, 5) ...
};
for k = 1:numel(calls)
  try
    calls{k}();
    disp('no error');
  catch err
    disp(err.identifier);
  end
end
try
  [a, b, c, d] = robot_link_mex('step', st, 0, [0 0]);
catch err
  disp(err.identifier);
end
% the kb rule: after a step with z_1 near 0.05 (the smooth start began at x1 = 0), kb_1 below
% |z_1| is refused, above it accepted
[u, other] = robot_tuned_mex('step', other, 0, [0 0]);
[u, other] = robot_tuned_mex('step', other, 0.001, [0.05 0]);
s = robot_tuned_mex('inspect', other);
try
  robot_tuned_mex('set_parameter', other, 'kb_1', 0.5 * abs(s.z(1)));
catch err
  disp(err.identifier);
end
other = robot_tuned_mex('set_parameter', other, 'kb_1', 2 * abs(s.z(1)));
p = robot_tuned_mex('parameters', other);
fprintf('%.17g %.17g\\n', p.kb_1, 2 * abs(s.z(1)));
"""

USAGE, ARGUMENT, STATE, PARAMETER = "usage", "argument", "state", "parameter"
EXPECTED_MISUSE = [
    ("robot_link", USAGE),
    ("robot_link", USAGE),
    ("robot_link", USAGE),
    ("robot_link", ARGUMENT),
    ("robot_link", ARGUMENT),
    ("robot_link", ARGUMENT),
    ("robot_link", ARGUMENT),
    ("robot_link", STATE),
    ("robot_link", STATE),
    ("robot_link", STATE),
    ("robot_link", STATE),
    ("robot_link", USAGE),
    ("robot_link", PARAMETER),
    ("robot_tuned", PARAMETER),
    ("robot_tuned", "paramRange"),
    ("robot_tuned", "paramRange"),
    ("robot_tuned", ARGUMENT),
    ("robot_tuned", PARAMETER),
    ("robot_tuned", ARGUMENT),
    ("robot_link", USAGE),
    ("robot_tuned", "paramRule"),
]


def test_misuse_is_a_matlab_error_with_its_identifier(robot, tuned):
    """Wrong commands, argument counts, types and sizes, another controller's or a changed
    state, unknown or refused parameters: each a MATLAB error fxtgen:<name>:<what>."""
    shutil.copy(tuned / "robot_tuned_mex.mex", robot / "robot_tuned_mex.mex")
    out = octave(robot, MISUSE).strip().splitlines()
    assert out[:-1] == [f"fxtgen:{name}:{what}" for name, what in EXPECTED_MISUSE]
    kb, expected = (float(v) for v in out[-1].split())
    assert kb == expected


PARAMETERS = """
X = load('-ascii', 'x.txt'); h = robot_tuned_mex('info').sample_time;
st = robot_tuned_mex('init');
p = robot_tuned_mex('parameters', st);
fprintf('%.17g ', p.k_1, p.k_2, p.kb_1, p.kb_2, p.u_max); fprintf('\\n');
for k = 1:rows(X)
  if k == 100
    st = robot_tuned_mex('set_parameter', st, 'k_1', 3.0);
    q = robot_tuned_mex('parameters', st); q.u_max = 0.5; q.k_2 = 2.5;
    st = robot_tuned_mex('set_parameters', st, q);
  end
  [u, st] = robot_tuned_mex('step', st, (k - 1) * h, X(k, :));
  fprintf('%.17g\\n', u);
end
[st, status] = robot_tuned_mex('reset', st);
p = robot_tuned_mex('parameters', st); s = robot_tuned_mex('inspect', st);
fprintf('%.17g ', p.k_1, p.k_2, p.u_max, status, s.primed); fprintf('\\n');
"""


def test_parameters_mid_run_and_reset_as_the_binding(tuned, recorded):
    """The run-time parameters read as the binding's defaults; set one, then several, at
    sample 100 and the run equals the binding's doing the same; reset keeps them."""
    spec = tuned.parent / "robot_tuned.yaml"
    binding = build_temporary(prepare(str(spec)).law, "double", spec.name).Controller()
    np.savetxt(tuned / "x.txt", recorded.x, fmt="%.17g")
    out = octave(tuned, PARAMETERS).strip().splitlines()
    defaults = [float(v) for v in out[0].split()]
    names = ["k_1", "k_2", "kb_1", "kb_2", "u_max"]
    assert defaults == [binding.parameters[n] for n in names]
    h = law_of(EXAMPLE).chain.sample_time
    ref = []
    for k, x in enumerate(recorded.x):
        if k == 99:
            binding.set_parameter("k_1", 3.0)
            binding.set_parameters({"u_max": 0.5, "k_2": 2.5})
        ref.append(binding.step(k * h, x))
    us = np.array([float(v) for v in out[1:-1]])
    assert np.array_equal(us, ref)
    assert np.max(np.abs(us[99:] - recorded.u[99:])) > 1e-5  # the new gains did act (2.3e-4)
    assert [float(v) for v in out[-1].split()] == [3.0, 2.5, 0.5, 0.0, 0.0]


def test_reference_input_step_ref_as_the_binding(tmp_path):
    """`reference: input` under `extend`: 'step' takes yd (y_d and its derivatives), equal to
    the binding's step(t, x, yd)."""
    spec = write_spec(tmp_path, spec_text("nonaffine2", name="refin", reference="input"), "r.yaml")
    folder = built(tmp_path / "gen", spec)
    law = law_of(spec)
    t = np.arange(150) * law.chain.sample_time
    yds = np.stack([0.3 * np.sin(t), 0.3 * np.cos(t), -0.3 * np.sin(t), -0.3 * np.cos(t)], 1)
    xs = np.stack([0.3 + 0.2 * np.sin(2 * t), 0.1 * np.cos(3 * t)], 1)
    np.savetxt(folder / "xy.txt", np.hstack([t[:, None], xs, yds]), fmt="%.17g")
    script = """
    D = load('-ascii', 'xy.txt'); st = refin_mex('init');
    for k = 1:rows(D)
      [u, st, status] = refin_mex('step', st, D(k, 1), D(k, 2:3), D(k, 4:end));
      fprintf('%.17g %d\\n', u, status);
    end
    """
    rows = matrix(octave(folder, script))
    ctrl = build_temporary(law, "double", spec.name).Controller()
    ref = [ctrl.step(t[k], xs[k], yd=yds[k]) for k in range(len(t))]
    assert np.array_equal(rows[:, 0], ref) and np.all(rows[:, 1] == 0)


def test_example_script_and_info(robot, tuned):
    """<name>_example.m runs the spec's whole closed loop (20 s) and ends where `fxtgen
    simulate` does; info describes the controller."""
    out = octave(robot, "robot_link_example").strip().splitlines()
    law = law_of(EXAMPLE)
    ctrl = build_temporary(law, "double", EXAMPLE.name).Controller()
    run = simulate(law, controller=ctrl)
    x_end = [float(v) for v in out[0].split("=")[1].split()]
    assert np.max(np.abs(np.array(x_end) - run.x[-1])) <= 1e-9
    assert out[1].endswith("samples not OK: 0") and out[2].startswith("theta at the saved")
    info = octave(
        robot,
        "i = robot_link_mex('info'); fprintf('%s|%g|%d|%d|%s|%s|%d|%s\\n', i.name, "
        "i.sample_time, i.nx, i.n, strjoin(i.states, ','), i.input, numel(i.parameters), "
        "strjoin(i.status_names, ','));",
    )
    assert info.strip() == "robot_link|0.001|2|2|x1,x2|u|0|OK,NONFINITE,CONSTRAINT,NEWTON"
    tuned_out = octave(tuned, "robot_tuned_example").strip().splitlines()
    assert tuned_out[-1] == "refused: fxtgen:robot_tuned:paramRange"


def test_sanitized_gateway(robot, tuned, recorded, tmp_path):
    """Both gateways rebuilt with AddressSanitizer and UBSan (aborting on the first report;
    Octave's own allocations, the mxArrays, are then checked too) through every misuse above,
    a closed loop with a saved state, and the parameters mid-run: no report, the same
    answers."""
    libs = sanitizer_libs()
    flags = "-g -O1 -fsanitize=address,undefined -fno-sanitize-recover=undefined"
    for folder, name in ((robot, "robot_link"), (tuned, "robot_tuned")):
        for f in (f"{name}_mex.c", f"{name}.c", f"{name}.h"):
            shutil.copy(folder / f, tmp_path / f)
        subprocess.run(
            ["mkoctfile", "--mex", "-o", f"{name}_mex.mex", f"{name}_mex.c", f"{name}.c"],
            cwd=tmp_path,
            env={**os.environ, "CFLAGS": flags, "LDFLAGS": "-fsanitize=address,undefined"},
            check=True,
            capture_output=True,
        )
    np.savetxt(tmp_path / "x.txt", recorded.x, fmt="%.17g")
    script = MISUSE + CLOSED_LOOP % ("0; 0", 300) + PARAMETERS
    proc = subprocess.run(
        ["octave-cli", "--no-gui", "--norc", "-q", "--eval", script],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        env={
            **os.environ,
            "LD_PRELOAD": ":".join(libs),  # the .mex files need the runtimes: they are active
            "ASAN_OPTIONS": "detect_leaks=0:halt_on_error=1",
            "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1",
        },
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "AddressSanitizer" not in proc.stderr and "runtime error" not in proc.stderr
    out = proc.stdout.splitlines()
    assert out[: len(EXPECTED_MISUSE)] == [f"fxtgen:{n}:{w}" for n, w in EXPECTED_MISUSE]
