"""Golden builds: `fxtgen build examples/<x>.yaml --no-compile` must reproduce the committed
generated/<x>/ byte for byte. After an intended change of the generated code, rewrite them with
`pytest tests/codegen/test_golden.py --update-golden` and review the diff."""

from __future__ import annotations

import fnmatch
import shutil
from pathlib import Path

import pytest

from fxtgen.cli import main

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "generated"
#: Every example has a golden build (a new example without one fails test_golden).
EXAMPLES = tuple(sorted(p.stem for p in (ROOT / "examples").glob("*.yaml")))
#: Build products next to the sources: never compared, never committed.
IGNORED = ("lib*.so", "*.o", "*.a")


def ignored(name: str) -> bool:
    return any(fnmatch.fnmatch(name, pat) for pat in IGNORED)


def tree(directory: Path) -> dict[str, bytes]:
    return {
        p.relative_to(directory).as_posix(): p.read_bytes()
        for p in sorted(directory.rglob("*"))
        if p.is_file() and not ignored(p.name)
    }


def test_ignore_patterns():
    assert ignored("librobot_link.so") and ignored("robot_link.o")
    assert ignored("robot_link.pic.o") and ignored("librobot_link.a")
    assert not ignored("robot_link.c") and not ignored("manifest.json")


@pytest.mark.parametrize("example", EXAMPLES)
def test_golden(example, tmp_path, request, capsys):
    rc = main(
        ["build", str(ROOT / "examples" / f"{example}.yaml"), "-o", str(tmp_path), "--no-compile"]
    )
    assert rc == 0, capsys.readouterr().err
    fresh = tree(tmp_path / example)
    assert f"{example}.c" in fresh and "manifest.json" in fresh
    golden_dir = GOLDEN / example
    if request.config.getoption("--update-golden"):
        golden_dir.mkdir(parents=True, exist_ok=True)
        for name in tree(golden_dir):
            if name not in fresh:
                (golden_dir / name).unlink()
        for name, data in fresh.items():
            (golden_dir / name).parent.mkdir(parents=True, exist_ok=True)
            (golden_dir / name).write_bytes(data)
        assert tree(golden_dir) == fresh
        return
    hint = "if the change is intended: pytest tests/codegen/test_golden.py --update-golden"
    assert golden_dir.is_dir(), f"no golden build {golden_dir}; {hint}"
    golden = tree(golden_dir)
    assert sorted(fresh) == sorted(golden), f"file sets differ in {golden_dir}; {hint}"
    differ = []
    for name in fresh:
        if fresh[name] != golden[name]:
            a, b = fresh[name].decode().splitlines(), golden[name].decode().splitlines()
            pairs = enumerate(zip(a, b, strict=False))
            first = next((i for i, (x, y) in pairs if x != y), min(len(a), len(b)))
            differ.append(f"{name}: first difference at line {first + 1}")
    assert not differ, (
        f"{example}: generated output differs from {golden_dir}: {'; '.join(differ)}; {hint}"
    )


def test_golden_gitignore():
    """Compiled products of the golden builds must never be committed."""
    lines = (GOLDEN / ".gitignore").read_text().split()
    for pat in ("*.so", "*.o", "*.a"):
        assert pat in lines


def test_cli_build_replaces_golden_like_tree(tmp_path):
    """Building twice into the same place gives the same tree (no leftovers, no temp dirs); a
    file fxtgen did not write makes the rebuild refuse and stays; so does an edited one, unless
    --force."""
    spec = str(ROOT / "examples" / "robot_link.yaml")
    assert main(["build", spec, "-o", str(tmp_path), "--no-compile"]) == 0
    first = tree(tmp_path / "robot_link")
    (tmp_path / "robot_link" / "stale.txt").write_text("left over")
    assert main(["build", spec, "-o", str(tmp_path), "--no-compile"]) == 1
    assert (tmp_path / "robot_link" / "stale.txt").read_text() == "left over"
    (tmp_path / "robot_link" / "stale.txt").unlink()
    (tmp_path / "robot_link" / "robot_link.c").write_text("edited")
    assert main(["build", spec, "-o", str(tmp_path), "--no-compile"]) == 1
    assert (tmp_path / "robot_link" / "robot_link.c").read_text() == "edited"
    assert main(["build", spec, "-o", str(tmp_path), "--no-compile", "--force"]) == 0
    assert tree(tmp_path / "robot_link") == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot_link"]
    shutil.rmtree(tmp_path / "robot_link")
