"""Flash and static RAM of the controller object on the Cortex-M4F (fxtgen.targets.pil.footprint,
printed by `fxtgen build` and `fxtgen pil`), against arm-none-eabi-size run directly."""

from __future__ import annotations

import importlib
import shutil
import subprocess
from pathlib import Path

import pytest

import fxtgen.codegen.build as codegen_build
from fxtgen.targets import pil

cli = importlib.import_module("fxtgen.cli.main")  # the module (fxtgen.cli.main is also the entry)
ROOT = Path(__file__).resolve().parents[2]
TOOLS = ("arm-none-eabi-gcc", "arm-none-eabi-size")
needs_tools = pytest.mark.skipif(
    not all(shutil.which(t) for t in TOOLS), reason="arm-none-eabi-gcc / -size not installed"
)
ORIGINAL = cli.board_footprint  # tests/conftest.py replaces it for every other test

SMALL = """
const int table[4] = {1, 2, 3, 4};     /* .rodata: text */
int counts[3] = {5, 6, 7};             /* .data: 12 bytes */
static int scratch[100];               /* .bss: 400 bytes */
int f(int i) { scratch[i & 63] += counts[i % 3]; return table[i & 3] + scratch[i & 7]; }
"""


def sysv_sections(obj: Path) -> dict[str, int]:
    """Section -> bytes from `arm-none-eabi-size -A` (the other output format)."""
    out = subprocess.run(["arm-none-eabi-size", "-A", str(obj)], capture_output=True, text=True)
    sections = {}
    for line in out.stdout.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0].startswith("."):
            sections[parts[0]] = int(parts[1])
    return sections


@needs_tools
def test_object_size_against_arm_size(tmp_path):
    board = pil.BOARDS["mps2-an386"]
    (tmp_path / "small.c").write_text(SMALL)
    cmd = ["arm-none-eabi-gcc", *board.cflags, "-Os", "-fdata-sections", "-c", "small.c"]
    subprocess.run(cmd, cwd=tmp_path, check=True)
    got = pil.object_size("arm-none-eabi-size", tmp_path / "small.o", tmp_path)
    sec = sysv_sections(tmp_path / "small.o")
    assert sec[".data.counts"] == 12 and sec[".bss.scratch"] == 400
    assert sec[".rodata.table"] == 16
    code = sum(v for k, v in sec.items() if k.startswith((".text", ".rodata")))
    assert got == {
        "text": code,
        "data": sum(v for k, v in sec.items() if k.startswith(".data")),
        "bss": sum(v for k, v in sec.items() if k.startswith(".bss")),
    }
    assert got["data"] == 12 and got["bss"] == 400 and got["text"] >= 16 + 2


@needs_tools
def test_build_prints_the_footprint(tmp_path, capsys, monkeypatch):
    """`fxtgen build` prints the -Os footprint of the controller object it wrote: the same
    object compiled here with the board's flags and the -Os recipe (without tree sinking and
    the second scheduling pass: smaller than plain -Os) as C99, as pil compiles it (gcc's GNU
    modes fuse a * b + c into vfma, a different object), sized by arm-none-eabi-size: the
    same bytes."""
    monkeypatch.setattr(cli, "board_footprint", ORIGINAL)
    spec = ROOT / "examples" / "robot_link.yaml"
    out = tmp_path / "gen"
    assert cli.main(["build", str(spec), "-o", str(out), "--precision", "float"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("Cortex-M4F")]
    d = out / "robot_link"
    board = pil.BOARDS["mps2-an386"]
    cmd = ["arm-none-eabi-gcc", "-std=c99", *board.cflags, "-ffunction-sections", "-fdata-sections"]
    recipe = ["-Os", "-fno-tree-sink", "-fno-schedule-insns2"]
    for obj, opt in (("r.o", recipe), ("plain.o", ["-Os"])):
        subprocess.run(
            [*cmd, *opt, "-c", "robot_link.c", "-o", str(tmp_path / obj)], cwd=d, check=True
        )
    sec = sysv_sections(tmp_path / "r.o")
    plain = sysv_sections(tmp_path / "plain.o")
    assert sum(sec.values()) < sum(plain.values())
    text = sum(v for k, v in sec.items() if k.startswith((".text", ".rodata")))
    data = sum(v for k, v in sec.items() if k.startswith(".data"))
    ram = sum(v for k, v in sec.items() if k.startswith((".data", ".bss")))
    assert len(lines) == 1, lines
    assert lines[0].startswith(
        f"Cortex-M4F float -Os: flash {(text + data) / 1024:.1f} KiB "
        f"(text {text} B + data {data} B)"
    ), (lines[0], text, data)
    assert f"RAM {ram} B static" in lines[0] and ram == 0  # no globals in the controller
    stack = int(lines[0].split("step stack ")[1].split()[0])
    assert 64 <= stack <= 8192


def test_build_notes_a_missing_toolchain(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(cli, "board_footprint", ORIGINAL)
    monkeypatch.setattr(shutil, "which", lambda tool: None if "arm-none" in tool else tool)
    out = tmp_path / "gen"
    spec = ROOT / "examples" / "robot_link.yaml"
    assert cli.main(["build", str(spec), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "(flash and RAM on a Cortex-M4F: skipped, arm-none-eabi-gcc not on PATH)" in text
    assert (out / "robot_link" / "robot_link.c").exists()


@pytest.mark.parametrize("why", ["--no-footprint", "large"])
def test_no_footprint_skips_the_cross_compile(tmp_path, capsys, monkeypatch, why):
    """--no-footprint, or a <name>.c beyond LARGE_C_LINES (a note then): no cross-compile."""
    monkeypatch.setattr(cli, "board_footprint", ORIGINAL)

    def refuse(*args, **kw):
        raise AssertionError("cross-compiled")

    monkeypatch.setattr(pil, "footprint", refuse)
    if why == "large":
        monkeypatch.setattr(codegen_build, "LARGE_C_LINES", 100)
    spec = ROOT / "examples" / "robot_link.yaml"
    flags = ["--no-footprint"] if why == "--no-footprint" else []
    assert cli.main(["build", str(spec), "-o", str(tmp_path / "gen"), *flags]) == 0
    out = capsys.readouterr().out
    assert not any(line.startswith("Cortex-M4F ") for line in out.splitlines())
    note = "(flash and RAM on a Cortex-M4F: skipped, robot_link.c is over 100 lines;"
    assert (note in out) == (why == "large")
