"""fxtgen.progress: bars on stderr only, off when stderr is not a terminal or after --quiet,
forced by FXTGEN_PROGRESS; stdout untouched."""

from __future__ import annotations

import io
import sys
import time
from pathlib import Path

import pytest

from fxtgen import progress
from fxtgen.cli import main


class FakeTty(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def tty(monkeypatch):
    """A terminal as stderr (set in the test itself: pytest's capture swaps sys.stderr between
    fixture setup and the test call)."""
    monkeypatch.delenv("FXTGEN_PROGRESS", raising=False)
    progress.set_quiet(False)  # an in-process `fxtgen -q` run of an earlier test leaves it set
    err = FakeTty()
    yield lambda: monkeypatch.setattr(sys, "stderr", err) or err
    progress.set_quiet(False)


@pytest.fixture(autouse=True)
def no_delay(monkeypatch):
    monkeypatch.setattr(progress, "DELAY", 0.0)


def run(n: int = 7) -> int:
    total = 0
    for k in progress.bar(range(n), "sum", unit="term"):
        total += k
    with progress.stage("compile thing.c"):
        total += 1
    return total


def test_quick_work_draws_nothing_slow_stage_ticks(tty, monkeypatch):
    tty = tty()
    monkeypatch.setattr(progress, "DELAY", 30.0)  # quick however busy the host is
    assert run() == 22 and tty.getvalue() == ""
    monkeypatch.setattr(progress, "DELAY", 0.2)
    with progress.stage("slow"):  # the stage ticks every DELAY; a busy host only delays them
        deadline = time.monotonic() + 60.0
        while tty.getvalue().count("slow: 00:00") < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
    assert tty.getvalue().count("slow: 00:00") >= 2


def test_bar_on_a_terminal(tty, monkeypatch):
    tty = tty()
    out = io.StringIO()
    monkeypatch.setattr(sys, "stdout", out)
    assert run() == 22
    err = tty.getvalue()
    assert "sum" in err and "0/7" in err and "term" in err and "compile thing.c" in err
    assert out.getvalue() == ""


def test_quiet_and_not_a_terminal(tty, monkeypatch):
    tty = tty()
    progress.set_quiet(True)
    assert run() == 22 and tty.getvalue() == ""
    progress.set_quiet(False)
    plain = io.StringIO()
    monkeypatch.setattr(sys, "stderr", plain)
    assert run() == 22 and plain.getvalue() == ""


def test_note_follows_the_same_rule(tty, monkeypatch):
    tty = tty()
    progress.note("case noise: done")
    assert tty.getvalue() == "case noise: done\n"
    progress.set_quiet(True)
    progress.note("hidden")
    assert tty.getvalue() == "case noise: done\n"


def test_forced_by_environment(tty, monkeypatch):
    tty = tty()
    monkeypatch.setenv("FXTGEN_PROGRESS", "0")
    assert run() == 22 and tty.getvalue() == ""
    plain = io.StringIO()
    monkeypatch.setattr(sys, "stderr", plain)
    monkeypatch.setenv("FXTGEN_PROGRESS", "1")
    progress.set_quiet(True)
    assert run() == 22 and "0/7" in plain.getvalue()


def test_cli_quiet_flag(tty, tmp_path):
    tty()
    assert main(["--quiet", "check", str(tmp_path / "missing.yaml")]) == 1
    assert not progress.enabled()
    progress.set_quiet(False)
    assert progress.enabled()


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_simulate_reports_derive_compile_and_samples(tty, monkeypatch, tmp_path):
    from fxtgen.codegen import loader

    # a real compile (not the test run's shared one, tests/conftest.py), whose progress it reads
    real = getattr(loader.build_temporary, "__wrapped__", loader.build_temporary)
    monkeypatch.setattr(loader, "build_temporary", real)
    tty = tty()
    out = io.StringIO()
    monkeypatch.setattr(sys, "stdout", out)
    spec = Path(__file__).resolve().parents[2] / "examples" / "robot_link.yaml"
    assert main(["simulate", str(spec), "--t-final", "0.05"]) == 0
    err = tty.getvalue()
    for what in (
        "derive robot_link",
        "compile robot_link.c",
        "simulate robot_link",
        "/51",
        "sample",
    ):
        assert what in err, what
    assert "derive" not in out.getvalue() and "max" in out.getvalue()
    progress.set_quiet(True)
    tty.truncate(0)
    assert main(["--quiet", "simulate", str(spec), "--t-final", "0.05"]) == 0
    assert tty.getvalue() == ""
