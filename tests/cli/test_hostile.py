"""Hostile and careless inputs: one test per family, each asserting the exact
behaviour of the real command line: exit status, the message and the key it names, no
traceback, a time bound (the CPU seconds the command may cost; the wall clock of a busy host
is only a hang guard) and, where files are at stake, that nothing fxtgen did not write was
touched."""

from __future__ import annotations

import os
import re
import resource
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from specs import TINY, snapshot, write

# the fxtgen command in subprocesses on whole specs (15-24 s a test on a loaded host)
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]


def cpu_seconds() -> float:
    """CPU seconds of this process and of its children waited for so far."""
    own, children = (
        resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
    )
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def fxtgen(
    *args: str,
    cwd: Path,
    timeout: float = 60,
    env: dict | None = None,
) -> subprocess.CompletedProcess:
    """The real command line, bounded in time (``timeout`` CPU seconds, compilers included;
    the wall clock only as a hang guard, since a busy host stretches it); never a traceback."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run(
        [sys.executable, "-m", "fxtgen.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=max(600, 10 * timeout),
        env={**os.environ, **(env or {})},
    )
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    assert cpu < timeout, f"fxtgen {' '.join(args)}: {cpu:.1f} s CPU, the bound {timeout} s"
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    return proc


def in_process(capsys, *args: str) -> subprocess.CompletedProcess:
    """The same command through :func:`fxtgen.cli.main.main` in this process (no interpreter start:
    the subprocess cases carry the time bound); never a traceback."""
    from fxtgen.cli import main

    try:
        rc = main(list(args))
    except SystemExit as stop:  # usage mistakes: argparse exits
        rc = stop.code
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err, err
    return subprocess.CompletedProcess(args, rc, out, err)


def leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if ".tmp-" in p.name)


def one_error(proc: subprocess.CompletedProcess, start: str) -> str:
    """The single stderr line, which starts with ``start``; exit status 1."""
    assert proc.returncode == 1, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(start), proc.stderr
    return lines[0]


# ---------------------------------------------------------------- 1: a build deletes user data


def test_1_build_never_replaces_what_fxtgen_did_not_write(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    user = write(tmp_path / "docs" / "notes.md", "my notes\n").parent
    write(user / "sub" / "data.csv", "1,2\n")
    spec = write(tmp_path / "s.yaml", TINY.replace("name: tiny", "name: docs"))
    before = snapshot(user)
    err = one_error(
        fxtgen("build", str(spec), "-o", ".", "--no-compile", cwd=tmp_path, timeout=30),
        "fxtgen: error: refusing to replace docs:",
    )
    assert "no manifest.json of an fxtgen build of 'docs'" in err
    assert snapshot(user) == before and leftovers(tmp_path) == []

    # a real build of it is replaced; one with a user's file added is not (in this process:
    # the real command line refused above, test_6 swaps through it)
    spec = write(tmp_path / "t.yaml", TINY)
    assert in_process(capsys, "build", str(spec), "-o", "out", "--no-compile").returncode == 0
    write(tmp_path / "out" / "tiny" / "mine.txt", "keep\n")
    before = snapshot(tmp_path / "out")
    err = one_error(
        in_process(capsys, "build", str(spec), "-o", "out", "--no-compile"),
        "fxtgen: error: refusing to replace out/tiny:",
    )
    assert err.endswith(
        "it holds files fxtgen did not write: mine.txt (a CMake build tree there is kept; put "
        "anything else beside it, e.g. cmake -S out/tiny -B out/tiny-build); move it away or "
        "choose another output folder (-o)"
    )
    assert snapshot(tmp_path / "out") == before
    (tmp_path / "out" / "tiny" / "mine.txt").unlink()
    assert in_process(capsys, "build", str(spec), "-o", "out", "--no-compile").returncode == 0


def test_1_a_users_cmake_build_tree_inside_a_build_is_kept(tmp_path, capsys, monkeypatch):
    """`cmake -B build` inside a generated folder: the next `fxtgen build` keeps that tree
    (moved into the new build, byte for byte) and it builds the new sources."""
    import shutil

    if shutil.which("cmake") is None:
        pytest.skip("cmake not installed")
    monkeypatch.chdir(tmp_path)
    spec = write(tmp_path / "t.yaml", TINY)
    assert in_process(capsys, "build", str(spec), "-o", "out", "--no-compile").returncode == 0
    src = tmp_path / "out" / "tiny"
    run = dict(capture_output=True, text=True, timeout=120, check=True)
    subprocess.run(["cmake", "-S", str(src), "-B", str(src / "build")], **run)
    subprocess.run(["cmake", "--build", str(src / "build")], **run)
    write(src / "build" / "mine.txt", "keep\n")
    before, old = snapshot(src / "build"), (src / "tiny.c").read_text()
    spec.write_text(TINY.replace("kb: 1.5", "kb: 1.4"))  # a different controller
    assert in_process(capsys, "build", str(spec), "-o", "out", "--no-compile").returncode == 0
    assert snapshot(src / "build") == before and leftovers(tmp_path / "out") == []
    assert (src / "tiny.c").read_text() != old
    subprocess.run(["cmake", "--build", str(src / "build")], **run)  # rebuilds the new C
    assert (src / "build" / "libtiny.a").is_file()


# ------------------------------------------------------------------ 6: an unsafe swap of builds


def test_6_swap_survives_kills_races_and_odd_targets(tmp_path, capsys, monkeypatch):
    spec = write(tmp_path / "t.yaml", TINY)
    out = tmp_path / "out"
    monkeypatch.chdir(tmp_path)
    assert in_process(capsys, "build", str(spec), "-o", "out", "--no-compile").returncode == 0
    good = snapshot(out / "tiny")

    # killed mid-compile (SIGKILL: no cleanup runs): the previous build stays whole, and the
    # next build removes the dead one's temporary
    # compilers that hang or fail on the library only (the stack measurement compiles first)
    cc = write(
        tmp_path / "slowcc", '#!/bin/sh\ncase "$*" in *-shared*) sleep 30;; esac\nexec cc "$@"\n'
    )
    bad_cc = write(
        tmp_path / "badcc", '#!/bin/sh\ncase "$*" in *-shared*) exit 1;; esac\nexec cc "$@"\n'
    )
    cc.chmod(0o755)
    bad_cc.chmod(0o755)
    proc = subprocess.Popen(
        [sys.executable, "-m", "fxtgen.cli", "build", str(spec), "-o", "out"],
        cwd=tmp_path,
        env={**os.environ, "CC": str(cc)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + 120  # a loaded machine; typically 1-2 s
    while not leftovers(out) and time.monotonic() < deadline:
        time.sleep(0.05)
    while not any((out / t / "tiny.c").exists() for t in leftovers(out)):
        assert time.monotonic() < deadline
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(10)
    assert leftovers(out) and snapshot(out / "tiny") == good

    # a build killed between the two renames of the fallback swap (no atomic exchange): the
    # previous build is parked; the next build, even a failing one, puts it back
    parked = out / ".tiny.tmp-dead-previous"
    (out / "tiny").rename(parked)
    one_error(
        fxtgen("build", str(spec), "-o", "out", cwd=tmp_path, env={"CC": str(bad_cc)}),
        "fxtgen: error: compiling tiny.c failed",
    )
    assert snapshot(out / "tiny") == good and leftovers(out) == []

    # three builders racing: every build succeeds, one whole build remains
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "fxtgen.cli",
                "build",
                str(spec),
                "-o",
                "out",
                "--no-compile",
            ],
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(3)
    ]
    results = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], results
    assert snapshot(out / "tiny") == good and leftovers(out) == []

    # a regular file where the build goes, and -o naming a file: refused, nothing touched
    write(tmp_path / "o2" / "tiny", "a file\n")
    one_error(
        in_process(capsys, "build", str(spec), "-o", "o2", "--no-compile"),
        "fxtgen: error: refusing to replace o2/tiny: it is a file, not a build folder",
    )
    assert (tmp_path / "o2" / "tiny").read_text() == "a file\n"
    one_error(
        in_process(capsys, "build", str(spec), "-o", "t.yaml", "--no-compile"),
        "fxtgen: error: cannot write into t.yaml: it is a file, not a folder",
    )
    one_error(
        in_process(capsys, "build", str(spec), "-o", "/proc/fxtgen-no", "--no-compile"),
        "fxtgen: error: /proc/fxtgen-no: ",
    )
    # a full disk: one line; the device is written into, never replaced by a file (nor is a
    # symbolic link replaced: its target gets the report)
    one_error(
        in_process(capsys, "simulate", str(spec), "--t-final", "0.01", "--json", "/dev/full"),
        "fxtgen: error: ",
    )
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode)
    (tmp_path / "link.json").symlink_to("real.json")
    assert (
        in_process(
            capsys, "simulate", str(spec), "--t-final", "0.01", "--json", "link.json"
        ).returncode
        == 0
    )
    assert (tmp_path / "link.json").is_symlink() and (tmp_path / "real.json").stat().st_size
    assert spec.read_text() == TINY


# ------------------------------------------------------ 2: crashes and hangs from small files


def test_2_huge_deep_and_exploding_inputs_stop_at_the_limits(tmp_path, capsys, monkeypatch):
    x1 = "  x1: -x1 + (1 + 0.5*x1^2)*u"
    cases = {
        # 20 000 nested sin( (100 KB): segfaulted; 150 nested: under the size limits
        "sin.yaml": (
            TINY.replace(x1, "  x1: " + "sin(" * 20_000 + "x1" + ")" * 20_000 + "*u"),
            "s.yaml:5:7: dynamics.x1: the expression has 100004 characters, more "
            "than the limit of 20000",
        ),
        "nest.yaml": (
            TINY.replace(x1, "  x1: " + "sin(" * 150 + "x1" + ")" * 150 + "*u"),
            "s.yaml:5:407: dynamics.x1: parentheses, calls, signs and powers nest "
            "deeper than the limit of 100 here",
        ),
        "sum.yaml": (
            TINY.replace(x1, "  x1: " + "+".join(["x1"] * 1500) + "+u"),
            "s.yaml:5:7: dynamics.x1: the expression has 3001 nodes nested 1501 deep; "
            "the limits are 2000 nodes and depth 500",
        ),
        "bomb.yaml": (
            TINY
            + "extra:\n  a: &a [x, x, x, x, x, x, x, x, x]\n"
            + "".join(
                f"  {c}: &{c} [{', '.join(['*' + p] * 9)}]\n"
                for p, c in zip("abcde", "bcdef", strict=True)
            ),
            "s.yaml:16:10: the YAML expands to more than 10000 nodes (aliases count as the "
            "node they name), the limit",
        ),
        "deep.yaml": (
            TINY + "extra: " + "[" * 100_000 + "]" * 100_000 + "\n",
            "s.yaml:11:39: the YAML nests deeper than the limit of 32 levels",
        ),
        "big.yaml": (
            TINY + "#" * (1 << 20) + "\n",
            "s.yaml: the spec is larger than the limit of 1048576 bytes",
        ),
    }
    for name, (text, message) in cases.items():
        spec = write(tmp_path / name / "s.yaml", text)
        monkeypatch.chdir(spec.parent)
        t0 = cpu_seconds()
        proc = (
            fxtgen("check", "s.yaml", cwd=spec.parent, timeout=20)
            if name in ("sin.yaml", "bomb.yaml")
            else in_process(capsys, "check", "s.yaml")
        )
        assert one_error(proc, "s.yaml:") == message, name
        assert cpu_seconds() - t0 < 20
    line = one_error(fxtgen("check", "/dev/zero", cwd=tmp_path, timeout=20), "/dev/zero: ")
    assert line == "/dev/zero: the spec is larger than the limit of 1048576 bytes"


# ------------------------------------------------------------------- 5: unbounded options


def test_5_options_beyond_their_limits_are_spec_errors(tmp_path, capsys, monkeypatch):
    ctl = "controller: {kb: 1.5, nn: {nodes: 3}}"
    write(
        tmp_path / "bad.yaml",
        TINY.replace(
            ctl,
            """controller:
  kb: 1e308
  q: 1e300
  nonsingular: {eps: 1e300}
  nn: {nodes: 1e6, width: 1e-300}
  newton: {max_iter: 2e9, tol: 1e-300}
  sample_time: 1e-300""",
        ),
    )
    proc = fxtgen("check", "bad.yaml", cwd=tmp_path, timeout=20)
    assert proc.returncode == 1 and proc.stdout == ""
    assert proc.stderr.splitlines() == [
        "bad.yaml:11:6: controller.q: 1e300 is beyond the limit q <= 10 (docs/spec.md, Limits)",
        "bad.yaml:10:7: controller.kb: 1e308 is beyond the limit kb <= 1e+12 "
        "(docs/spec.md, Limits)",
        "bad.yaml:12:22: controller.nonsingular.eps: 1e300 is beyond the limit eps <= 10 "
        "(docs/spec.md, Limits)",
        "bad.yaml:13:15: controller.nn.nodes: 1e6 is beyond the limit nodes <= 50 "
        "(docs/spec.md, Limits)",
        "bad.yaml:13:27: controller.nn.width: 1e-300 is below the limit width >= 1e-06 "
        "(docs/spec.md, Limits)",
        "bad.yaml:15:16: controller.sample_time: 1e-300 is below the limit sample_time >= 1e-06 "
        "(docs/spec.md, Limits)",
        "bad.yaml:14:22: controller.newton.max_iter: 2e9 is beyond the limit max_iter <= 1000 "
        "(docs/spec.md, Limits)",
        "bad.yaml:14:32: controller.newton.tol: 1e-300 is below the limit tol >= 1e-15 "
        "(docs/spec.md, Limits)",
    ]
    for h, message in (
        (
            "100",
            "sample_time = 100 is longer than simulation.t_final = 1: not "
            "one sample would be simulated",
        ),
        ("1e-6", ""),
    ):
        spec = write(
            tmp_path / "h.yaml",
            TINY.replace(ctl, f"controller: {{kb: 1.5, sample_time: {h}}}").replace(
                "t_final: 1}", "t_final: 20}" if message == "" else "t_final: 1}"
            ),
        )
        monkeypatch.chdir(tmp_path)
        t0 = cpu_seconds()
        line = one_error(in_process(capsys, "check", "h.yaml"), "h.yaml:9:")
        assert cpu_seconds() - t0 < 20
        assert line.endswith(
            message
            or "controller.sample_time: simulation.t_final / "
            "sample_time = 2e+07 samples, beyond the limit of 1e+07 "
            "(docs/spec.md, Limits)"
        ), line
    assert spec.exists()


# --------------------------------------------------------- 7: verify passes what it did not see


def test_7_verify_fails_what_it_did_not_compare_and_counts_are_checked(
    tmp_path, capsys, monkeypatch
):
    # the true plant leaves the constraint after some 0.05 s: both sides stop there
    spec = write(
        tmp_path / "stop.yaml",
        TINY.replace(
            "simulation:", "plant: {x1: -x1 + (1 + 0.5*x1^2)*u + 40*sin(30*t)}\nsimulation:"
        ),
    )
    proc = fxtgen("verify", "stop.yaml", "--points", "20", cwd=tmp_path, timeout=60)
    assert proc.returncode == 1
    rows = {ln[:52].strip(): ln[52:] for ln in proc.stdout.splitlines()[1:]}
    assert rows["pointwise (20 of 20 admissible points)"].split()[2] == "pass"
    stopped = rows["closed loop (true plant): max |dy|"]
    assert stopped.split()[2] == "FAIL"
    m = re.search(
        r"  (\d+) of 1001 samples compared over 1 s; FAILED to compare the rest: "
        r"both stopped at t = ([0-9.]+) s with status 2$",
        stopped,
    )
    assert m and 0 < int(m[1]) < 1001 and int(m[1]) == round(float(m[2]) / 0.001), stopped
    assert "1001 of 1001 samples compared" in rows["closed loop (nominal model): max |dy|"]
    for args, message in (
        (
            ("verify", "stop.yaml", "--points", "-5"),
            "argument --points: expected a whole "
            "number in 1..1000000, got '-5' (see fxtgen verify --help)",
        ),
        (
            ("simulate", "stop.yaml", "--t-final", "-5"),
            "argument --t-final: expected a "
            "finite number of seconds > 0, got '-5' (see fxtgen simulate --help)",
        ),
        (
            ("simulate", "stop.yaml", "--t-final", "nan"),
            "argument --t-final: expected a "
            "finite number of seconds > 0, got 'nan' (see fxtgen simulate --help)",
        ),
        (
            ("verify", "stop.yaml", "--t-final", "inf"),
            "argument --t-final: expected a "
            "finite number of seconds > 0, got 'inf' (see fxtgen verify --help)",
        ),
        (
            ("simulate", "stop.yaml", "--t-final", "1e-9"),
            "a closed loop over 1e-09 s with "
            "sample time 0.001 s has 0 samples; it needs 1..1e+07 (docs/spec.md, Limits)",
        ),
    ):
        monkeypatch.chdir(tmp_path)
        proc = (
            fxtgen(*args, cwd=tmp_path, timeout=30)
            if args[-1] == "nan"
            else in_process(capsys, *args)
        )
        assert one_error(proc, "fxtgen: error: ") == f"fxtgen: error: {message}"
    assert spec.exists()


# ------------------------------------------------ 3: check passed what was not usable


def variant(tmp_path: Path, file: str, **lines: str) -> Path:
    """TINY with whole top-level lines replaced: variant(..., reference="reference: t")."""
    text = TINY
    for key, line in lines.items():
        old = next(
            ln for ln in TINY.splitlines() if ln.startswith(f"{key}:") or ln.startswith(f"  {key}:")
        )
        text = text.replace(old, line)
    return write(tmp_path / file, text)


def check_refuses(tmp_path: Path, capsys, cases: dict, real: str) -> list[str]:
    """`fxtgen check` on each variant {file: (lines, start of the one error line)}: in this
    process, and ``real`` also through the real command line; the error lines."""
    out = []
    for name, (lines, start) in cases.items():
        variant(tmp_path, name, **lines)
        proc = (
            fxtgen("check", name, cwd=tmp_path, timeout=30)
            if name == real
            else in_process(capsys, "check", name)
        )
        out.append(one_error(proc, start))
    return out


def test_3_check_evaluates_the_model_and_reference_on_the_box(tmp_path, capsys, monkeypatch):
    refused = {
        "sqrt.yaml": (
            {"x1": "  x1: sqrt(x1) + u"},
            "sqrt.yaml:5:7: dynamics.x1: f_1 = (sqrt(x1) + u) is nan on the box, at (x1=-2, u=-10)",
        ),
        "log.yaml": (
            {"x1": "  x1: log(x1 + 2) + u"},
            "log.yaml:5:7: dynamics.x1: f_1 = "
            "(log((x1 + 2.0)) + u) is -inf on the box, at (x1=-2, u=-10)",
        ),
        "pole.yaml": (
            {"x1": "  x1: 0.01/x1 + u"},
            "pole.yaml:5:7: dynamics.x1: f_1 = ((0.01 / x1) + u) is inf on the box, at (x1=0, u=",
        ),
        # CasADi simplifies 0*sqrt(x1 - 3) away; the parsed tree is NaN at x(0)
        "zero.yaml": (
            {"x1": "  x1: -x1 + u + 0*sqrt(x1 - 3)"},
            "zero.yaml:5:7: dynamics.x1: "
            "f_1 = (((-x1) + u) + (0.0 * sqrt((x1 - 3.0)))) is nan at x(0) = "
            "(x1=0.2, u=0)",
        ),
        "jac.yaml": (
            {"x1": "  x1: -x1 + u + x1^0.5", "box": "box: {x1: [0, 2], u: [-10, 10]}"},
            "jac.yaml:5:7: dynamics.x1: df_1/dx1 is inf on the box, at (x1=0, u=",
        ),
        "kink.yaml": (
            {"reference": "reference: 0.5*abs(t - 0.5)"},
            "kink.yaml:6:12: "
            "reference: y_d is not smooth: abs((t - 0.5)) has a kink near t = 0.5 s, "
            "and the chain needs y_d and its first 1 derivatives continuous",
        ),
        "sign.yaml": (
            {"reference": "reference: 0.1*sign(t - 0.3)"},
            "sign.yaml:6:12: "
            "reference: y_d is not smooth: sign((t - 0.3)) has a kink near t = "
            "0.3008 s",
        ),
    }
    monkeypatch.chdir(tmp_path)
    check_refuses(tmp_path, capsys, refused, real="zero.yaml")
    # f_1 and its Jacobian are finite on the box, but x1^1.5 has no second derivative at 0:
    # the chain (alpha_2 differentiates f_1) is not finite there
    write(
        tmp_path / "chain.yaml",
        TINY.replace("states: [x1]", "states: [x1, x2]")
        .replace("  x1: -x1 + (1 + 0.5*x1^2)*u", "  x1: x2 + 0.1*x1^1.5\n  x2: u")
        .replace("[0.2]", "[0.2, 0]")
        .replace("{x1: [-2, 2],", "{x1: [0, 2], x2: [-3, 3],")
        .replace("kb: 1.5", "kb: [3, 20]"),
    )
    line = one_error(
        in_process(capsys, "check", "chain.yaml"),
        "chain.yaml:6:7: dynamics.x2: the chain is not finite at t = ",
    )
    assert "alpha_2 = nan (alpha_2 differentiates f_1..f_2" in line
    # usable, but warned: x(0) outside the box, and a kb that constrains nothing
    variant(
        tmp_path,
        "warn.yaml",
        initial_state="initial_state: [2.5]",
        controller="controller: {kb: 1e9, nn: {nodes: 3}}",
    )
    proc = in_process(capsys, "check", "warn.yaml")
    assert proc.returncode == 3, proc.stderr  # usable with warnings (docs/spec.md)
    assert "spec is usable with " in proc.stdout and "warnings (exit status 3;" in proc.stdout
    warnings = [ln for ln in proc.stdout.splitlines() if ln.startswith("warning: warn.yaml")]
    assert warnings[:2] == [
        "warning: warn.yaml:7:17: initial_state[1]: x(0) has x1 = 2.5, outside its box [-2, 2]: "
        "the checks on the box do not cover where the loop starts",
        "warning: warn.yaml:9:18: controller.kb: kb_1 = 1e+09 is more than 100 times the width "
        "of the box of x1 ([-2, 2]): |z_1| < kb_1 constrains nothing there; the chain is badly "
        "scaled (check the model, the box and x(0))",
    ]


# ---------------------------------------------- 4: names that break the build or the binding


def test_4_names_that_collide_are_refused_before_anything_is_written(tmp_path, capsys, monkeypatch):
    why = {
        "_math": "'_math' starts with '_': the header guard _MATH_H and the macros _MATH_* "
        "would be identifiers reserved for the C implementation",
        "load_and": "the generated symbol load_and_evaluate would collide with an identifier "
        "of the generated code itself",
        "start": "the generated symbol start_metrics would collide",  # sim.c's own
        "math": "math.h would shadow the C standard header <math.h>",
        "numpy": "the binding numpy.py would shadow the module 'numpy' of an installed Python "
        "package (`from numpy import Controller` would import the wrong one)",
        "os": "the binding os.py would shadow the module 'os' of the Python standard library",
        "ctypes": "the binding ctypes.py would shadow the module 'ctypes' of the Python "
        "standard library",
        "a" * 300: f"'{'a' * 20}...' has 300 characters, more than the limit of 64",
    }
    text = "".join(f"{n}\n" for n in why)
    spec = write(tmp_path / "names.txt", text)
    monkeypatch.chdir(tmp_path)
    for name, message in why.items():
        variant(tmp_path, "n.yaml", name=f"name: {name}")
        proc = (
            fxtgen("build", "n.yaml", "-o", "out", cwd=tmp_path, timeout=30)
            if name == "numpy"
            else in_process(capsys, "build", "n.yaml", "-o", "out")
        )
        line = one_error(proc, "n.yaml:1:7: name: name: ")
        assert line.startswith(f"n.yaml:1:7: name: name: {message}"), line
        assert not (tmp_path / "out").exists()
    assert spec.read_text() == text


# ------------------------------------------------------------ 8: errors on the wrong key


def test_8_errors_name_the_key_that_is_wrong(tmp_path, capsys, monkeypatch):
    cases = {
        # an overflowing constant in the dynamics (was: controller.kb: infeasible start)
        "big.yaml": (
            {"x1": "  x1: -x1 + u + 1e200*1e200*x1"},
            "big.yaml:5:7: dynamics.x1: f_1 "
            "= (((-x1) + u) + ((1e+200 * 1e+200) * x1)) is inf at x(0) = (x1=0.2, u=0)",
        ),
        # f singular exactly at x(0)
        "pole.yaml": (
            {"x1": "  x1: -x1 + u/(x1 - 0.2)"},
            "pole.yaml:5:7: dynamics.x1: f_1 = "
            "((-x1) + (u / (x1 - 0.2))) is nan at x(0) = (x1=0.2, u=0)",
        ),
        # sqrt(t): y_d' is infinite at t = 0
        "sqrt.yaml": (
            {"reference": "reference: 0.5*sqrt(t)"},
            "sqrt.yaml:6:12: reference: "
            "y_d'(t) is inf at t = 0 s: the chain needs y_d and its first 1 "
            "derivatives finite on [0, 1] s",
        ),
        # a real infeasible start still says so, with |z_1(0)| >= 0
        "kb.yaml": (
            {
                "initial_state": "initial_state: [-1.9]",
                "controller": "controller: {kb: 1.5, nn: {nodes: 3}, transition: 0}",
            },
            "kb.yaml:9:18: controller.kb: "
            "infeasible start: |z_1(0)| = 1.9 is not < kb_1 = 1.5; kb_1 = 3.8 would do",
        ),
    }
    monkeypatch.chdir(tmp_path)
    lines = check_refuses(tmp_path, capsys, cases, real="sqrt.yaml")
    assert [ln for ln in lines if "controller.kb" in ln] == [lines[-1]]


def test_deepest_allowed_expressions_need_no_recursion_limit(tmp_path):
    """Expressions at the parser's nesting and depth limits go through check and a build with
    Python's default recursion limit: fxtgen does not raise it behind its users' backs."""
    sum_chain = "+".join(["x1"] * 480)  # 959 nodes nested ~480 deep
    nested = "sin(" * 95 + "x1" + ")" * 95  # 95 nested calls
    spec = write(
        tmp_path / "deep.yaml",
        TINY.replace(
            "  x1: -x1 + (1 + 0.5*x1^2)*u",
            f"  x1: -x1 + (1 + 0.5*x1^2)*u + 0*({sum_chain}) + 0.01*{nested}",
        ),
    )
    probe = (
        "import sys; from fxtgen.cli import main; "
        f"rc = main(['build', {str(spec)!r}, '-o', 'out']); "
        "assert sys.getrecursionlimit() == 1000, sys.getrecursionlimit(); sys.exit(rc)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, cwd=tmp_path, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert (tmp_path / "out" / "tiny" / "tiny.c").is_file()
