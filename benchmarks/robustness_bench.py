"""CPU of `fxtgen robustness`: a cold simulator cache (every law variant compiled), then warm.

Each run is the command itself in a subprocess (``fxtgen -q robustness SPEC --law both ...``)
with ``FXTGEN_SIM_CACHE`` a fresh folder; CPU is user + system of the process and everything
under it (gcc, Dask's workers and their forkserver, which this script reaps as a child
subreaper on Linux), from ``resource.getrusage(RUSAGE_CHILDREN)``.

    python benchmarks/robustness_bench.py [--spec examples/paper_example_a.yaml]
        [--cases default] [--no-margin] [--workers K] [--out F]
"""

from __future__ import annotations

import argparse
import ctypes
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import EXAMPLES, table, write_report  # noqa: E402


def _subreaper() -> bool:
    """Make this process the reaper of its orphaned descendants (Linux): Dask's workers are
    forked from a forkserver that the command does not wait for, so their CPU reaches
    RUSAGE_CHILDREN only when this process waits for them."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(36, 1, 0, 0, 0) == 0  # PR_SET_CHILD_SUBREAPER
    except (OSError, AttributeError):
        return False


def _reap(seconds: float = 60.0) -> None:
    """Wait for every descendant left behind (the forkserver and its workers)."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            time.sleep(0.05)


def _run(cmd: list[str], cache: str) -> tuple[float, float]:
    """(CPU s, wall s) of one command run to completion, with every process under it."""
    reaper = _subreaper()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    env = {**os.environ, "FXTGEN_SIM_CACHE": cache}
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env=env)
    if reaper:
        _reap()
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return cpu, wall


def main(argv=None) -> list[str]:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default=str(EXAMPLES / "paper_example_a.yaml"))
    ap.add_argument("--cases", default="default")
    ap.add_argument("--law", default="both")
    ap.add_argument("--no-margin", action="store_true")
    ap.add_argument("--workers", default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    cmd = [
        sys.executable,
        "-m",
        "fxtgen",
        "-q",
        "robustness",
        args.spec,
        "--law",
        args.law,
        "--cases",
        args.cases,
    ]
    cmd += ["--no-margin"] if args.no_margin else []
    cmd += ["--workers", args.workers] if args.workers else []
    rows = []
    with tempfile.TemporaryDirectory(prefix="fxtgen-bench-") as tmp:
        cache = str(Path(tmp) / "cache")
        for label in ("cold cache", "warm cache"):
            cpu, wall = _run(cmd, cache)
            rows.append([label, f"{cpu:.1f}", f"{wall:.1f}"])
    lines = [
        f"`{' '.join(['fxtgen', *cmd[3:]])}`",
        "",
        *table(["run", "CPU s (self + children)", "wall s"], rows),
    ]
    print("\n".join(lines))
    write_report(args.out, lines, "Robustness battery")
    return lines


if __name__ == "__main__":
    main()
