"""Static and dynamic checks of the generated C.

* cppcheck + MISRA C 2012 addon (fxtgen/misra.py): the hand-written template parts have no
  finding at all; findings inside the printed kernels only in rules of the deviation record
  (docs/misra-deviations.md). `fxtgen build --misra` writes misra-report.txt.
* AddressSanitizer + UBSan (-fno-sanitize-recover=all): a closed loop of every example replayed
  through the controller (states recorded from the double binding), and the fault cases (NaN
  input, state outside the constraint, warm start 1e300, NaN theta / last_u).
* libFuzzer (clang -fsanitize=fuzzer,address,undefined) on the step function with arbitrary
  bytes as t, x and the whole state struct: no crash, no UB, u finite, status in range.
  Bounded by FXT_FUZZ_SECONDS (default 5 s per target, ~10^5 inputs; a bug planted in the fault
  path is found within ~2 10^4, test_fuzz_finds_a_planted_bug); longer runs:
  tests/codegen/fuzz/fuzz_step.c.
* The float build of the paper example still meets its tracking criterion.

Strict gcc/clang compiles (-Wconversion -Wshadow, -Wdouble-promotion -Wfloat-conversion for
float) are in tests/codegen/test_codegen.py::test_compiles_strictly.
"""

from __future__ import annotations

import functools
import math
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

from fxtgen.cli import main
from fxtgen.codegen import misra
from fxtgen.codegen.build import Codegen
from fxtgen.pipeline import prepare

pytestmark = pytest.mark.slow  # cppcheck with the MISRA addon, libFuzzer builds and runs

ROOT = Path(__file__).resolve().parents[2]
FUZZ = ROOT / "tests" / "codegen" / "fuzz"
EXAMPLES = ("paper_example_a", "robot_link", "nonaffine_benchmark", "robot_link_blf")
PRECISIONS = ("double", "float")
SANITIZE = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer"]
#: file:line in the sanitizers' reports; full -g doubled the CPU of the -O1 fuzz build of the
#: paper example (measured 15 s, 10 s with line tables only, 7 s without)
DEBUG = "-gline-tables-only"
FUZZ_SECONDS = int(os.environ.get("FXT_FUZZ_SECONDS", "5"))
SAN_ENV = {
    "ASAN_OPTIONS": "detect_leaks=1:abort_on_error=1",
    "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1",
}


@functools.cache
def law_of(example: str):
    return prepare(str(ROOT / "examples" / f"{example}.yaml")).law


@functools.cache
def codegen(example: str, precision: str) -> Codegen:
    return Codegen(law_of(example), precision, f"{example}.yaml")


def write_build(example: str, precision: str, directory: Path) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    for name, text in codegen(example, precision).render().items():
        (directory / name).write_text(text)
    return directory


def need(tool: str) -> str:
    exe = shutil.which(tool)
    if exe is None:
        pytest.skip(f"{tool} not installed (.ci/run installs it)")
    return exe


def glue_flags(example: str, directory: Path) -> list[str]:
    law = law_of(example)
    flags = [
        "-I",
        str(directory),
        "-I",
        str(FUZZ),
        f"-DCTRL={example}",
        f"-DCTRL_UP={example.upper()}",
        f'-DCTRL_HEADER="{example}.h"',
    ]
    if law.na:
        flags.append("-DCTRL_NA=1")
    if law.chain.reference is None:
        flags.append("-DCTRL_REF=1")
    return flags


def sanitizer_findings(text: str) -> list[str]:
    return [
        ln
        for ln in text.splitlines()
        if re.search(r"AddressSanitizer|LeakSanitizer|runtime error:|UndefinedBehavior", ln)
    ]


# --------------------------------------------------------------------------------------------
# cppcheck + MISRA C 2012
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("example", EXAMPLES)
def test_misra_template_parts_clean(example, precision):
    need("cppcheck")
    res = misra.check_codegen(codegen(example, precision))
    assert res.kernel_lines, "no kernel located in the .c"
    report = misra.format_report(res)
    assert res.of("template") == [], report
    assert res.undocumented() == [], report


def test_misra_kernel_attribution_can_fail(tmp_path):
    """A finding planted in a kernel is attributed to it, one in a template part is not."""
    need("cppcheck")
    gen = codegen("robot_link", "double")
    files = gen.render()
    kernels = gen.context()["kernels"]
    c = files["robot_link.c"]
    first = kernels[0]
    planted = first.replace("{\n", "{\n    goto done;\ndone:\n", 1)  # rule 15.1 in a kernel
    files["robot_link.c"] = c.replace(first, planted).replace(
        "int robot_link_init(robot_link_state *st)\n{\n",
        "int robot_link_init(robot_link_state *st)\n{\n    goto start;\nstart:\n",
    )
    kernels = [planted, *kernels[1:]]
    res = misra.check_files(files, "robot_link", kernels)
    rules = {(f.part, f.id) for f in res.findings}
    assert ("kernel", "misra-c2012-15.1") in rules, res.findings
    assert ("template", "misra-c2012-15.1") in rules, res.findings
    assert res.undocumented(), "15.1 must not be an accepted kernel deviation"


def test_deviation_record_lists_every_accepted_rule():
    doc = (ROOT / "docs" / "misra-deviations.md").read_text()
    for rule in misra.KERNEL_DEVIATIONS:
        assert f"| {rule.removeprefix('misra-c2012-')} |" in doc, rule


def test_build_misra_writes_report(tmp_path, capsys):
    need("cppcheck")
    spec = ROOT / "examples" / "robot_link.yaml"
    assert main(["build", str(spec), "-o", str(tmp_path / "plain"), "--no-compile"]) == 0
    assert not (tmp_path / "plain" / "robot_link" / misra.REPORT).exists()
    assert main(["build", str(spec), "-o", str(tmp_path), "--no-compile", "--misra"]) == 0
    report = (tmp_path / "robot_link" / misra.REPORT).read_text()
    assert "hand-written template parts: 0 findings" in report, report
    assert "printed kernels" in report
    # the report is an extra file: the generated sources are the golden ones
    golden = ROOT / "generated" / "robot_link"
    for name in ("robot_link.c", "robot_link.h", "manifest.json"):
        assert (tmp_path / "robot_link" / name).read_bytes() == (golden / name).read_bytes()


# --------------------------------------------------------------------------------------------
# sanitizers
# --------------------------------------------------------------------------------------------


def _script(example: str) -> tuple[str, list[tuple[int, float | None]]]:
    """A sanitizer script: the closed loop recorded through the double binding, then faults.

    Returns (script, expected [(status, u or None)] per sample line)."""
    from fxtgen.codegen.loader import build_temporary
    from fxtgen.reference import Reference
    from fxtgen.sim.closed_loop import plant_rk4

    law = law_of(example)
    ch = law.chain
    h = ch.sample_time
    binding = build_temporary(law, "double", f"{example}.yaml")
    c = binding.Controller()
    rk4 = plant_rk4(ch, h)
    x = np.array(ch.initial_state, float)
    lines, expect = [], []
    steps = int(round(2.0 / h))
    for k in range(steps):
        t = k * h
        u = c.step(t, x)
        lines.append("S " + " ".join(repr(float(v)) for v in (t, *x)))
        expect.append((c.status, u))
        x = np.asarray(rk4(t, x, u), float).ravel()
    t = steps * h
    good = " ".join(repr(float(v)) for v in x)
    y_ref = float(Reference(ch).yd_derivatives(t)[0])
    out = x.copy()
    out[0] = y_ref + 1.5 * ch.steps[0].kb
    faults = [
        (f"S {t!r} nan {' '.join(repr(float(v)) for v in x[1:])}", 1),
        (f"S inf {good}", 1),
        ("S " + " ".join(repr(float(v)) for v in (t, *out)), 2),
    ]
    for text, code in faults:
        lines.append(text)
        expect.append((code, None))
    if law.na:
        lines.append("W 1e300")
        lines.append(f"S {t!r} {good}")
        expect.append((3, None))
        lines.append("W 0")
    lines.append(f"D {t!r} {good}")
    expect.append((0, None))
    lines += [
        "T nan",
        f"S {t!r} {good}",
        "L nan",
        f"S {t!r} {good}",
        f"D {t!r} {good}",
        "R",
        f"S {t!r} {good}",
    ]
    expect += [
        (1, None),
        (1, 0.0 if not ch.extended else ch.u0),
        (1, 0.0 if not ch.extended else ch.u0),
        (0, None),
    ]
    return "\n".join(lines) + "\n", expect


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("example", EXAMPLES)
def test_sanitizers_closed_loop_and_faults(example, precision, tmp_path):
    cc = shutil.which("clang") or need("gcc")
    d = write_build(example, precision, tmp_path / example)
    exe = tmp_path / "driver"
    # -O0: the sanitizers instrument every access and operation at any level; -O1 made the
    # compile 4x the CPU (paper example 12.7 s -> 3.2 s) for a script that runs in 0.5 s
    cmd = [
        cc,
        "-std=c99",
        DEBUG,
        "-O0",
        *SANITIZE,
        "-Wall",
        "-Wextra",
        "-Werror",
        *glue_flags(example, d),
        str(FUZZ / "sanitize_driver.c"),
        str(d / f"{example}.c"),
        "-lm",
        "-o",
        str(exe),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, f"{' '.join(cmd)}:\n{proc.stderr}"
    script, expect = _script(example)
    (tmp_path / "script.txt").write_text(script)
    run = subprocess.run(
        [str(exe), str(tmp_path / "script.txt")],
        capture_output=True,
        text=True,
        env={**os.environ, **SAN_ENV},
        timeout=300,
    )
    assert sanitizer_findings(run.stderr) == [], run.stderr[-4000:]
    assert run.returncode == 0, run.stderr[-4000:]
    got = [(int(a), float(b)) for a, b in (ln.split() for ln in run.stdout.splitlines())]
    assert len(got) == len(expect)
    assert all(math.isfinite(u) for _, u in got)
    tol = 1e-9 if precision == "double" else 5e-2
    n_loop = int(round(2.0 / law_of(example).chain.sample_time))
    for k, ((status, u), (est, eu)) in enumerate(zip(got, expect, strict=True)):
        if precision == "float" and k < n_loop:
            continue  # the float build need not follow the double states' statuses bit by bit
        assert status == est, (k, status, est, script.splitlines()[k])
        if eu is not None and not (precision == "float" and k < n_loop):
            assert abs(u - eu) <= tol * max(1.0, abs(eu)), (k, u, eu)
    if precision == "double":
        for k in range(n_loop):
            assert got[k][0] == expect[k][0]
            assert abs(got[k][1] - expect[k][1]) <= tol * max(1.0, abs(expect[k][1])), k


# --------------------------------------------------------------------------------------------
# libFuzzer
# --------------------------------------------------------------------------------------------


@functools.cache
def _libfuzzer_works() -> bool:
    """Whether clang links a libFuzzer target (probed once per process)."""
    with tempfile.TemporaryDirectory(prefix="fxt-probe-") as tmp:
        src = Path(tmp) / "probe.c"
        src.write_text(
            "#include <stddef.h>\n#include <stdint.h>\n"
            "int LLVMFuzzerTestOneInput(const uint8_t *d, size_t n);\n"
            "int LLVMFuzzerTestOneInput(const uint8_t *d, size_t n)"
            "{ (void)d; (void)n; return 0; }\n"
        )
        proc = subprocess.run(
            ["clang", "-fsanitize=fuzzer", str(src), "-o", str(Path(tmp) / "p")],
            capture_output=True,
            text=True,
        )
    return proc.returncode == 0


def _fuzz(example: str, precision: str, tmp_path: Path, plant=None):
    """Build the fuzz target of ``example`` (its .c passed through ``plant`` first, if given)
    and run it for FXT_FUZZ_SECONDS (libFuzzer; a random driver without it): the finished run,
    whether libFuzzer ran it."""
    d = write_build(example, precision, tmp_path / example)
    if plant is not None:
        c = d / f"{example}.c"
        c.write_text(plant(c.read_text()))
    exe = tmp_path / "fuzz"
    env = {**os.environ, **SAN_ENV}
    libfuzzer = bool(shutil.which("clang")) and _libfuzzer_works()
    if libfuzzer:
        cmd = [
            "clang",
            "-std=c99",
            DEBUG,
            "-O1",
            "-fsanitize=fuzzer,address,undefined",
            "-fno-sanitize-recover=all",
            *glue_flags(example, d),
            str(FUZZ / "fuzz_step.c"),
            str(d / f"{example}.c"),
            "-lm",
            "-o",
            str(exe),
        ]
        run_cmd = [
            str(exe),
            f"-max_total_time={FUZZ_SECONDS}",
            "-print_final_stats=1",
            f"-artifact_prefix={tmp_path}/",
            "-timeout=10",
            "-rss_limit_mb=2048",
        ]
    else:
        cc = shutil.which("clang") or need("gcc")
        cmd = [
            cc,
            "-std=c99",
            DEBUG,
            "-O1",
            *SANITIZE,
            "-DFXT_RANDOM_DRIVER",
            *glue_flags(example, d),
            str(FUZZ / "fuzz_step.c"),
            str(d / f"{example}.c"),
            "-lm",
            "-o",
            str(exe),
        ]
        run_cmd = [str(exe)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, f"{' '.join(cmd)}:\n{proc.stderr}"
    run = subprocess.run(
        run_cmd, capture_output=True, text=True, env=env, timeout=FUZZ_SECONDS + 300
    )
    return run, libfuzzer


@pytest.mark.slow
@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("example", ["paper_example_a", "robot_link"])
def test_fuzz_step(example, precision, tmp_path):
    """Bounded libFuzzer run (FXT_FUZZ_SECONDS, default 5 s); a random driver without it."""
    run, _ = _fuzz(example, precision, tmp_path)
    execs = re.search(r"stat::number_of_executed_units:\s*(\d+)", run.stderr)
    print(
        f"\nfuzz {example} {precision}: {execs.group(1) if execs else 'random driver'} "
        f"executions in {FUZZ_SECONDS} s"
    )
    assert run.returncode == 0 and sanitizer_findings(run.stderr) == [], run.stderr[-6000:]
    assert not list(tmp_path.glob("crash-*")), run.stderr[-6000:]


@pytest.mark.slow
def test_fuzz_finds_a_planted_bug(tmp_path):
    """The budget still finds a real bug: the fault output returning last_u unchecked (a NaN
    last_u in the state struct, then any faulting input: a non-finite u) is caught within
    FXT_FUZZ_SECONDS (measured: ~2 10^4 inputs, 0.3 s of CPU)."""
    guard = "    if (isfinite(st->last_u) != 0) {\n        u = st->last_u;"

    def plant(c: str) -> str:
        assert guard in c
        return c.replace(guard, "    if (1) {\n        u = st->last_u;")

    run, libfuzzer = _fuzz("robot_link", "double", tmp_path, plant)
    assert run.returncode != 0, run.stderr[-3000:]
    if libfuzzer:
        assert list(tmp_path.glob("crash-*")), run.stderr[-3000:]


# --------------------------------------------------------------------------------------------
# float build: tracking criterion
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_float_paper_example_tracks():
    """The float controller in closed loop: nominal model max |y - y_d| over t >= 5 s below 1e-3;
    true plant (model error) on [10, 20] s within 5 % of the double build's."""
    from fxtgen.codegen.loader import build_temporary
    from fxtgen.report.metrics import max_abs_error_window
    from fxtgen.sim.closed_loop import simulate

    spec = str(ROOT / "examples" / "paper_example_a.yaml")
    nominal = prepare(spec, nominal=True).law
    traj = simulate(nominal, controller=build_temporary(nominal, "float").Controller())
    assert traj.message is None, traj.message
    late = traj.t >= 5.0
    err = float(np.max(np.abs(traj.y[late] - traj.yd[late])))
    true = law_of("paper_example_a")
    traj_true = simulate(true, controller=build_temporary(true, "float").Controller())
    assert traj_true.message is None, traj_true.message
    err_true = max_abs_error_window(traj_true, 10, 20)
    double = simulate(true, controller=build_temporary(true, "double").Controller())
    err_double = max_abs_error_window(double, 10, 20)
    print(
        f"\nfloat paper_example_a: nominal max |y - y_d| over t >= 5 s = {err:.3g}; "
        f"true plant on [10, 20] s = {err_true:.3g} (double {err_double:.3g})"
    )
    assert err < 1e-3
    # the true plant tracks as the double build does (measured: 0.025878 vs 0.025878)
    assert abs(err_true - err_double) <= 0.05 * err_double
