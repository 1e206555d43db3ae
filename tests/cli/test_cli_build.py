"""`fxtgen build` / `fxtgen verify` / `fxtgen.load` end to end: located errors without a
traceback, atomic output (a failing or interrupted build leaves the previous one untouched),
the verification report, loading a build directory."""

from __future__ import annotations

import hashlib
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
from specs import snapshot

import fxtgen
import fxtgen.codegen.build as codegen
import fxtgen.output as output
from fxtgen.cli import main

ROOT = Path(__file__).resolve().parents[2]
ROBOT = ROOT / "examples" / "robot_link.yaml"
PAPER = ROOT / "examples" / "paper_example_a.yaml"


def strays(parent: Path, name: str) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith(f".{name}."))


# --------------------------------------------------------------------------------------------
# bad specs
# --------------------------------------------------------------------------------------------


def unknown_name_spec(tmp_path: Path) -> tuple[Path, int, int, str]:
    text = ROBOT.read_text()
    old = "u/M - 0.5*m*g*l*sin(x1)/M\n"
    assert old in text
    text = text.replace(old, "u/M - 0.5*m*g*l*sin(x1)/Mq\n")
    lines = text.splitlines()
    line = next(i for i, ln in enumerate(lines) if ln.strip().startswith("x2: u/M"))
    path = tmp_path / "unknown_name.yaml"
    path.write_text(text)
    return path, line + 1, lines[line].index("Mq") + 1, "unknown name 'Mq'"


def infeasible_kb_spec(tmp_path: Path) -> tuple[Path, int, int, str]:
    text = PAPER.read_text()
    assert "kb: [1.5, 5, 50]" in text
    # z_1(0) = 1 = kb_1 (without the smooth start, which makes z_1(0) = 0)
    text = text.replace("kb: [1.5, 5, 50]", "kb: [1, 5, 50]\n  transition: 0")
    lines = text.splitlines()
    line = next(i for i, ln in enumerate(lines) if ln.strip().startswith("kb: [1, 5, 50]"))
    path = tmp_path / "infeasible_kb.yaml"
    path.write_text(text)
    return path, line + 1, lines[line].index("[") + 1, "infeasible"


BAD_SPECS = {"unknown_name": unknown_name_spec, "infeasible_kb": infeasible_kb_spec}


@pytest.mark.parametrize("kind", sorted(BAD_SPECS))
def test_build_bad_spec_in_process(kind, tmp_path, capsys):
    spec, line, col, message = BAD_SPECS[kind](tmp_path)
    out = tmp_path / "out"
    rc = main(["build", str(spec), "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 1
    assert f"{spec.name}:{line}:{col}:" in err, err
    assert message in err
    assert "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("kind", sorted(BAD_SPECS))
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_build_bad_spec_subprocess(kind, tmp_path):
    """The real command line: exit status 1, one located message, nothing written."""
    spec, line, col, message = BAD_SPECS[kind](tmp_path)
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "fxtgen.cli", "build", str(spec), "-o", str(out)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert proc.returncode == 1, proc.stderr
    assert re.search(
        rf"{re.escape(str(spec.name))}:{line}:{col}: .*{re.escape(message)}", proc.stderr
    ), proc.stderr
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    assert proc.stdout == ""
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [spec.name]


def test_build_missing_spec(tmp_path, capsys):
    rc = main(["build", str(tmp_path / "nope.yaml"), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 1 and "nope.yaml" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------------
# atomic output
# --------------------------------------------------------------------------------------------


@pytest.fixture
def previous(tmp_path, capsys):
    """A compiled build of robot_link in tmp_path/out/robot_link and its bytes."""
    out = tmp_path / "out"
    assert main(["build", str(ROBOT), "-o", str(out)]) == 0, capsys.readouterr().err
    target = out / "robot_link"
    before = snapshot(target)
    assert "librobot_link.so" in before and "robot_link.c" in before
    # mark it as an earlier fxtgen's (its manifest lists the marked text), so that a rebuild
    # that silently succeeded would be noticed
    marked = before["robot_link.c"].decode() + "/* old */\n"
    (target / "robot_link.c").write_text(marked)
    manifest = json.loads(before["manifest.json"])
    manifest["files"]["robot_link.c"] = hashlib.sha256(marked.encode()).hexdigest()
    (target / "manifest.json").write_text(json.dumps(manifest))
    return out, target, snapshot(target)


def test_compile_failure_keeps_previous(previous, monkeypatch, capsys):
    out, target, before = previous

    def boom(*args, **kwargs):
        raise codegen.BuildError("compiling robot_link.c failed: simulated")

    monkeypatch.setattr(codegen, "_compile", boom)
    rc = main(["build", str(ROBOT), "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "simulated" in err and "Traceback" not in err
    assert snapshot(target) == before
    assert strays(out, "robot_link") == []


def test_unexpected_compile_exception_keeps_previous(previous, monkeypatch, capsys):
    out, target, before = previous

    def boom(*args, **kwargs):
        raise RuntimeError("toolchain exploded")

    monkeypatch.setattr(codegen, "_compile", boom)
    with pytest.raises(RuntimeError, match="toolchain exploded"):
        main(["--debug", "build", str(ROBOT), "-o", str(out)])
    assert snapshot(target) == before
    assert strays(out, "robot_link") == []
    assert main(["build", str(ROBOT), "-o", str(out)]) == 1  # without --debug: one line
    assert capsys.readouterr().err == (
        "fxtgen: error: internal error (RuntimeError: toolchain "
        "exploded); rerun with --debug for the traceback and "
        "please report it\n"
    )
    assert snapshot(target) == before
    assert strays(out, "robot_link") == []


def test_interrupt_while_writing_keeps_previous(previous, monkeypatch):
    out, target, before = previous
    real = Path.write_text
    calls = []

    def write_text(self, *args, **kwargs):
        calls.append(self.name)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", write_text)
    with pytest.raises(KeyboardInterrupt):
        main(["build", str(ROBOT), "-o", str(out), "--no-compile"])
    assert len(calls) == 3  # really interrupted midway, with two files already written
    assert snapshot(target) == before
    assert strays(out, "robot_link") == []


def test_interrupt_while_rendering_keeps_previous(previous, monkeypatch):
    out, target, before = previous

    def render(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(codegen.Codegen, "render", render)
    with pytest.raises(KeyboardInterrupt):
        main(["build", str(ROBOT), "-o", str(out)])
    assert snapshot(target) == before
    assert strays(out, "robot_link") == []


def test_interrupt_during_swap_keeps_previous(previous, monkeypatch):
    out, target, before = previous

    def exchange(a, b):
        raise KeyboardInterrupt

    monkeypatch.setattr(output, "_exchange", exchange)
    with pytest.raises(KeyboardInterrupt):
        main(["build", str(ROBOT), "-o", str(out), "--no-compile"])
    assert target.is_dir() and snapshot(target) == before
    assert strays(out, "robot_link") == []


def test_two_rename_swap_without_exchange(previous, monkeypatch, capsys):
    """Where the kernel has no atomic exchange: two renames, and the result is the same."""
    out, target, before = previous
    monkeypatch.setattr(output, "_exchange", lambda a, b: False)
    assert main(["build", str(ROBOT), "-o", str(out), "--no-compile"]) == 0, capsys.readouterr().err
    assert "/* old */" not in (target / "robot_link.c").read_text()
    assert strays(out, "robot_link") == []


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_successful_rebuild_replaces_previous(previous, capsys):
    out, target, before = previous
    assert main(["build", str(ROBOT), "-o", str(out)]) == 0, capsys.readouterr().err
    after = snapshot(target)
    assert after["robot_link.c"] != before["robot_link.c"]  # the marker is gone
    assert not after["robot_link.c"].endswith(b"/* old */\n")
    assert strays(out, "robot_link") == []


# --------------------------------------------------------------------------------------------
# verify and load
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.slow  # a whole fxtgen verify
def test_verify_cli_json(tmp_path, capsys):
    out = tmp_path / "out.json"
    rc = main(["verify", str(ROBOT), "--points", "100", "--t-final", "1", "--json", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    report = json.loads(out.read_text())
    checks = report["checks"]
    names = [c["check"] for c in checks]
    assert "pointwise (100 of 100 admissible points)" in names, names
    # du, dtheta, dy: the C simulator's loop replayed against the reference
    assert sum(n.startswith("closed loop (true plant)") for n in names) == 3
    assert sum(n.startswith("closed loop (nominal model)") for n in names) == 3
    assert sum(n.startswith("fault") for n in names) >= 2
    for c in checks:
        assert c["pass"] is True, c
        assert math.isfinite(c["max_error"]) and c["max_error"] <= c["tolerance"], c
        assert c["check"] in text
    assert report["passed"] is True
    assert "1001 of 1001 samples compared over 1 s" in json.dumps(checks)


def test_load_compiles_and_steps(tmp_path, capsys):
    assert main(["build", str(ROBOT), "-o", str(tmp_path), "--no-compile"]) == 0
    d = tmp_path / "robot_link"
    assert not (d / "librobot_link.so").exists()
    mod = fxtgen.load(d)
    assert (d / "librobot_link.so").exists()
    assert mod.NAME == "robot_link" and mod.PRECISION == "double"
    c = mod.Controller()
    us = [c.step(k * mod.SAMPLE_TIME, [0.01, 0.0]) for k in range(10)]
    assert c.status == mod.OK
    assert all(math.isfinite(u) for u in us) and any(u != 0 for u in us)
    # a second load of the same directory reuses the library and gives the same numbers
    c2 = fxtgen.load(d).Controller()
    assert [c2.step(k * mod.SAMPLE_TIME, [0.01, 0.0]) for k in range(10)] == us


def test_load_float_build(tmp_path):
    assert main(["build", str(ROBOT), "-o", str(tmp_path), "--precision", "float"]) == 0
    mod = fxtgen.load(tmp_path / "robot_link")
    assert mod.PRECISION == "float"
    c = mod.Controller()
    u = c.step(0.0, [0.01, 0.0])
    assert c.status == mod.OK and math.isfinite(u)
