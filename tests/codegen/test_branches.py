"""Lazy branches (fxtgen.codegen.branches, fxtgen.codegen.printer): each side of an if_else is
computed only where it is taken, the memo values later kernels read inside a branch only
there, memo slots holding one value read from one of them, and the compiled kernels give the
bits CasADi's own evaluation gives."""

from __future__ import annotations

import ctypes
import functools
import shutil
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from fxtgen.codegen import build as codegen
from fxtgen.codegen.branches import Node, guards, hoisted, schedule
from fxtgen.codegen.build import Codegen, write_atomically
from fxtgen.codegen.loader import load
from fxtgen.codegen.printer import print_kernel
from fxtgen.pipeline import prepare

ROOT = Path(__file__).resolve().parents[2]
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2"]


def _compile_strictly(compiler: str, src: Path, lib: Path) -> None:
    """``src`` into the shared library ``lib`` under STRICT: no diagnostic at all."""
    proc = subprocess.run(
        [compiler, *STRICT, "-fPIC", "-shared", str(src), "-o", str(lib), "-lm"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr


def _patched() -> ca.Function:
    """Shapes of the law's branches: a patched power, a nested select, a shared side."""
    x = ca.SX.sym("x", 2)
    small = ca.fabs(x[0]) < 0.1
    shared = ca.log(ca.fabs(x[1]) + 1.0)
    raw = ca.exp(0.6 * ca.log(ca.fabs(x[0]))) * ca.sign(x[0])
    patch = x[0] * (1.5 - x[0] * x[0])
    inner = ca.if_else(x[1] > 0.5, ca.tanh(x[1]) / x[1] + shared, x[1] * x[1])
    y = ca.vertcat(
        ca.if_else(small, patch, raw),
        ca.if_else(small, inner, shared * 2.0),
        ca.if_else(x[1] < -1.0, ca.exp(x[1]), 0.0) + shared,
    )
    return ca.Function("k", [x], [y])


def test_guards_follow_the_branches():
    f = _patched()
    nodes, slot = {}, {}
    for k in range(f.n_instructions()):
        op, i, o = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op != ca.OP_CONST:
            nodes[k] = Node(k, op, () if op == ca.OP_INPUT else tuple(slot[j] for j in i))
        if op != ca.OP_OUTPUT:
            slot[o[0]] = k
    guard = guards(nodes, lambda n: True)
    depth: dict[int, list[int]] = {}
    for k, g in sorted(guard.items()):
        depth.setdefault(f.instruction_id(k), []).append(len(g))
    assert depth[ca.OP_TANH] == [2]  # inside small, inside x1 > 0.5
    assert sorted(depth[ca.OP_LOG]) == [0, 1]  # the shared log: read on both sides; raw's
    assert sorted(depth[ca.OP_EXP]) == [1, 1]  # raw's (not small), x1 < -1's
    events = schedule(nodes, guard)
    assert sorted(k for kind, k in events if kind == "node") == sorted(nodes)
    assert [kind for kind, _ in events].count("open") >= 3
    # cut where a block holds nothing expensive: no block at all then
    flat = guards(nodes, lambda n: False)
    assert set(flat.values()) == {()}
    assert hoisted(nodes, schedule(nodes, flat)) == set()


@pytest.mark.parametrize("compiler", ("gcc", "clang"))
@pytest.mark.parametrize("precision", ("double", "float"))
def test_lazy_kernel_gives_casadis_bits(compiler, precision, tmp_path):
    if shutil.which(compiler) is None:
        pytest.skip(f"{compiler} not installed")
    f = _patched()
    text = print_kernel(f, "k", "real", precision, ("x",), ("y",))
    assert text.count("if (") >= 3 and "exp" in text.split("if (", 1)[1]
    real = "double" if precision == "double" else "float"
    src = tmp_path / "k.c"
    src.write_text(
        f"#include <math.h>\ntypedef {real} real;\n{text}\n"
        f"void run(const real *x, real *y) {{ k(x, y); }}\n"
    )
    lib = tmp_path / "k.so"
    _compile_strictly(compiler, src, lib)
    run = ctypes.CDLL(str(lib)).run
    ctype = ctypes.c_double if precision == "double" else ctypes.c_float
    dtype = np.float64 if precision == "double" else np.float32
    grid = [-2.0, -1.0, -0.3, -0.1, -0.05, 0.0, 0.05, 0.1, 0.3, 0.5, 0.7, 3.0]
    for a in grid:
        for b in grid:
            x = (ctype * 2)(a, b)
            y = (ctype * 3)()
            run(x, y)
            got = np.array(y[:], dtype=dtype)
            want = np.asarray(f(np.array([a, b]))).ravel()
            if precision == "double":  # CasADi's evaluation: the same operations in double
                assert got.tobytes() == want.astype(dtype).tobytes(), (a, b, got, want)
            else:
                np.testing.assert_allclose(got, want, rtol=2e-6, atol=2e-6)


@pytest.mark.parametrize("compiler", ("gcc", "clang"))
def test_kernel_of_constants_only_compiles_strictly(compiler, tmp_path):
    """A kernel whose outputs are all constants (a set-point reference) has no work array:
    an unused ``w`` fails ``-Werror`` (the battery's set-point row did)."""
    if shutil.which(compiler) is None:
        pytest.skip(f"{compiler} not installed")
    t = ca.SX.sym("t")
    f = ca.Function("reference", [t], [ca.vertcat(1.0, 0.0)])
    text = print_kernel(f, "reference", "double", "double", ("t",), ("yd",))
    assert "w[" not in text
    src = tmp_path / "r.c"
    src.write_text(
        f"#include <math.h>\n{text}\ndouble run(double t) {{ double y[2]; "
        "reference(&t, y); return y[0] + 2.0 * y[1]; }\n"
    )
    lib = tmp_path / "r.so"
    _compile_strictly(compiler, src, lib)
    run = ctypes.CDLL(str(lib)).run
    run.restype, run.argtypes = ctypes.c_double, [ctypes.c_double]
    assert run(0.5) == 1.0


@functools.cache
def _paper():
    return prepare(str(ROOT / "examples" / "paper_example_a.yaml")).law


def test_memo_read_inside_a_branch_is_computed_there():
    """The paper example's stages hand |s|^a of the patched powers on to later kernels that
    read them only outside the patch: the stage computes them only there."""
    gen = Codegen(_paper(), "double", "paper_example_a.yaml")
    paths = [gen.memo_paths(j) for j in range(len(_paper().stages))]
    assert sum(map(len, paths)) >= 4
    stage2 = next(k for k in gen.context()["kernels"] if k.startswith("static void stage2("))
    top = [ln for ln in stage2.splitlines() if ln.startswith("    w[")]
    inner = [ln for ln in stage2.splitlines() if ln.startswith("        ")]
    assert any("exp(" in ln for ln in inner) and any("log(" in ln for ln in inner)
    assert len(top) > len(inner)


def _sweep(binding) -> list[float]:
    """u of ``binding``'s controller over a closed-loop-like sweep of the paper's states."""
    ctrl = binding.Controller()
    x = np.array([0.3, -0.2, 0.1])
    return [
        ctrl.step(0.001 * k, x * np.cos(0.004 * k) + 1e-3 * np.sin(0.01 * k)) for k in range(2000)
    ]


@pytest.mark.slow  # two compiles of the paper example
def test_lazy_memo_controller_steps_like_the_eager_one(tmp_path, monkeypatch):
    """The whole controller with the lazy memo steps bit for bit like the one that computes
    every memo value (over a closed-loop-like sweep of states)."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc not installed")
    name = "paper_example_a"
    lazy = load(
        write_atomically(
            Codegen(_paper(), "double", f"{name}.yaml").render(), tmp_path / "a" / name, True, name
        )
    )
    monkeypatch.setattr(codegen.Codegen, "memo_paths", lambda self, j: {})
    monkeypatch.setattr(codegen, "_PRINTED", {})  # the lazy render's kernels are remembered
    eager_files = Codegen(_paper(), "double", f"{name}.yaml").render()
    assert eager_files[f"{name}.c"] != (tmp_path / "a" / name / f"{name}.c").read_text()
    eager = load(write_atomically(eager_files, tmp_path / "b" / name, True, name))
    np.testing.assert_array_equal(_sweep(lazy), _sweep(eager))


def test_same_values_are_read_from_one_slot(monkeypatch):
    """The paper example's stage 1 writes |zeta_1| (patched) into two slots the stage 2 kernel
    raises to p and to q: with the alias one log serves both; no kernel reads an aliased slot
    and the stages do not write the slots nobody reads."""
    gen = Codegen(_paper(), "double", "paper_example_a.yaml")
    alias = gen.memo_alias
    assert len(alias) >= 20
    assert all(e not in alias for e in alias.values())  # resolved to the entry itself
    text = "\n".join(gen.context()["kernels"])
    assert all(f"= m[{i}];" not in text for _, i in alias), "an aliased slot is read"
    monkeypatch.setattr(codegen.Codegen, "memo_alias", {})
    monkeypatch.setattr(codegen, "_PRINTED", {})
    plain = "\n".join(Codegen(_paper(), "double", "paper_example_a.yaml").context()["kernels"])
    assert text.count("log(") < plain.count("log(")
    assert text.count("mw[") < plain.count("mw[")


@pytest.mark.slow  # two compiles of the paper example
def test_aliased_controller_steps_like_the_plain_one(tmp_path, monkeypatch):
    """With the memo alias the controller steps bit for bit like the one without."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc not installed")
    name = "paper_example_a"
    aliased_files = Codegen(_paper(), "double", f"{name}.yaml").render()
    aliased = load(write_atomically(aliased_files, tmp_path / "a" / name, True, name))
    monkeypatch.setattr(codegen.Codegen, "memo_alias", {})
    monkeypatch.setattr(codegen, "_PRINTED", {})
    plain_files = Codegen(_paper(), "double", f"{name}.yaml").render()
    assert plain_files[f"{name}.c"] != aliased_files[f"{name}.c"]
    plain = load(write_atomically(plain_files, tmp_path / "b" / name, True, name))
    np.testing.assert_array_equal(_sweep(aliased), _sweep(plain))
