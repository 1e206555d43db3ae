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

:func:`footprint` is the same cross-compile of the controller object alone (flash and static
RAM per precision and optimisation level; `fxtgen build` and `fxtgen pil` print it).
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import struct
import subprocess
import tempfile
import time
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


@dataclasses.dataclass(frozen=True)
class Board:
    machine: str
    cpu: str
    cflags: tuple[str, ...]
    linker_script: str


BOARDS = {
    "mps2-an386": Board(
        "mps2-an386",
        "Cortex-M4F",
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


def check_toolchain(tools: tuple[str, ...] = TOOLS) -> dict[str, str]:
    """Path of every tool, or a ToolchainMissing naming the Debian packages to install."""
    found = {tool: shutil.which(tool) for tool in tools}
    missing = [tool for tool, path in found.items() if path is None]
    if missing:
        raise ToolchainMissing(
            f"fxtgen pil needs {', '.join(missing)} (not found on PATH). Install the Debian "
            f"packages {' '.join(PACKAGES)}:\n"
            f"    apt-get update && apt-get install -y {' '.join(PACKAGES)}"
        )
    return {tool: path for tool, path in found.items() if path is not None}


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


def object_size(size_tool: str, path: Path, cwd: Path) -> dict[str, int]:
    """text, data and bss bytes of an object or image (arm-none-eabi-size, Berkeley format:
    text is every read-only allocated section, code and constants)."""
    line = _run([size_tool, str(path)], cwd, "arm-none-eabi-size").strip().splitlines()[-1]
    text, data, bss = (int(v) for v in line.split()[:3])
    return {"text": text, "data": data, "bss": bss}


_STRICT = [*STRICT_FLAGS, "-Wdouble-promotion", "-Wshadow"]
_SECTIONS = ["-ffunction-sections", "-fdata-sections"]
#: the compile options an optimisation level stands for: -Os without gcc's tree sinking and
#: second scheduling pass, which grow the generated straight-line kernels (float -Os flash of
#: the paper example 20006 -> 19266 B, three-mass 99194 -> 95054 B; every example 2-4 %)
OPT_FLAGS = {"-Os": ("-Os", "-fno-tree-sink", "-fno-schedule-insns2")}


def _write_controller(gen: Codegen, work: Path) -> None:
    for fname, text in gen.render().items():
        if fname.endswith((".c", ".h")):
            (work / fname).write_text(text)


def _compile_controller(gen: Codegen, board: Board, work: Path, cc: str, opt: str) -> dict:
    """``<name>.o`` for ``board`` at ``opt`` (its C written in ``work`` before); the step's
    static stack from the compile's .su/.ci files."""
    name = gen.name
    _run(
        [cc, *board.cflags, *OPT_FLAGS.get(opt, (opt,)), *_SECTIONS, *_STRICT]
        + ["-fstack-usage", "-fcallgraph-info=su"]
        + ["-c", f"{name}.c", "-o", f"{name}.o"],
        work,
        f"cross-compiling {name}.c ({opt})",
    )
    return static_stack(work / f"{name}.su", work / f"{name}.ci", gen.step_function)


@dataclasses.dataclass(frozen=True)
class Footprint:
    """The controller object on the board: flash = text + data, static RAM = data + bss (the
    caller's state struct and the step's stack come on top)."""

    cpu: str
    precision: str
    opt: str
    text: int
    data: int
    bss: int
    #: the step's static call chain in bytes (libm/libgcc frames excluded)
    stack_static: int
    #: painted on the target by `fxtgen pil`, with libm/libgcc; None when not run
    stack_measured: int | None = None

    @property
    def flash(self) -> int:
        return self.text + self.data

    @property
    def ram(self) -> int:
        return self.data + self.bss

    def line(self) -> str:
        stack = f"step stack {self.stack_static} B static call chain"
        if self.stack_measured is not None:
            stack += f", {self.stack_measured} B measured"
        return (
            f"{self.cpu} {self.precision} {self.opt}: flash {self.flash / 1024:.1f} KiB "
            f"(text {self.text} B + data {self.data} B), RAM {self.ram} B static "
            f"(data + bss) + {stack}"
        )


def _footprint(gen: Codegen, board: Board, work: Path, size: str, opt: str, stack: dict):
    sz = object_size(size, work / f"{gen.name}.o", work)
    return Footprint(
        board.cpu, gen.precision, opt, sz["text"], sz["data"], sz["bss"], stack["bytes"]
    )


def footprint(gen: Codegen, opt: str = "-Os", board: str = "mps2-an386") -> Footprint:
    """Flash and static RAM of ``gen``'s controller object cross-compiled for ``board`` at
    ``opt`` (pil's compile and flags; arm-none-eabi-size); ToolchainMissing without the tools."""
    tools = check_toolchain(("arm-none-eabi-gcc", "arm-none-eabi-size"))
    brd = BOARDS[board]
    with tempfile.TemporaryDirectory(prefix="fxtgen-size-") as tmp:
        work = Path(tmp)
        _write_controller(gen, work)
        stack = _compile_controller(gen, brd, work, tools["arm-none-eabi-gcc"], opt)
        return _footprint(gen, brd, work, tools["arm-none-eabi-size"], opt, stack)


def cross_build(gen: Codegen, board: Board, work: Path, tools: dict[str, str]) -> dict:
    """Write and cross-compile controller + harness in ``work``; sizes and static stack."""
    cc = tools["arm-none-eabi-gcc"]
    name = gen.name
    _write_controller(gen, work)
    for fname, text in render_harness(gen).items():
        (work / fname).write_text(text)
    arch = list(board.cflags)
    common = [*arch, "-O2", *_SECTIONS]
    stack = _compile_controller(gen, board, work, cc, "-O2")
    _run(
        [cc, *common, *_STRICT, "-c", "pil_main.c", "-o", "pil_main.o"],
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
    return {
        "controller_object": object_size(size, work / f"{name}.o", work),
        "image": object_size(size, work / "pil.elf", work),
        "stack_static": stack,
        "step_function": gen.step_function,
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
    """The whole PIL run; a JSON-ready result with ``passed``. One function on purpose: the
    host loop, the cross build, the QEMU run and the comparisons are the steps of docs/pil.md
    in that order, each a few lines over the helpers above."""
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
        done["footprint_O2"] = _footprint(
            gen, brd, work, tools["arm-none-eabi-size"], "-O2", done["build"]["stack_static"]
        )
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
    footprints = [
        dataclasses.replace(done["footprint_O2"], stack_measured=tgt["stack_measured"]),
        footprint(gen, "-Os", board),
    ]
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
        "footprint": [
            {**dataclasses.asdict(f), "flash": f.flash, "ram": f.ram, "line": f.line()}
            for f in footprints
        ],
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
        *(f"  {f['line']}" for f in r["footprint"]),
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
