"""The ``fxtgen`` command ended early by the shell: Ctrl-C and a closed pipe (cli.run)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # signals to fxtgen subprocesses mid-run

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _as_from_a_terminal() -> None:
    """A shell's foreground command starts with SIGINT at its default; a test runner started
    in the background (`make test &`) has it ignored, and Python keeps an ignored SIGINT."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _fxtgen(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "fxtgen.cli", *args],
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_as_from_a_terminal,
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


def test_ctrl_c_of_the_process_group_ends_dask_workers_quietly(tmp_path):
    """A terminal's Ctrl-C reaches every process of the group: the campaign's local Dask
    worker processes too. They ignore it (only fxtgen ends them), so the one line
    `fxtgen: interrupted` is all that is printed (they printed a KeyboardInterrupt traceback
    each, and the client a `Task exception was never retrieved`)."""
    proc = _fxtgen(
        "campaign",
        str(EXAMPLES / "robot_link.yaml"),
        "--samples",
        "2000",
        "--workers",
        "2",
        "--out",
        str(tmp_path / "c"),
        stdout=subprocess.DEVNULL,
        cwd=tmp_path,
        start_new_session=True,
    )
    end = time.monotonic() + 180
    while time.monotonic() < end and proc.poll() is None:  # the cluster's workers are up
        group = subprocess.run(["pgrep", "-g", str(proc.pid)], capture_output=True, text=True)
        if len(group.stdout.split()) >= 4:
            break
        time.sleep(0.2)
    assert proc.poll() is None
    err = None
    for _ in range(60):  # pressed again until it ends (one press while the cluster starts is lost)
        os.killpg(proc.pid, signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=3)
            break
        except subprocess.TimeoutExpired:
            pass
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "never retrieved" not in err, err[-3000:]
    assert err.strip().splitlines()[-1] == "fxtgen: interrupted"
    assert not (tmp_path / "c").exists()
