"""`fxtgen init NAME`: the starter spec checks clean, its main.c compiles strictly against the
generated controller and its loop tracks the plant; init never replaces anything."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from fxtgen.cli.main import main

COMPILERS = [c for c in ("gcc", "clang") if shutil.which(c)]


@pytest.fixture(scope="module")
def starter(tmp_path_factory):
    root = tmp_path_factory.mktemp("init")
    assert main(["init", "servo", "-o", str(root / "servo")]) == 0
    folder = root / "servo"
    assert sorted(p.name for p in folder.iterdir()) == ["Makefile", "main.c", "servo.yaml"]
    assert (
        main(
            [
                "--quiet",
                "build",
                str(folder / "servo.yaml"),
                "-o",
                str(folder / "generated"),
                "--no-compile",
            ]
        )
        == 0
    )
    return folder


def test_the_starter_spec_is_commented_and_checks_clean(starter, capsys):
    text = (starter / "servo.yaml").read_text()
    assert text.startswith("# servo: a starter spec written by `fxtgen init`")
    assert "docs/getting-started.md" in text and "constraints:" in text
    capsys.readouterr()
    assert main(["--quiet", "check", "--no-margin", str(starter / "servo.yaml")]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "spec is usable"


@pytest.mark.skipif(not COMPILERS, reason="no C compiler")
@pytest.mark.parametrize("compiler", COMPILERS)
def test_main_c_compiles_strictly_and_its_loop_tracks(starter, compiler, tmp_path):
    """The closed loop of main.c (the generated C against the spec's true plant, RK4 with the
    input held, 10 s at 1 ms): every sample OK, |y - y_d| over the last 2 s within 1e-4 m
    (measured 9.1e-6; the band the spec asks for is 2e-2)."""
    exe = tmp_path / "demo"
    subprocess.run(
        [
            compiler,
            "-std=c99",
            "-O2",
            "-Wall",
            "-Wextra",
            "-Wpedantic",
            "-Werror",
            f"-I{starter / 'generated' / 'servo'}",
            str(starter / "main.c"),
            str(starter / "generated" / "servo" / "servo.c"),
            "-lm",
            "-o",
            str(exe),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stdout + run.stderr
    last = run.stdout.splitlines()[-1]
    found = re.fullmatch(r"max \|y - y_d\| over the last 2 s: (\S+); samples not OK: 0", last)
    assert found, last
    assert float(found.group(1)) < 1e-4
    assert run.stdout.count("status 0") == 11  # one line per second, 0..10 s


def test_init_never_replaces_and_refuses_bad_names(tmp_path, capsys):
    target = tmp_path / "taken"
    target.mkdir()
    (target / "keep.txt").write_text("mine")
    assert main(["init", "servo", "-o", str(target)]) == 1
    err = capsys.readouterr().err
    assert err.strip().endswith("never replaces one (give another NAME or -o DIR)")
    assert err.count("\n") == 1 and "Traceback" not in err
    assert [p.name for p in target.iterdir()] == ["keep.txt"]
    assert main(["init", "math", "-o", str(tmp_path / "m")]) == 1
    assert "math.h would shadow the C standard header" in capsys.readouterr().err
    assert main(["init", "2x", "-o", str(tmp_path / "n")]) == 1
    assert "not a valid name" in capsys.readouterr().err
    assert not (tmp_path / "m").exists() and not (tmp_path / "n").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]  # no temporary left
