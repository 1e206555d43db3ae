"""Shared helpers of the benchmarks: machine description, medians, C compilation."""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
CFLAGS = ["-std=c99", "-O2"]


def uncut(make, name):
    """``fxtgen.derive.law.cut_series`` without the cut, for the baseline derivations: the series
    itself (the smooth start's blend computed inline, by the first kernel at every step)."""
    return make(), lambda: None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _gcc_version() -> str:
    try:
        out = subprocess.run(["gcc", "--version"], capture_output=True, text=True, check=True)
        return out.stdout.splitlines()[0]
    except (OSError, subprocess.CalledProcessError):
        return "gcc not found"


def machine() -> dict[str, str]:
    import casadi
    import numpy

    return {
        "cpu": _cpu_model(),
        "cores": str(os.cpu_count()),
        "arch": platform.machine(),
        "kernel": platform.release(),
        "python": sys.version.split()[0],
        "gcc": _gcc_version(),
        "casadi": casadi.__version__,
        "numpy": numpy.__version__,
    }


def machine_line() -> str:
    m = machine()
    return (
        f"Machine: {m['cpu']} ({m['arch']}, {m['cores']} cores, Linux {m['kernel']}); "
        f"Python {m['python']}, {m['gcc']}, CasADi {m['casadi']}, numpy {m['numpy']}."
    )


def write_report(out: str | None, lines: list[str], title: str | None = None) -> None:
    """Write a section's markdown ``lines`` to ``out`` (if given) under the machine line."""
    if out:
        head = [title, ""] if title else []
        Path(out).write_text("\n".join(head + [machine_line(), ""] + lines))


def median(values) -> float:
    return float(statistics.median(values))


def compile_c(
    sources: list[Path], output: Path, include: Path | None = None, flags: list[str] | None = None
) -> None:
    cmd = ["gcc", *(flags or CFLAGS), "-o", str(output), *map(str, sources)]
    if include is not None:
        cmd += ["-I", str(include)]
    subprocess.run(cmd + ["-lm"], check=True)


def table(header: list[str], rows: list[list]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return lines
