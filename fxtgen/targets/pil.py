"""`fxtgen pil`: processor-in-the-loop test of the generated C on an emulated Cortex-M4F.

1. A host closed loop (the host build of the controller, same precision, driving the true plant
   through :func:`fxtgen.sim.closed_loop.plant_rk4`) records (t_k, x_k, u_k).
2. The same controller is cross-compiled with arm-none-eabi-gcc for the board, linked with a
   generated harness (templates/pil/) and run under qemu-system-arm with semihosting: it reads
   the recorded (t_k, x_k) from a host file, steps through them with its own internal states
   (open-loop replay) and writes u_k back.
3. Target u is compared with the host u and with the numpy reference
   (:class:`fxtgen.reference.ReferenceController` stepping the same samples); code size and the
   step function's stack (static call chain of the .su/.ci files, and measured by stack
   painting) are reported. See docs/pil.md.
"""

from __future__ import annotations

import math
import shutil
import struct
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fxtgen import progress
from fxtgen.codegen.build import STRICT_FLAGS, BuildError, Codegen
from fxtgen.codegen.stack import static_stack
from fxtgen.derive.law import Law
from fxtgen.errors import FxtError
from fxtgen.output import Folder, check_folder, seal, write_folder
from fxtgen.reference import ReferenceController
from fxtgen.sim.closed_loop import plant_rk4
from fxtgen.templating import environment
from fxtgen.version import __version__

PACKAGES = ("gcc-arm-none-eabi", "libnewlib-arm-none-eabi", "qemu-system-arm")
TOOLS = ("arm-none-eabi-gcc", "arm-none-eabi-size", "qemu-system-arm")
INPUT_FILE, OUTPUT_FILE = "pil_in.bin", "pil_out.bin"
#: bytes of stack painted below main's frame; the measured step stack must stay below it
PAINT_BYTES = 32768


@dataclass(frozen=True)
class Board:
    machine: str
    cflags: tuple[str, ...]
    linker_script: str


BOARDS = {
    "mps2-an386": Board(
        "mps2-an386",
        ("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"),
        "mps2.ld.j2",
    ),
}

#: Relative errors |a - b| / max(1, |b|) over the replayed samples, for the spec's whole horizon;
#: measured values in docs/pil.md. double: the M4F's FPU is single precision, so double is
#: libgcc's IEEE soft-float (+ - * / correctly rounded, as on x86-64); newlib's libm differs
#: from glibc's in last bits, and a last-bit difference can end Newton (stop at a relative
#: residual of 1e-12) on a different iterate; carried by the adaptive states: measured 1.4e-10
#: over 20 s (paper_example_a), 1.7e-13 (robot_link). float: the float noise floor is amplified
#: by the fractional powers |zeta|^p near the settled state; the host float build is as far from
#: the reference (0.35 over 20 s) as the target (0.35), and target vs host reaches 0.088.
TOLERANCES = {
    "double": {"target_vs_host": 1e-9, "target_vs_reference": 1e-8},
    "float": {"target_vs_host": 0.15, "target_vs_reference": 0.5},
}


class ToolchainMissing(FxtError):
    """arm-none-eabi-gcc or qemu-system-arm is not installed."""


class PilError(FxtError):
    """The target run failed (timeout, fault, bad exit status, short output)."""


def check_toolchain() -> dict[str, str]:
    """Path of every tool, or a ToolchainMissing naming the Debian packages to install."""
    found = {tool: shutil.which(tool) for tool in TOOLS}
    missing = [tool for tool, path in found.items() if path is None]
    if missing:
        raise ToolchainMissing(
            f"fxtgen pil needs {', '.join(missing)} (not found on PATH). Install the Debian "
            f"packages {' '.join(PACKAGES)}:\n"
            f"    apt-get update && apt-get install -y {' '.join(PACKAGES)}"
        )
    return found


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size == 0:
        return 0.0
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))))


def _yd(chain, t: float) -> np.ndarray | None:
    """y_d derivatives supplied at run time (`reference: input`): the signal of fxtgen verify."""
    if chain.reference is not None:
        return None
    return np.array([math.sin(t + j * math.pi / 2) for j in range(chain.N + 1)])


def record_closed_loop(law: Law, binding, t_final: float) -> dict:
    """Host closed loop: the host build drives the true plant; (t, x, yd, u, status) per sample.

    Stops after the first non-OK sample (kept, so the target must reproduce the code too) or a
    non-finite plant state.
    """
    ch = law.chain
    h = ch.sample_time
    rk4 = plant_rk4(ch, h)
    c = binding.Controller()
    x = np.array(ch.initial_state, float)
    ts, xs, yds, us, sts = [], [], [], [], []
    message = None
    for k in progress.bar(range(int(round(t_final / h)) + 1), "pil: host loop", unit="sample"):
        t = k * h
        yd = _yd(ch, t)
        u = c.step(t, x, yd) if yd is not None else c.step(t, x)
        ts.append(t)
        xs.append(x.copy())
        yds.append(yd if yd is not None else np.zeros(0))
        us.append(u)
        sts.append(c.status)
        if c.status != 0:
            message = f"host loop stopped at t = {t:.4g} s with status {c.status}"
            break
        x = np.asarray(rk4(t, x, u), float).ravel()
        if not np.all(np.isfinite(x)):
            message = f"plant state non-finite after t = {t:.4g} s"
            break
    return {
        "t": np.array(ts),
        "x": np.array(xs).reshape(-1, ch.n),
        "yd": np.array(yds).reshape(len(ts), -1),
        "u": np.array(us),
        "status": np.array(sts, dtype=int),
        "message": message,
    }


def reference_replay(law: Law, rec: dict) -> tuple[np.ndarray, np.ndarray]:
    """The numpy reference stepping the recorded samples with its own internal states."""
    r = ReferenceController(law.chain)
    u = np.zeros(rec["t"].size)
    st = np.zeros(rec["t"].size, dtype=int)
    for k, t in enumerate(progress.bar(rec["t"], "pil: reference", unit="sample")):
        yd = rec["yd"][k] if rec["yd"].shape[1] else None
        u[k] = r.step(float(t), rec["x"][k], yd)
        st[k] = r.status
    return u, st


# ---- cross build --------------------------------------------------------------------------


def _run(cmd: list[str], cwd: Path, what: str, timeout: float = 300) -> str:
    with progress.stage(f"pil: {what}"):
        return _run_quietly(cmd, cwd, what, timeout)


def _run_quietly(cmd: list[str], cwd: Path, what: str, timeout: float) -> str:
    try:
        proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as err:
        raise PilError(f"{what} timed out after {timeout:g} s ({' '.join(cmd)})") from err
    if proc.returncode != 0:
        raise BuildError(f"{what} failed ({' '.join(cmd)}):\n{proc.stderr}{proc.stdout}")
    return proc.stdout


def render_harness(gen: Codegen) -> dict[str, str]:
    """startup.c, the linker script and pil_main.c for the controller of ``gen``."""
    env = environment("pil")
    ch = gen.chain
    ctx = gen.context()
    ctx.update(
        banner_text=f"generated by fxtgen {__version__} pil for {gen.name}",
        input_file=INPUT_FILE,
        output_file=OUTPUT_FILE,
        paint=PAINT_BYTES,
        rec=1 + ch.n + (ch.N + 1 if ch.reference is None else 0),
    )
    return {
        "startup.c": env.get_template("startup.c.j2").render(**ctx),
        "board.ld": env.get_template("mps2.ld.j2").render(**ctx),
        "pil_main.c": env.get_template("pil_main.c.j2").render(**ctx),
    }


def _sizes(size_tool: str, path: Path, cwd: Path) -> dict[str, int]:
    line = _run([size_tool, str(path)], cwd, "arm-none-eabi-size").strip().splitlines()[-1]
    text, data, bss = (int(v) for v in line.split()[:3])
    return {"text": text, "data": data, "bss": bss}


def cross_build(gen: Codegen, board: Board, work: Path, tools: dict[str, str]) -> dict:
    """Write and cross-compile controller + harness in ``work``; sizes and static stack."""
    cc = tools["arm-none-eabi-gcc"]
    name = gen.name
    files = {k: v for k, v in gen.render().items() if k.endswith((".c", ".h"))}
    files.update(render_harness(gen))
    for fname, text in files.items():
        (work / fname).write_text(text)
    arch = list(board.cflags)
    strict = [*STRICT_FLAGS, "-Wdouble-promotion", "-Wshadow"]
    common = [*arch, "-O2", "-ffunction-sections", "-fdata-sections"]
    _run(
        [
            cc,
            *common,
            *strict,
            "-fstack-usage",
            "-fcallgraph-info=su",
            "-c",
            f"{name}.c",
            "-o",
            f"{name}.o",
        ],
        work,
        f"cross-compiling {name}.c",
    )
    _run(
        [cc, *common, *strict, "-c", "pil_main.c", "-o", "pil_main.o"],
        work,
        "cross-compiling the PIL harness",
    )
    # board support: GNU inline asm and function addresses in the vector table (not ISO C)
    _run(
        [
            cc,
            *common,
            "-std=gnu99",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-c",
            "startup.c",
            "-o",
            "startup.o",
        ],
        work,
        "cross-compiling startup.c",
    )
    _run(
        [
            cc,
            *arch,
            "--specs=rdimon.specs",
            "-Wl,--gc-sections",
            "-T",
            "board.ld",
            "startup.o",
            "pil_main.o",
            f"{name}.o",
            "-lm",
            "-o",
            "pil.elf",
        ],
        work,
        "linking pil.elf",
    )
    size = tools["arm-none-eabi-size"]
    step = f"{name}_step_ref" if gen.chain.reference is None else f"{name}_step"
    return {
        "controller_object": _sizes(size, work / f"{name}.o", work),
        "image": _sizes(size, work / "pil.elf", work),
        "stack_static": static_stack(work / f"{name}.su", work / f"{name}.ci", step),
        "step_function": step,
    }


def run_target(board: Board, work: Path, rec: dict, qemu: str, timeout: float) -> dict:
    """Run pil.elf under QEMU on the recorded samples; target u, status and measured stack."""
    n = rec["t"].size
    rows = np.hstack([rec["t"][:, None], rec["x"], rec["yd"]]).astype("<f8")
    (work / INPUT_FILE).write_bytes(struct.pack("<2d", n, rows.shape[1]) + rows.tobytes())
    out = work / OUTPUT_FILE
    out.unlink(missing_ok=True)
    cmd = [
        qemu,
        "-M",
        board.machine,
        "-nographic",
        "-monitor",
        "none",
        "-serial",
        "none",
        "-semihosting-config",
        "enable=on,target=native",
        "-kernel",
        "pil.elf",
    ]
    t0 = time.perf_counter()
    try:
        with progress.stage(f"pil: {n} samples on QEMU {board.machine}"):
            proc = subprocess.run(
                cmd,
                cwd=work,
                stdin=subprocess.DEVNULL,
                capture_output=True,
                text=True,
                timeout=timeout,
            )
    except subprocess.TimeoutExpired as err:
        raise PilError(
            f"target run timed out after {timeout:g} s ({' '.join(cmd)} in {work})"
        ) from err
    seconds = time.perf_counter() - t0
    log = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0:
        what = "CPU fault" if proc.returncode == 99 else f"exit status {proc.returncode}"
        raise PilError(f"target run failed ({what}):\n{log}")
    data = np.frombuffer(out.read_bytes(), dtype="<f8") if out.exists() else np.zeros(0)
    if data.size != 3 + 2 * n or int(data[0]) != n:
        raise PilError(
            f"target wrote {data.size} values to {OUTPUT_FILE}, expected {3 + 2 * n}:\n{log}"
        )
    pairs = data[3:].reshape(n, 2)
    return {
        "u": pairs[:, 0].copy(),
        "status": pairs[:, 1].astype(int),
        "stack_measured": int(data[1]),
        "stack_overflowed_paint": bool(data[2]),
        "seconds": seconds,
        "log": log,
    }


#: ``pil --keep DIR``: the target build and run, every file listed in its manifest.json
KEPT = Folder("a PIL run of fxtgen", "PIL folder", fields={"kind": "pil"}, option="--keep")


def pil(
    law: Law,
    spec_file: str,
    precision: str = "double",
    board: str = "mps2-an386",
    t_final: float | None = None,
    keep: str | Path | None = None,
    timeout: float | None = None,
) -> dict:
    """The whole PIL run; a JSON-ready result with ``passed``."""
    from fxtgen.codegen.loader import build_temporary

    if board not in BOARDS:
        raise FxtError(f"unknown board {board!r}; known: {', '.join(BOARDS)}")
    if keep is not None:
        check_folder(keep, KEPT)
    tools = check_toolchain()
    brd = BOARDS[board]
    ch = law.chain
    t_final = ch.t_final if t_final is None else float(t_final)
    if not t_final >= 0:
        raise FxtError(f"--t-final must be >= 0, not {t_final}")
    gen = Codegen(law, precision, spec_file)
    t0 = time.perf_counter()
    rec = record_closed_loop(law, build_temporary(law, precision, spec_file), t_final)
    t_host = time.perf_counter() - t0
    t0 = time.perf_counter()
    u_ref, st_ref = reference_replay(law, rec)
    t_ref = time.perf_counter() - t0
    n = rec["t"].size
    done: dict = {}

    def on_target(work: Path) -> None:
        t0 = time.perf_counter()
        done["build"] = cross_build(gen, brd, work, tools)
        done["t_build"] = time.perf_counter() - t0
        done["target"] = run_target(
            brd,
            work,
            rec,
            tools["qemu-system-arm"],
            timeout if timeout is not None else 60.0 + 5e-3 * n,
        )

    if keep is None:
        with tempfile.TemporaryDirectory(prefix="fxtgen-pil-") as work:
            on_target(Path(work))
    else:  # kept even when the run fails: it is there to be looked at
        failed: list[FxtError] = []

        def kept(work: Path) -> None:
            try:
                on_target(work)
            except FxtError as err:
                failed.append(err)
            seal(work, KEPT)

        write_folder(keep, {}, KEPT, build=kept)
        if failed:
            raise failed[0]
    build, t_build, tgt = done["build"], done["t_build"], done["target"]
    tol = TOLERANCES[precision]
    status_ok = {
        "host": bool(np.array_equal(tgt["status"], rec["status"])),
        "reference": bool(np.array_equal(tgt["status"], st_ref)),
    }
    e_host = _rel(tgt["u"], rec["u"]) if status_ok["host"] else math.inf
    e_ref = _rel(tgt["u"], u_ref) if status_ok["reference"] else math.inf
    checks = [
        {
            "check": "target vs host: max |du| / max(1, |u|)",
            "max_error": e_host,
            "tolerance": tol["target_vs_host"],
            "pass": bool(e_host <= tol["target_vs_host"]),
        },
        {
            "check": "target vs reference: max |du| / max(1, |u|)",
            "max_error": e_ref,
            "tolerance": tol["target_vs_reference"],
            "pass": bool(e_ref <= tol["target_vs_reference"]),
        },
        {
            "check": "measured step stack within the painted area",
            "max_error": float(tgt["stack_measured"]),
            "tolerance": float(PAINT_BYTES),
            "pass": not tgt["stack_overflowed_paint"],
        },
    ]
    return {
        "spec": spec_file,
        "name": gen.name,
        "precision": precision,
        "board": board,
        "cflags": [*brd.cflags, "-O2", "-std=c99"],
        "samples": int(n),
        "t_final": t_final,
        "sample_time": ch.sample_time,
        "host_loop": rec["message"] or "complete",
        "status_match": status_ok,
        "errors": {
            "target_vs_host": e_host,
            "target_vs_reference": e_ref,
            "host_vs_reference": _rel(rec["u"], u_ref),
        },
        "tolerances": tol,
        "checks": checks,
        "size": {"controller_object": build["controller_object"], "image": build["image"]},
        "stack": {
            "step_function": build["step_function"],
            "static_bytes": build["stack_static"]["bytes"],
            "static_path": build["stack_static"]["path"],
            "static_bounded": build["stack_static"]["bounded"],
            "external_calls": build["stack_static"]["external"],
            "measured_bytes": tgt["stack_measured"],
        },
        "seconds": {
            "host_loop": t_host,
            "reference": t_ref,
            "cross_build": t_build,
            "target_run": tgt["seconds"],
        },
        "target_log": tgt["log"],
        "passed": all(c["pass"] for c in checks),
    }


def format_report(r: dict) -> str:
    def sz(d):
        return f"text {d['text']}, data {d['data']}, bss {d['bss']}"

    st = r["stack"]
    lines = [
        f"PIL {r['name']} ({r['precision']}) on {r['board']}: {r['samples']} samples over "
        f"{r['t_final']:g} s (host loop: {r['host_loop']})",
        f"  controller object: {sz(r['size']['controller_object'])} bytes",
        f"  whole image:       {sz(r['size']['image'])} bytes",
        f"  step stack: static call chain {st['static_bytes']} bytes "
        f"({' -> '.join(st['static_path'])}; excludes {len(st['external_calls'])} library "
        f"functions), measured {st['measured_bytes']} bytes (with libm/libgcc)",
        "  time: " + ", ".join(f"{k} {v:.2f} s" for k, v in r["seconds"].items()),
        f"{'check':<46} {'max error':>11} {'tolerance':>10}  result",
    ]
    for c in r["checks"]:
        lines.append(
            f"{c['check']:<46} {c['max_error']:>11.3g} {c['tolerance']:>10.3g}  "
            f"{'pass' if c['pass'] else 'FAIL'}"
        )
    lines.append(f"(host vs reference, for scale: {r['errors']['host_vs_reference']:.3g})")
    return "\n".join(lines)


def json_ready(r: dict) -> dict:
    """Infinite errors (status mismatch) become None."""

    def fix(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, list):
            return [fix(x) for x in v]
        return v

    return fix(r)
