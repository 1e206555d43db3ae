"""The ``fxtgen`` command ended early by the shell: Ctrl-C and a closed pipe (cli.run)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _fxtgen(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "fxtgen.cli", *args],
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def _working(proc: subprocess.Popen, limit: float = 120.0) -> bool:
    """True once ``proc`` runs a command (CasADi is loaded lazily, inside main's handlers)."""
    end = time.monotonic() + limit
    while time.monotonic() < end and proc.poll() is None:
        try:
            if "casadi" in Path(f"/proc/{proc.pid}/maps").read_text():
                return True
        except OSError:
            pass
        time.sleep(0.05)
    return False


def test_ctrl_c_ends_without_traceback(tmp_path):
    proc = _fxtgen(
        "robustness",
        str(EXAMPLES / "paper_example_a.yaml"),
        "--no-margin",
        stdout=subprocess.DEVNULL,
        cwd=tmp_path,
    )
    assert _working(proc)
    time.sleep(0.5)
    assert proc.poll() is None  # the battery takes tens of seconds: still running
    os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "fxtgen: interrupted"
    assert "Traceback" not in err


def test_closed_pipe_ends_quietly(tmp_path):
    proc = _fxtgen(
        "check",
        str(EXAMPLES / "robot_link.yaml"),
        "--no-margin",
        stdout=subprocess.PIPE,
        cwd=tmp_path,
    )
    proc.stdout.close()  # the reader is gone before the first line is written (`| head -0`)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 141, err
    assert err == ""


def test_errors_still_reported(tmp_path):
    """The wrapper changes nothing for ordinary failures: one line, exit 1."""
    proc = _fxtgen("check", str(tmp_path / "missing.yaml"), stdout=subprocess.PIPE)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1
    assert len(err.strip().splitlines()) == 1 and "missing.yaml" in err
    assert "Traceback" not in err
