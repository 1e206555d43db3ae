"""`fxtgen pil`: the generated C cross-compiled for a Cortex-M4F and run under QEMU (docs/pil.md).

The PIL runs need arm-none-eabi-gcc, newlib and qemu-system-arm (.ci/run installs them); without
them those tests skip, the missing-toolchain message is tested either way. Short horizons keep
the file well under CI limits (the numpy reference replay dominates: ~11 ms per sample of
paper_example_a).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from fxtgen.cli import main
from fxtgen.codegen.stack import StackError, static_stack
from fxtgen.targets import pil as pilmod

pytestmark = pytest.mark.slow  # cross builds and QEMU runs

ROOT = Path(__file__).resolve().parents[2]
HAVE_TOOLS = all(shutil.which(t) for t in pilmod.TOOLS)
needs_tools = pytest.mark.skipif(
    not HAVE_TOOLS,
    reason="arm-none-eabi-gcc / qemu-system-arm "
    "missing: apt-get install " + " ".join(pilmod.PACKAGES),
)

CASES = [
    ("paper_example_a", "double", 1.0),
    ("paper_example_a", "float", 1.0),
    ("robot_link", "double", 2.0),
    ("robot_link", "float", 2.0),
    ("robot_link_blf", "double", 2.0),
]


@pytest.mark.slow
@needs_tools
@pytest.mark.parametrize(("example", "precision", "t_final"), CASES)
def test_pil_example(tmp_path, capsys, example, precision, t_final):
    out = tmp_path / "pil.json"
    rc = main(
        [
            "pil",
            str(ROOT / "examples" / f"{example}.yaml"),
            "--precision",
            precision,
            "--t-final",
            str(t_final),
            "--json",
            str(out),
        ]
    )
    text = capsys.readouterr().out
    r = json.loads(out.read_text())
    assert rc == 0, text
    assert r["passed"] and all(c["pass"] for c in r["checks"])
    assert r["samples"] == round(t_final / r["sample_time"]) + 1
    assert r["host_loop"] == "complete"
    assert r["status_match"] == {"host": True, "reference": True}
    tol = pilmod.TOLERANCES[precision]
    assert r["tolerances"] == tol
    assert 0 <= r["errors"]["target_vs_host"] <= tol["target_vs_host"]
    assert 0 <= r["errors"]["target_vs_reference"] <= tol["target_vs_reference"]
    # short horizons are far tighter than the whole-horizon tolerances (docs/pil.md); double
    # target vs reference 1e-9, float 5e-3 / 2e-2: the derivative-matching start begins at every
    # z_i = 0, where the last step's unpatched S_p amplifies rounding and libm differences from
    # the first sample (paper example over 1 s: double 3.4e-10, float 1.3e-3 / 5.6e-3; float vs
    # reference 1.06e-2 with the budget-designed gains' larger k)
    short = {"double": (1e-12, 1e-9), "float": (5e-3, 2e-2)}[precision]
    assert r["errors"]["target_vs_host"] < short[0]
    assert r["errors"]["target_vs_reference"] < short[1]
    for part in ("controller_object", "image"):
        assert r["size"][part]["text"] > 0
    assert r["size"]["image"]["text"] > r["size"]["controller_object"]["text"]
    assert r["size"]["controller_object"]["data"] == 0  # no globals in the controller
    assert r["size"]["controller_object"]["bss"] == 0
    st = r["stack"]
    assert st["static_bytes"] > 0 and st["measured_bytes"] > 0 and st["static_bounded"]
    assert st["static_path"][0].startswith(f"{example}_step")
    assert st["measured_bytes"] < pilmod.PAINT_BYTES
    # painted (the path the run took, with libm/libgcc frames) and the static chain (the
    # deepest path through the controller's own frames) bound different things, so neither
    # dominates (paper float: painted 2296, static 2304 bytes; robot_link_blf double: 512, 408,
    # libm's frames on top of a small controller): painted within [0.75, 1.5] x static
    assert 0.75 * st["static_bytes"] <= st["measured_bytes"] <= 1.5 * st["static_bytes"]
    assert "controller object: text" in text and "step stack: static call chain" in text
    # flash and static RAM of the same object (-O2, with the painted stack) and at -Os
    o2, os_ = r["footprint"]
    obj = r["size"]["controller_object"]
    assert (o2["opt"], o2["flash"], o2["ram"]) == ("-O2", obj["text"] + obj["data"], 0)
    assert (o2["stack_static"], o2["stack_measured"]) == (st["static_bytes"], st["measured_bytes"])
    assert os_["opt"] == "-Os" and os_["flash"] > 0 and os_["ram"] == 0  # not always smaller
    assert f"Cortex-M4F {precision} -Os: flash {os_['flash'] / 1024:.1f} KiB" in text


@pytest.mark.slow
@needs_tools
def test_pil_tolerance_failure_exits_nonzero(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(
        pilmod.TOLERANCES, "float", {"target_vs_host": 0.0, "target_vs_reference": 0.0}
    )
    rc = main(
        [
            "pil",
            str(ROOT / "examples" / "robot_link.yaml"),
            "--precision",
            "float",
            "--t-final",
            "0.3",
            "--json",
            str(tmp_path / "r.json"),
        ]
    )
    out = capsys.readouterr().out
    assert rc == 1
    assert "FAIL" in out
    assert json.loads((tmp_path / "r.json").read_text())["passed"] is False


@pytest.mark.slow
@needs_tools
def test_pil_timeout_is_an_error(capsys):
    rc = main(
        [
            "pil",
            str(ROOT / "examples" / "robot_link.yaml"),
            "--t-final",
            "0.2",
            "--timeout",
            "0.001",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 1
    assert "timed out" in err and "Traceback" not in err


@pytest.mark.parametrize("hidden", [("arm-none-eabi-gcc",), ("qemu-system-arm",), pilmod.TOOLS])
def test_missing_toolchain_names_packages(capsys, monkeypatch, hidden):
    real = shutil.which

    def which(cmd, *args, **kwargs):
        return None if cmd in hidden else real(cmd, *args, **kwargs)

    monkeypatch.setattr(pilmod.shutil, "which", which)
    rc = main(["pil", str(ROOT / "examples" / "robot_link.yaml"), "--t-final", "0.1"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "Traceback" not in err
    for pkg in ("gcc-arm-none-eabi", "libnewlib-arm-none-eabi", "qemu-system-arm"):
        assert pkg in err
    assert "apt-get install -y gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm" in err
    for tool in hidden:
        assert tool in err


def test_missing_toolchain_with_empty_path(capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))
    rc = main(["pil", str(ROOT / "examples" / "robot_link.yaml")])
    err = capsys.readouterr().err
    assert rc == 1 and "libnewlib-arm-none-eabi" in err and "Traceback" not in err


def _write_graph(tmp_path, frames, edges):
    """GCC-style .su and .ci files; clone suffixes (".isra.0") as GCC writes them in .ci."""
    su = tmp_path / "c.su"
    su.write_text(
        "".join(f"c.c:{j}:1:{f}\t{b}\tstatic\n" for j, (f, b) in enumerate(frames.items()))
    )
    title = {f: f"c.c:{f}.isra.0" if f.startswith("k") else f"c.c:{f}" for f in frames}
    nodes = "".join(
        f'node: {{ title: "{title[f]}" label: "{f}\\nc.c:{j}:1\\n{b} bytes (static)" }}\n'
        for j, (f, b) in enumerate(frames.items())
    )
    ci = tmp_path / "c.ci"
    ci.write_text(
        'graph: { title: "c.c"\n'
        + nodes
        + "".join(
            f'edge: {{ sourcename: "{title[a]}" targetname: "{title.get(b, b)}" }}\n'
            for a, b in edges
        )
        + "}\n"
    )
    return su, ci


def test_static_stack_sums_the_deepest_chain(tmp_path):
    su, ci = _write_graph(
        tmp_path,
        {"step": 100, "eval": 50, "k1": 400, "k2": 30, "k3": 500},
        [
            ("step", "eval"),
            ("eval", "k1"),
            ("eval", "k2"),
            ("k2", "k3"),
            ("k1", "sin"),
            ("k3", "__aeabi_dmul"),
        ],
    )
    r = static_stack(su, ci, "step")
    assert r["bytes"] == 100 + 50 + 30 + 500
    assert r["path"] == ["step (100)", "eval (50)", "k2 (30)", "k3 (500)"]
    assert r["external"] == ["__aeabi_dmul", "sin"]
    assert r["bounded"]


def test_static_stack_rejects_recursion(tmp_path):
    su, ci = _write_graph(
        tmp_path, {"step": 8, "a": 8, "b": 8}, [("step", "a"), ("a", "b"), ("b", "a")]
    )
    with pytest.raises(StackError, match="recursion"):
        static_stack(su, ci, "step")
