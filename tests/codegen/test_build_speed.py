"""Build-time machinery: one derivation for `kb: auto` and `gains: auto`
(fxtgen.derive.law.ParametricLaw), kernels printed in parts (fxtgen.codegen.printer), large files
compiled at -O1 on several cores (fxtgen.codegen.build.compile_plan). Each is checked against the
plain way of doing the same thing: the same bits, the same kb, the same controller output."""

from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import os
import re
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from specs import analyze_text, spec_text

from fxtgen.analysis.analyze import analyze
from fxtgen.analysis.kb import initial_errors, initial_point
from fxtgen.codegen import build as codegen
from fxtgen.codegen import misra
from fxtgen.codegen import printer as cprint
from fxtgen.codegen import stack as budget
from fxtgen.codegen.build import Codegen, compile_plan, write_atomically
from fxtgen.codegen.loader import load
from fxtgen.derive import law as law_module
from fxtgen.pipeline import prepare
from fxtgen.spec.load import load_spec

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "examples" / "paper_example_a.yaml"
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-Wconversion", "-Wshadow"]


@functools.cache
def paper_law():
    return prepare(str(PAPER)).law


# ------------------------------------------------------------------ one derivation, kb: auto
@pytest.mark.parametrize(
    "text, derivations, patched",
    [
        (spec_text("mixed3", kb="auto", gains="spec"), 1, None),
        (spec_text("nonaffine2", kb="auto", reference="input", gains="spec"), 1, None),
        # gains: auto raises k_i for the coupling's damping, patches the last step for the
        # sensor quantum, and kb: auto is chosen again with them: k_i, eps_i, rho_i and the
        # last step's patch are parameters of the same derivation, as kb_i
        (spec_text("mixed3", kb="auto"), 1, 0.05),
    ],
)
def test_kb_auto_derives_once(text, derivations, patched, monkeypatch):
    calls = []
    real = law_module._derive
    monkeypatch.setattr(law_module, "_derive", lambda *a: calls.append(1) or real(*a))
    an = analyze_text(text)
    assert len(calls) == derivations
    assert an.chain.steps[-1].patch_eps == patched
    # the bound kernels give exactly the z(0) the trials were judged with
    np.testing.assert_array_equal(initial_errors(an.law), an.z0)
    assert [s.kb for s in an.law.chain.steps] == [s.kb for s in an.chain.steps]


def test_bound_kernels_are_the_numeric_derivation():
    """kb substituted into the parametric kernels = the kernels derived with kb as plain numbers
    (the family given the float kb directly): the same instructions and constants."""
    ca = law_module.ca
    chain = analyze(load_spec(PAPER)).chain
    bound = law_module.derive_parametric(chain).bind(chain)
    table, tape = law_module.Parameters(), law_module.J.Tape()
    N = chain.N
    t, X, theta = ca.SX.sym("t"), ca.SX.sym("X", N), ca.SX.sym("theta", N)
    start = ca.SX.sym("start", chain.start_size)  # (t0, c_0..c_(K-1), r_1..), as derive's
    a = ca.SX.sym("a", len(chain.implicit_steps))
    with tape:
        plain = law_module._derive(
            chain, tape, t, X, theta, None, None, start, ca.vertcat(t, X, theta, start), a, table
        )
    assert table.symbols == []  # numbers stay numbers: nothing recorded
    numeric = plain.bind(chain)
    for f, g in zip(
        [bound.blend, *bound.stages, *bound.residuals, bound.output],
        [numeric.blend, *numeric.stages, *numeric.residuals, numeric.output],
        strict=True,
    ):
        assert _program(f) == _program(g), f.name()


def test_parametric_law_serves_only_chains_alike_but_for_the_traced_numbers():
    """A parametric law is reused for a chain with other kb, k, eps, rho (its parameters) and
    never for one that differs in anything its kernels are built from."""
    chain = analyze(load_spec(PAPER)).chain
    law = law_module.derive_parametric(chain)
    gains = tuple(
        replace(st, kb=2 * st.kb, k=st.k + 1, eps=3 * st.eps, rho_p=0.1, rho_q=0.2, theta_cap=None)
        for st in chain.steps
    )
    assert law.serves(replace(chain, steps=gains, gains_auto=("other notes",)))
    for other in (
        replace(chain, steps=tuple(replace(st, kp=st.kp + 1) for st in chain.steps)),
        replace(chain, steps=tuple(replace(st, dead_zone=0.01) for st in chain.steps)),
        replace(chain, transition=chain.transition + 1.0),
        replace(chain, p=chain.p / 2),
    ):
        assert not law.serves(other)


def _program(f) -> list[tuple]:
    ca = law_module.ca
    return [
        (
            f.instruction_id(k),
            tuple(f.instruction_input(k)),
            tuple(f.instruction_output(k)),
            f.instruction_constant(k) if f.instruction_id(k) == ca.OP_CONST else None,
        )
        for k in range(f.n_instructions())
    ]


def test_parameter_arithmetic_is_recorded_as_floats():
    table = law_module.Parameters()
    kb = [table.entry(0), table.entry(1)]
    x = law_module.ca.SX.sym("x")
    exprs = [x * (1.0 / kb[0]), kb[1] ** 2 - x, (2.0 - kb[0]) * kb[1] / 3.0 + x, -kb[1] * x]
    f = law_module.ca.Function("f", [x, table.vector()], [law_module.ca.vertcat(*exprs)])
    k0, k1 = 0.7, 3.1
    got = np.asarray(f(0.3, table.values([k0, k1]))).ravel()
    want = [0.3 * (1.0 / k0), k1**2 - 0.3, (2.0 - k0) * k1 / 3.0 + 0.3, -k1 * 0.3]
    assert got.tolist() == want  # bit for bit
    assert len(table.symbols) == 4  # one symbol per constant met by an SX


# ------------------------------------------------------------------ kernels printed in parts
HARNESS = """
#include <math.h>
#include <stdio.h>
#include <string.h>
typedef double real;
{kernels}
int main(void)
{{
    real s[{ns}], a[{na}], m[{nm}], o1[{no}], o2[{no}], w1[{nw}], w2[{nw}];
    unsigned long seed = 12345UL;
    int k, r, bad = 0;
    for (r = 0; r < 200; ++r) {{
        for (k = 0; k < {ns}; ++k) {{
            seed = seed * 6364136223846793005UL + 1442695040888963407UL;
            s[k] = (double)(seed >> 11) / 9007199254740992.0 * 1.6 - 0.8;
        }}
        for (k = 0; k < {na}; ++k) {{ a[k] = 0.1 * (double)k; }}
        for (k = 0; k < {nm}; ++k) {{ m[k] = 0.0; }}
        whole(s, a, m, o1, w1);
        parts(s, a, m, o2, w2);
        bad += memcmp(o1, o2, sizeof o1) != 0 || memcmp(w1, w2, sizeof w1) != 0;
    }}
    printf("%d\\n", bad);
    return 0;
}}
"""


@pytest.mark.parametrize("compiler", ("gcc", "clang"))
def test_kernel_parts_compute_the_same_bits(compiler, tmp_path):
    if shutil.which(compiler) is None:
        pytest.skip(f"{compiler} not installed")
    law = paper_law()
    f = law.stages[1]  # stage2: out and mw, ~760 statements
    whole = cprint.print_kernel(f, "whole", "real", "double", results=("out", "mw"))
    parts = cprint.print_kernel(f, "parts", "real", "double", results=("out", "mw"), part_size=37)
    assert parts.count("static void parts_") > 10 and "static void whole_" not in whole
    src = tmp_path / "k.c"
    src.write_text(
        HARNESS.format(
            kernels=whole + parts, ns=law.ns, na=law.na, nm=law.nm, no=f.nnz_out(0), nw=f.nnz_out(1)
        )
    )
    exe = tmp_path / "k"
    proc = subprocess.run(
        [compiler, *STRICT, "-O2", str(src), "-o", str(exe), "-lm"], capture_output=True, text=True
    )
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    assert subprocess.run(
        [str(exe)], capture_output=True, text=True, check=True
    ).stdout.split() == ["0"]


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_kernel_parts_misra_clean(monkeypatch):
    if shutil.which("cppcheck") is None:
        pytest.skip("cppcheck not installed (.ci/run installs it)")
    monkeypatch.setattr(Codegen, "part_size", lambda self: 40)
    gen = Codegen(
        prepare(str(ROOT / "examples" / "robot_link.yaml")).law, "double", "robot_link.yaml"
    )
    assert any("static void output_3(" in k for k in gen.context()["kernels"])
    res = misra.check_codegen(gen)
    report = misra.format_report(res)
    assert res.of("template") == [], report
    assert res.undocumented() == [], report


def test_kernels_split_only_where_compiled_at_o1(monkeypatch):
    """Kernels are printed whole while the C compiles at -O2, in parts beyond LARGE_C_LINES."""
    gen = Codegen(paper_law(), "double", "paper_example_a.yaml")
    assert gen.part_size() is None
    assert not any(re.search(r"static void \w+_0\(", k) for k in gen.context()["kernels"])
    statements = sum(f.n_instructions() for f in gen.kernels())
    monkeypatch.setattr(codegen, "LARGE_C_LINES", statements - 1)
    monkeypatch.setattr(codegen, "PART_SIZE", 500)  # the output kernel: ~1250 statements
    split = Codegen(paper_law(), "double", "paper_example_a.yaml")
    assert split.part_size() == 500
    assert "static void output_0(" in "".join(split.context()["kernels"])


# ------------------------------------------------------------------ compile plan
def test_compile_plan_by_size():
    assert compile_plan(codegen.LARGE_C_LINES) == ("-O2", 1, ())
    opt, jobs, tuning = compile_plan(codegen.LARGE_C_LINES + 1)
    assert opt == "-O1" and jobs == max(1, len(os.sched_getaffinity(0)))
    assert tuning == codegen.LARGE_C_TUNING


def _steps(binding, count: int = 300) -> np.ndarray:
    ctrl = binding.Controller()
    x = np.array([1.0, 0.0, 0.0])
    return np.array([ctrl.step(0.001 * k, x + 1e-3 * np.sin(0.01 * k)) for k in range(count)])


@pytest.mark.parametrize("cc", ("lto", "no-lto"))
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_large_file_path_gives_the_same_controller(cc, tmp_path, monkeypatch):
    """The -O1 (parallel LTO, or one process when the compiler refuses -flto=jobs) library
    steps bit for bit like the -O2 one."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc not installed")
    files = Codegen(paper_law(), "double", "paper_example_a.yaml").render()
    small = load(
        write_atomically(files, tmp_path / "a" / "paper_example_a", True, "paper_example_a")
    )
    monkeypatch.setattr(codegen, "compile_plan", lambda lines: ("-O1", 2, codegen.LARGE_C_TUNING))
    if cc == "no-lto":  # a compiler without -flto=N: the fallback compiles without it
        fake = tmp_path / "cc"
        fake.write_text(
            '#!/bin/sh\nfor a in "$@"; do case "$a" in -flto=*) exit 1;; esac; '
            'done\nexec gcc "$@"\n'
        )
        fake.chmod(0o755)
        monkeypatch.setenv("CC", str(fake))
    big = load(write_atomically(files, tmp_path / "b" / "paper_example_a", True, "paper_example_a"))
    np.testing.assert_array_equal(_steps(small), _steps(big))
    assert isinstance(
        ctypes.CDLL(str(tmp_path / "b" / "paper_example_a" / "libpaper_example_a.so")), ctypes.CDLL
    )


@pytest.mark.parametrize("plan", [("-O2", 1, ()), ("-O1", 2, codegen.LARGE_C_TUNING)])
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_one_compile_builds_and_measures(plan, tmp_path, monkeypatch):
    """The controller is compiled once (one process, or parallel LTO): the library and the
    header's stack quote come from that compile, and the library is the one the final
    (stamped) sources give with the same command, byte for byte."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc not installed")
    monkeypatch.setenv("CC", "gcc")
    monkeypatch.setattr(codegen, "compile_plan", lambda lines: plan)
    runs, real = [], subprocess.run
    monkeypatch.setattr(
        subprocess, "run", lambda cmd, *a, **k: runs.append(cmd) or real(cmd, *a, **k)
    )
    name = "paper_example_a"
    gen = Codegen(paper_law(), "double", f"{name}.yaml")
    files = gen.render()
    assert "Stack: not measured" in files[f"{name}.h"]
    d = write_atomically(files, tmp_path / "a" / name, True, name, measure=gen)
    monkeypatch.setattr(subprocess, "run", real)
    compiles = [c for c in runs if f"{name}.c" in c]
    assert len(compiles) == 1 and ("-flto=2" in compiles[0]) == (plan[1] == 2)
    header = (d / f"{name}.h").read_text()
    m = re.search(rf"Stack: (\d+) bytes for the deepest call chain of {name}_step\n", header)
    assert m and 256 <= int(m.group(1)) < 65536, header
    manifest = json.loads((d / "manifest.json").read_text())
    assert manifest["files"][f"{name}.h"] == hashlib.sha256(header.encode()).hexdigest()
    assert sorted(os.listdir(d)) == sorted([*files, f"lib{name}.so"])
    work, aux = tmp_path / "again", tmp_path / "aux"
    work.mkdir()
    aux.mkdir()
    for f in (f"{name}.c", f"{name}.h"):
        shutil.copy(d / f, work)
    cmd = list(compiles[0])
    cmd[cmd.index("-dumpdir") + 1] = f"{aux}/"
    subprocess.run(cmd, cwd=work, check=True)
    assert (work / f"lib{name}.so").read_bytes() == (d / f"lib{name}.so").read_bytes()
    assert budget.stack_of(aux, f"{name}_step", "gcc")["bytes"] == int(m.group(1))


def test_initial_point_unchanged_by_parametric_path():
    """z(0) of the paper example from the bound kernels equals the pointwise evaluation."""
    law = paper_law()
    pt = initial_point(law.chain)
    res = law.evaluate(pt.t, pt.X, pt.theta, yd=pt.yd, filt=pt.filt)
    np.testing.assert_array_equal(res["z"], initial_errors(law))


# ------------------------------------------------------------------ numeric kernel calls
def test_numeric_buffers_give_the_dm_path_bits():
    """law.numeric (CasADi's zero-copy buffers) = the plain DM call, bit for bit, every kernel,
    every output; the outputs are copies (a later call does not change them)."""
    law = paper_law()
    rng = np.random.default_rng(3)
    assert law.start is not None
    for f in [*law.stages, *law.residuals, law.output, law.start]:
        got = []
        for _ in range(3):
            args = (
                rng.uniform(-1, 1, law.ns),
                rng.uniform(-1, 1, law.na),
                rng.uniform(-1, 1, law.nm),
            )[: f.n_in()]
            fast = law_module.numeric(f)(*args)
            plain = f(*args)
            plain = plain if isinstance(plain, tuple) else (plain,)
            assert len(fast) == f.n_out()
            for x, y in zip(fast, plain, strict=True):
                np.testing.assert_array_equal(x, np.asarray(y, float).ravel())
            got.append(fast)
        assert not np.array_equal(got[0][0], got[1][0])
    with pytest.raises(ValueError, match="sizes"):
        law_module.numeric(law.output)(np.zeros(law.ns), np.zeros(law.na), np.zeros(1))
    X = [0.4, -0.2, 0.1]
    s = law.state_vector(0.3, X, np.zeros(law.N), None, None, np.zeros(law.chain.start_size))
    assert law.start_at(0.3, X).tolist() == [0.3, *np.asarray(law.start(s), float).ravel()]


def test_numeric_buffers_per_thread():
    """Two threads evaluating one kernel at once each get their own buffers."""
    from concurrent.futures import ThreadPoolExecutor

    law = paper_law()
    f = law.output
    points = [np.full(law.ns, 0.01 * k) for k in range(40)]
    a, m = np.zeros(law.na), np.zeros(law.nm)
    want = [np.asarray(f(s, a, m), float).ravel() for s in points]
    with ThreadPoolExecutor(2) as pool:
        got = list(pool.map(lambda s: law_module.numeric(f)(s, a, m)[0], points * 5))
    for k, g in enumerate(got):
        np.testing.assert_array_equal(g, want[k % len(points)])


def _chain_spec(order: int) -> str:
    """The synthetic chain of benchmarks/scaling.py (non-affine middle steps), as YAML."""
    xs = [f"x{i}" for i in range(1, order + 1)]
    dyn = "".join(f"  x{i}: x{i + 1} + x{i + 1}^3/5 + 0.1*x{i}*sin(x1)\n" for i in range(1, order))
    return (
        f"name: chain{order}\nstates: [{', '.join(xs)}]\ninput: u\ndynamics:\n{dyn}"
        f"  x{order}: x1*x{order} + u\nreference: 0.5*sin(t)\n"
        f"initial_state: [{', '.join(['0.0'] * order)}]\n"
        f"box: {{{', '.join(f'{x}: [-2, 2]' for x in xs)}}}\n"
        "controller: {kb: auto, nn: {nodes: 3}}\n"
    )


@pytest.mark.parametrize("text", [spec_text("mixed3", kb="auto"), _chain_spec(4)])
def test_used_memo_is_the_jacobian_closure(text, monkeypatch):
    """The memo symbols kept (one symvar pass back over the segments) = the closure of the
    Jacobian sparsity of every output and memo value against every memo symbol."""
    ca = law_module.ca
    seen = []
    real = law_module._used_memo
    monkeypatch.setattr(
        law_module, "_used_memo", lambda o, s: seen.append((o, s, real(o, s))) or seen[-1][2]
    )
    analyze_text(text)
    assert seen
    for outputs, segments, got in seen:
        syms = ca.vertcat(*[seg[0] for seg in segments])
        vals = ca.vertcat(*[seg[1] for seg in segments])
        out = ca.vertcat(*outputs)
        jac = ca.jacobian_sparsity(ca.vertcat(out, vals), syms)
        rows, cols = jac.get_triplet()
        needs: dict[int, set[int]] = {}
        for r, c in zip(rows, cols, strict=True):
            needs.setdefault(r, set()).add(c)
        want, frontier = set(), [c for r in range(out.numel()) for c in needs.get(r, ())]
        while frontier:
            c = frontier.pop()
            if c not in want:
                want.add(c)
                frontier += needs.get(out.numel() + c, ())
        assert set(np.flatnonzero(got).tolist()) == want
        assert 0 < len(want) < syms.numel() or syms.numel() == 0


def test_used_memo_follows_memo_values_back():
    """A value kept because a later memo value reads it (b0 = a1 + 1, output b0): a1 kept,
    a0, a2 and b1 dropped."""
    ca = law_module.ca
    x = ca.SX.sym("x")
    a = ca.vertcat(*[ca.SX.sym(f"a_{k}") for k in range(3)])
    b = ca.vertcat(*[ca.SX.sym(f"b_{k}") for k in range(2)])
    segments = [(a, ca.vertcat(x, 2 * x, ca.sin(x))), (b, ca.vertcat(a[1] + 1, a[2] * a[0]))]
    got = law_module._used_memo([ca.vertcat(b[0] * x)], segments)
    assert got.tolist() == [False, True, False, True, False]
    got = law_module._used_memo([b[1]], segments)
    assert got.tolist() == [True, False, True, False, True]
