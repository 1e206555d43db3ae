"""Tests of the generated C controller and its ctypes binding (fxtgen/codegen.py, cprint.py,
templates/*.j2): strict compilation with gcc and clang, structural rules (includes, no mutable
globals, no heap, banner), determinism, agreement with the numpy reference (fxtgen.evaluate.verify),
the binding standalone (without fxtgen), the fault semantics of docs/control-law.md section 4
and the Makefile / CMake builds."""

from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import math
import os
import pickle
import re
import shutil
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import run_cache

from fxtgen.codegen.build import Codegen
from fxtgen.pipeline import prepare

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ("paper_example_a", "robot_link", "nonaffine_benchmark", "robot_link_blf")
PRECISIONS = ("double", "float")
COMPILERS = ("gcc", "clang")
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-Wconversion", "-Wshadow"]
FLOAT_EXTRA = ["-Wdouble-promotion", "-Wfloat-conversion"]
#: Generous bounds for float builds (the official float tolerances are set elsewhere): they
#: only catch a float build that is broken, e.g. computing in the wrong precision or diverging.
FLOAT_BOUNDS = {"pointwise": 1e-2, "du": 1e-1, "dy": 1e-2}

OK, NONFINITE, CONSTRAINT, NEWTON = 0, 1, 2, 3


def spec_path(example: str) -> Path:
    return ROOT / "examples" / f"{example}.yaml"


@functools.cache
def pipeline_of(example: str):
    return prepare(str(spec_path(example)))


def law_of(example: str):
    return pipeline_of(example).law


@functools.cache
def rendered(example: str, precision: str) -> dict[str, str]:
    return Codegen(law_of(example), precision, f"{example}.yaml").render()


def write_files(files: dict[str, str], directory: Path) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (directory / name).write_text(text)
    return directory


# --------------------------------------------------------------------------------------------
# strict compilation
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("compiler", COMPILERS)
@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("example", EXAMPLES)
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_compiles_strictly(example, precision, compiler, tmp_path):
    if shutil.which(compiler) is None:
        pytest.skip(f"{compiler} not installed")
    d = write_files(rendered(example, precision), tmp_path / example)
    flags = STRICT + (FLOAT_EXTRA if precision == "float" else [])
    cmd = [compiler, *flags, "-O2", "-c", str(d / f"{example}.c"), "-o", str(tmp_path / "c.o")]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout}{proc.stderr}"
    assert proc.stderr == "", f"{' '.join(cmd)} printed diagnostics:\n{proc.stderr}"


@pytest.mark.parametrize("compiler", COMPILERS)
@pytest.mark.parametrize("precision", PRECISIONS)
def test_header_usable_from_strict_c99_program(precision, compiler, tmp_path):
    """A firmware-style caller: include the header, own the state, step, read the codes."""
    if shutil.which(compiler) is None:
        pytest.skip(f"{compiler} not installed")
    ex = "robot_link"
    d = write_files(rendered(ex, precision), tmp_path / ex)
    real = "double" if precision == "double" else "float"
    nan = "NAN" if precision == "double" else "(float)NAN"
    (d / "main.c").write_text(
        textwrap.dedent(f"""\
        #include <math.h>
        #include <stdio.h>
        #include "{ex}.h"
        int main(void)
        {{
            {ex}_state st;
            {real} x[ROBOT_LINK_NX] = {{ 0 }};
            {real} u = 0;
            int k;
            int bad = 0;
            int code;
            {ex}_init(&st);
            for (k = 0; k < 100; ++k) {{
                bad |= {ex}_step(&st, ({real})k * ROBOT_LINK_SAMPLE_TIME, x, &u) != ROBOT_LINK_OK;
            }}
            x[0] = {nan};
            code = {ex}_step(&st, 0, x, &u);
            printf("%d %d %d\\n", bad, code, st.status);
            return 0;
        }}
        """)
    )
    exe = tmp_path / "main"
    flags = STRICT + (FLOAT_EXTRA if precision == "float" else [])
    cmd = [
        compiler,
        *flags,
        "-I",
        str(d),
        str(d / "main.c"),
        str(d / f"{ex}.c"),
        "-o",
        str(exe),
        "-lm",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stderr}"
    run = subprocess.run([str(exe)], capture_output=True, text=True, check=True)
    assert run.stdout.split() == ["0", str(NONFINITE), str(NONFINITE)]


# --------------------------------------------------------------------------------------------
# structure of the generated C
# --------------------------------------------------------------------------------------------


def strip_comments_and_strings(code: str) -> str:
    code = re.sub(r"/\*.*?\*/", " ", code, flags=re.S)
    code = re.sub(r"//[^\n]*", " ", code)
    code = re.sub(r'"(?:\\.|[^"\\])*"', '""', code)
    return re.sub(r"'(?:\\.|[^'\\])*'", "''", code)


def file_scope(code: str) -> tuple[list[str], list[str]]:
    """(file-scope declarations, function bodies) of C source, preprocessor lines removed
    (and what only a C++ compiler sees: the header's extern "C" guards)."""
    code = re.sub(r"^#ifdef __cplusplus\n.*?^#endif\n", "", code, flags=re.S | re.M)
    code = strip_comments_and_strings(code)
    code = "\n".join(ln for ln in code.splitlines() if not ln.lstrip().startswith("#"))
    decls, bodies, acc = [], [], ""
    i = 0
    while i < len(code):
        ch = code[i]
        if ch == "{":
            depth, j = 1, i + 1
            while depth:
                if j >= len(code):
                    raise AssertionError("unbalanced braces in generated C")
                depth += {"{": 1, "}": -1}.get(code[j], 0)
                j += 1
            block = code[i:j]
            head = acc.strip()
            if head.endswith(")") and "=" not in head:  # a function definition
                bodies.append(block)
                decls.append(head + " {...}")
                acc = ""
            else:  # initializer or struct/union body: part of the declaration
                acc += block
            i = j
            continue
        if ch == ";":
            decls.append(acc.strip())
            acc = ""
        else:
            acc += ch
        i += 1
    assert not acc.strip(), f"trailing text at file scope: {acc.strip()!r}"
    return [d for d in decls if d], bodies


def mutable_data(code: str) -> list[str]:
    """File-scope object declarations that are not const, and static locals that are not const."""
    decls, bodies = file_scope(code)
    bad = []
    for d in decls:
        if d.endswith("{...}") or d.startswith("typedef"):
            continue
        words = re.findall(r"[A-Za-z_]\w*", d.split("=")[0])
        is_function_prototype = "=" not in d and re.search(
            r"\w\s*\([^()]*(\([^()]*\))*[^()]*\)$", d
        )
        if is_function_prototype:
            continue
        if "const" not in words:
            bad.append(d)
    for body in bodies:
        for m in re.finditer(r"\bstatic\b(?![^;]*\bconst\b)[^;]*;", body):
            bad.append(m.group(0))
    return bad


def test_mutable_data_detector_can_fail():
    code = textwrap.dedent("""\
        #include <math.h>
        typedef double r_t;
        static const double kb[2] = { 1.0, 2.0 };
        static double counter;
        int total = 0;
        struct s { int a; } instance;
        static void f(const double *s, double *out);
        static void f(const double *s, double *out)
        {
            static int calls = 0;
            out[0] = s[0] + kb[calls];
        }
        int g(void) { return 0; }
        """)
    bad = mutable_data(code)
    assert any("counter" in b for b in bad)
    assert any("total" in b for b in bad)
    assert any("instance" in b for b in bad)
    assert any("calls" in b for b in bad)
    assert not any("kb" in b for b in bad)
    assert not any("r_t" in b for b in bad)


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("example", EXAMPLES)
def test_c_structure(example, precision):
    files = rendered(example, precision)
    c = files[f"{example}.c"]
    h = files[f"{example}.h"]
    includes_c = re.findall(r"^\s*#\s*include\s*(\S+)", c, flags=re.M)
    assert sorted(includes_c) == sorted([f'"{example}.h"', "<math.h>"]), includes_c
    includes_h = re.findall(r"^\s*#\s*include\s*(\S+)", h, flags=re.M)
    assert includes_h == [], includes_h
    assert mutable_data(c) == []
    assert mutable_data(h) == []
    # the constraint bounds are a static const table: the detector must see it as allowed
    assert any(d.startswith("static const") for d in file_scope(c)[0])
    for text in (c, h):
        stripped = strip_comments_and_strings(text)
        assert not re.search(r"\b(malloc|calloc|realloc|free|alloca)\s*\(", stripped)
        assert not re.search(r"\b(printf|fprintf|puts|exit|abort|assert)\s*\(", stripped)
        first = text.splitlines()[0]
        assert first.startswith("/* Generated by fxtgen "), first
        assert f"from {example}.yaml " in first and first.endswith("*/"), first
        assert law_of(example).chain.spec_hash in first
    for name in ("Makefile", "CMakeLists.txt", f"{example}.py"):
        first = files[name].splitlines()[0]
        assert first.startswith("# Generated by fxtgen ") and f"from {example}.yaml " in first
    if precision == "float":
        body = strip_comments_and_strings(c)
        # no double literal (digits without an f suffix) and no double math call
        lits = re.findall(r"(?<![\w.])(\d+\.\d*(?:e[-+]?\d+)?|\d+e[-+]?\d+)(f?)(?![\w.])", body)
        assert lits and all(suffix == "f" for _, suffix in lits), [v for v, s in lits if s != "f"][
            :5
        ]
        assert not re.search(r"\bdouble\b", body)
        calls = set(
            re.findall(r"\b(sin|cos|tan|exp|log|sqrt|fabs|pow|tanh|atan2|fmin|fmax)\s*\(", body)
        )
        assert calls == set(), calls


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("example", EXAMPLES)
def test_manifest_hashes_match_files(example, precision):
    files = rendered(example, precision)
    man = json.loads(files["manifest.json"])
    assert man["name"] == example and man["precision"] == precision
    assert man["spec"] == f"{example}.yaml"
    assert set(man["files"]) == set(files) - {"manifest.json"}
    for name, digest in man["files"].items():
        assert hashlib.sha256(files[name].encode()).hexdigest() == digest, name


# --------------------------------------------------------------------------------------------
# determinism
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("example", EXAMPLES)
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_render_is_deterministic_in_process(example, precision):
    law = law_of(example)
    first = Codegen(law, precision, f"{example}.yaml").render()
    again = Codegen(law, precision, f"{example}.yaml").render()
    fresh = Codegen(prepare(str(spec_path(example))).law, precision, f"{example}.yaml").render()
    for other in (again, fresh):
        assert set(other) == set(first)
        for name in first:
            assert other[name].encode() == first[name].encode(), name


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_render_is_deterministic_across_processes():
    """Another interpreter with another hash seed renders the same bytes."""
    script = textwrap.dedent("""\
        import hashlib, json, sys
        from fxtgen.pipeline import prepare
        from fxtgen.codegen.build import Codegen
        out = {}
        for ex in sys.argv[2:]:
            law = prepare(sys.argv[1] + "/" + ex + ".yaml").law
            for p in ("double", "float"):
                for name, text in Codegen(law, p, ex + ".yaml").render().items():
                    out[ex + "/" + p + "/" + name] = hashlib.sha256(text.encode()).hexdigest()
        print(json.dumps(out, sort_keys=True))
        """)
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    proc = subprocess.run(
        [sys.executable, "-c", script, str(ROOT / "examples"), *EXAMPLES],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    theirs = json.loads(proc.stdout)
    ours = {
        f"{ex}/{p}/{name}": hashlib.sha256(text.encode()).hexdigest()
        for ex in EXAMPLES
        for p in PRECISIONS
        for name, text in rendered(ex, p).items()
    }
    assert theirs == ours


# --------------------------------------------------------------------------------------------
# agreement with the numpy reference
# --------------------------------------------------------------------------------------------


class RecordedReference:
    """verify's reference controller, its steps recorded per chain and replayed when a later
    loop gives it the same inputs bit for bit: the reference's own closed loop (its own plant
    copy from x(0)) depends on the chain alone, so the double and the float verify of an example
    step it once (the non-affine benchmark's 1 s loops: ~20 s CPU). At the first input that
    differs, a real :class:`~fxtgen.reference.ReferenceController` is stepped through the
    recorded inputs and takes over. The records are shared by the run's workers
    (tests/run_cache.py)."""

    logs: dict[str, list] = {}
    grown: set[str] = set()

    def __init__(self, chain) -> None:
        self.chain, self.k, self.real, self.status = chain, 0, None, 0
        self.key = hashlib.sha256(pickle.dumps(chain)).hexdigest()
        if self.key not in self.logs:
            self.logs[self.key] = run_cache.load("reference-loop", self.key) or []
        self.log, self.on_log = self.logs[self.key], True

    def step(self, t, x, yd=None) -> float:
        seen = (float(t), np.array(x, float), None if yd is None else np.array(yd, float))
        if self.real is None and self.on_log and self.k < len(self.log):
            (t0, x0, yd0), u, status = self.log[self.k]
            if t0 == seen[0] and x0.tobytes() == seen[1].tobytes() and _same(yd0, seen[2]):
                self.k, self.status = self.k + 1, status
                return u
            self.on_log = False
        if self.real is None:
            from fxtgen.reference import ReferenceController

            self.real = ReferenceController(self.chain)
            for (tk, xk, ydk), _, _ in self.log[: self.k]:
                self.real.step(tk, xk.copy(), None if ydk is None else ydk.copy())
        u = self.real.step(t, x, yd)
        self.status = self.real.status
        self.on_log = self.on_log and self.k == len(self.log)
        if self.on_log:
            self.log.append((seen, u, self.status))
            self.grown.add(self.key)
        self.k += 1
        return u

    @classmethod
    def keep(cls) -> None:
        """Store the records that grew for the other workers."""
        for key in cls.grown:
            run_cache.store("reference-loop", key, cls.logs[key])
        cls.grown.clear()


def _same(a, b) -> bool:
    return (a is None and b is None) or (
        a is not None and b is not None and a.tobytes() == b.tobytes()
    )


def _rows(example: str, precision: str) -> list[dict]:
    """verify as `fxtgen verify` runs it (given the spec: the double build's closed loops run
    in the C simulator and are replayed against the reference in batches, 2 s of loop; the
    float build's loop steps the binding beside the reference's own, sample by sample, over
    verify's default window: the 1 s transient, where the worst differences lie; so does the
    double build where the replay does not apply, the extended input of the non-affine
    benchmark, whose reference loop cost 2 x 24 s CPU over 2 s), 200 points."""
    from fxtgen.evaluate import verify as V

    p = pipeline_of(example)
    replayed = not (p.law.chain.extended or p.law.chain.compensation == "filter")
    seconds = 2.0 if precision == "double" and replayed else None
    with mock.patch.object(V, "ReferenceController", RecordedReference):
        rows = V.verify(
            p.law, f"{example}.yaml", precision=precision, points=200, t_final=seconds, spec=p.spec
        )
    RecordedReference.keep()
    print(f"\n{example} ({precision}):\n{V.format_table(rows)}")
    return rows


def test_recorded_reference_replays_and_takes_over():
    """The recorder gives verify the real reference's outputs: replayed on the same inputs,
    computed afresh (after the recorded prefix) from the first input that differs."""
    from fxtgen.reference import ReferenceController

    ch = law_of("robot_link").chain
    ch = replace(ch, t_final=ch.t_final + 1e-3)  # a chain of its own: nothing recorded yet
    h, x0 = ch.sample_time, np.array(ch.initial_state, float)

    def loop(ctrl, kick: int | None = None) -> list:
        x, out = x0.copy(), []
        for k in range(40):
            if k == kick:
                x = x + 1e-3
            out.append((ctrl.step(k * h, x), ctrl.status))
            x = x + h * np.r_[x[1:], 0.0]
        return out

    first = loop(RecordedReference(ch))
    assert first == loop(ReferenceController(ch))
    log = RecordedReference.logs[RecordedReference(ch).key]
    assert len(log) == 40
    log[5] = (log[5][0], log[5][1] + 1.0, log[5][2])  # a replayed sample is the record's
    replayed = loop(RecordedReference(ch))
    assert replayed[5][0] == first[5][0] + 1.0 and replayed[:5] == first[:5]
    log[5] = (log[5][0], first[5][0], log[5][2])
    assert loop(RecordedReference(ch), kick=20) == loop(ReferenceController(ch), kick=20)
    assert len(log) == 40  # the diverged loop recorded nothing
    RecordedReference.grown.clear()


@pytest.mark.slow
@pytest.mark.parametrize("example", EXAMPLES)
def test_verify_double_passes(example):
    rows = _rows(example, "double")
    assert len(rows) >= 5
    failed = [r for r in rows if not r["pass"]]
    assert not failed, failed
    if law_of(example).na:
        assert any("Newton" in r["check"] for r in rows)


@pytest.mark.slow
@pytest.mark.parametrize("example", EXAMPLES)
def test_verify_float_errors_bounded(example):
    rows = _rows(example, "float")
    by = {r["check"]: r for r in rows}
    point = next(r for c, r in by.items() if c.startswith("pointwise"))
    du = next(r for c, r in by.items() if "du" in c)
    dy = next(r for c, r in by.items() if "dy" in c)
    observed = {
        "pointwise": float(point["max_error"]),
        "du": float(du["max_error"]),
        "dy": float(dy["max_error"]),
    }
    print(f"float {example}: observed max errors {observed} (bounds {FLOAT_BOUNDS})")
    for key, bound in FLOAT_BOUNDS.items():
        assert math.isfinite(observed[key]) and observed[key] < bound, (key, observed, by)
    # float is not double in disguise: some rounding must show up pointwise
    assert point["max_error"] > 1e-9, observed
    faults = [r for r in rows if r["check"].startswith("fault")]
    assert faults and all(r["pass"] for r in faults), faults


# --------------------------------------------------------------------------------------------
# builds shared by the binding tests
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def built():
    """example -> directory with the double build compiled (lib<name>.so): the run's shared
    build of that content (tests/run_cache.py), the one verify's build_temporary loads too."""
    return {ex: run_cache.compiled(rendered(ex, "double"), ex, "double") for ex in EXAMPLES}


@pytest.fixture(scope="module")
def bindings(built):
    import fxtgen

    return {ex: fxtgen.load(d) for ex, d in built.items()}


def _reference_y(example: str, t: float) -> float:
    from fxtgen.reference import Reference

    return float(Reference(law_of(example).chain).yd_derivatives(t)[0])


def _fields(c) -> dict[str, bytes]:
    """Raw bytes of every state field but `status` (which reports the last call)."""
    st = c.state
    out = {}
    for name, _ in type(st)._fields_:
        if name == "status":
            continue
        desc = getattr(type(st), name)
        out[name] = ctypes.string_at(ctypes.addressof(st) + desc.offset, desc.size)
    return out


def _warm(example, binding, steps: int = 20):
    """A controller that has run `steps` good samples from the spec's initial state."""
    ch = law_of(example).chain
    c = binding.Controller()
    x0 = np.array(ch.initial_state, float)
    for k in range(steps):
        u = c.step(k * ch.sample_time, x0)
        assert c.status == OK and math.isfinite(u)
    return c, x0, steps * ch.sample_time


# --------------------------------------------------------------------------------------------
# the binding without fxtgen
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("example", EXAMPLES)
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_binding_standalone_without_fxtgen(example, built, tmp_path):
    ch = law_of(example).chain
    x = list(ch.initial_state)
    x[0] += 0.3 * ch.steps[0].kb  # a tracking error, so that theta adapts
    script = textwrap.dedent(f"""\
        import json, math, sys
        sys.modules["fxtgen"] = None
        try:
            import fxtgen  # noqa: F401
        except ImportError:
            pass
        else:
            raise SystemExit("fxtgen importable")
        sys.path.insert(0, {str(built[example])!r})
        import {example} as m
        c = m.Controller()
        theta0 = c.theta.tolist()
        us, codes = [], []
        for k in range(50):
            us.append(c.step(k * m.SAMPLE_TIME, {x!r}))
            codes.append(c.status)
        moved = c.theta.tolist()
        c.reset()
        print(json.dumps({{"theta0": theta0, "moved": moved, "after_reset": c.theta.tolist(),
                          "us": us, "codes": codes, "status": c.status, "last_u": c.last_u,
                          "mods": sorted(k for k in sys.modules if k.startswith("fxtgen")
                                         and sys.modules[k] is not None)}}))
        """)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run(
        [sys.executable, "-I", "-c", script], capture_output=True, text=True, cwd=tmp_path, env=env
    )
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["mods"] == []
    assert res["codes"] == [OK] * 50
    assert all(math.isfinite(u) for u in res["us"])
    assert any(u != 0.0 for u in res["us"])
    expected0 = [s.theta0 for s in ch.steps]
    assert res["theta0"] == pytest.approx(expected0, abs=0)
    if ch.law == "blf":  # theta' = 0 (docs/control-law.md section 8): theta never moves
        assert res["moved"] == res["theta0"]
    else:
        assert res["moved"] != res["theta0"], "theta did not adapt: reset check would be vacuous"
    assert res["after_reset"] == pytest.approx(expected0, abs=0)
    assert res["status"] == OK
    assert res["last_u"] == (ch.u0 if ch.extended else 0.0)


# --------------------------------------------------------------------------------------------
# faults (docs/control-law.md section 4) directly through the binding
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("example", EXAMPLES)
def test_fault_nan_state(example, bindings):
    b = bindings[example]
    c, x0, t = _warm(example, b)
    for j in range(x0.size):
        before, last = _fields(c), c.last_u
        x = x0.copy()
        x[j] = math.nan
        u = c.step(t, x)
        assert c.status == NONFINITE
        assert u == last and math.isfinite(u) and u != 0.0
        assert _fields(c) == before, f"state changed on NaN in x[{j}]"
    x = x0.copy()
    x[0] = math.inf
    before, last = _fields(c), c.last_u
    assert c.step(t, x) == last and c.status == NONFINITE and _fields(c) == before
    # and the controller recovers on the next good sample
    assert math.isfinite(c.step(t, x0)) and c.status == OK
    assert _fields(c) != before


@pytest.mark.parametrize("t_bad", [math.inf, -math.inf, math.nan])
@pytest.mark.parametrize("example", EXAMPLES)
def test_fault_nonfinite_time(example, bindings, t_bad):
    c, x0, _ = _warm(example, bindings[example])
    before, last = _fields(c), c.last_u
    u = c.step(t_bad, x0)
    assert c.status == NONFINITE and u == last and _fields(c) == before


def _reference_after(example: str, chain, steps: int, t: float, x):
    """The reference controller after `steps` samples from x(0), then one at (t, x)."""
    from fxtgen.reference import ReferenceController

    r = ReferenceController(chain)
    x0 = np.array(chain.initial_state, float)
    for k in range(steps):
        r.step(k * chain.sample_time, x0)
    return r, r.step(t, x)


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("example", EXAMPLES)
def test_fault_constraint(example, bindings, sign):
    """Outside the constrained set the output is the fallback of docs/control-law.md section 8:
    the law with z_i/kb_i clipped to 1 - delta, as the reference computes it; theta is held."""
    ch = law_of(example).chain
    assert ch.fallback is not None  # the default
    c, x0, t = _warm(example, bindings[example])
    before, last = _fields(c), c.last_u
    x = x0.copy()
    x[0] = _reference_y(example, t) + sign * 1.5 * ch.steps[0].kb
    u = c.step(t, x)
    r, ur = _reference_after(example, ch, 20, t, x)
    assert c.status == CONSTRAINT and r.status == CONSTRAINT
    assert math.isfinite(u) and u != last
    assert u == pytest.approx(ur, rel=1e-9, abs=1e-9)
    assert _fields(c)["theta"] == before["theta"]
    assert c.z[0] == pytest.approx(x[0] - _reference_y(example, t), rel=1e-12)
    # just inside the bound is admissible for step 1 (the run continues from x0 afterwards)
    x[0] = _reference_y(example, t) + sign * 0.5 * ch.steps[0].kb
    c.step(t, x)
    assert c.status in (OK, CONSTRAINT)
    if c.status == CONSTRAINT:  # then a later z_i is violated, never z_1
        assert abs(c.z[0]) < ch.steps[0].kb


def test_fallback_brings_the_loop_back(bindings):
    """Robot link, its smooth start captured on y_d, then outside the constrained set (z_1 = 0.2
    = 2 kb_1): the fallback
    output, limited to actuator.max = 5, steers it back inside (hold stays at u = 0)."""
    from fxtgen.sim.closed_loop import plant_rk4

    ch = law_of("robot_link").chain
    c = bindings["robot_link"].Controller()
    c.step(0.0, np.array([_reference_y("robot_link", 0.0), 0.0]))  # smooth start captured on
    rk4 = plant_rk4(ch, ch.sample_time)  # y_d, then the plant is off
    x = np.array([0.2, 0.0])
    codes = []
    for k in range(3000):
        t = k * ch.sample_time
        u = c.step(t, x)
        codes.append(c.status)
        assert math.isfinite(u)
        x = np.asarray(rk4(t, x, u), float).ravel()
    assert codes[0] == CONSTRAINT
    assert codes[-500:] == [OK] * 500, "not back inside the set for the last 0.5 s"
    assert abs(x[0] - _reference_y("robot_link", 3.0)) < 1e-2


def test_fault_constraint_hold():
    """`fallback: hold` keeps the old semantics: last output, internal states untouched."""
    from fxtgen.codegen.loader import build_temporary
    from fxtgen.derive.law import derive

    ex = "robot_link"
    ch = replace(law_of(ex).chain, fallback=None)
    b = build_temporary(derive(ch))
    c = b.Controller()
    x0 = np.array(ch.initial_state, float)
    for k in range(20):
        c.step(k * ch.sample_time, x0)
    t = 20 * ch.sample_time
    before, last = _fields(c), c.last_u
    x = x0.copy()
    x[0] = _reference_y(ex, t) + 1.5 * ch.steps[0].kb
    u = c.step(t, x)
    assert c.status == CONSTRAINT and u == last and _fields(c) == before
    _, ur = _reference_after(ex, ch, 20, t, x)
    assert ur == pytest.approx(last, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("example", EXAMPLES)
def test_fault_newton_warm_start(example, bindings):
    law = law_of(example)
    if not law.na:
        pytest.skip(f"{example} has no implicit step")
    c, x0, t = _warm(example, bindings[example])
    for j in range(law.na):
        c.state.a[j] = 1e300
    before, last = _fields(c), c.last_u
    u = c.step(t, x0)
    assert c.status == NEWTON and u == last and _fields(c) == before
    assert c.warm.tolist() == [1e300] * law.na


def test_evaluate_reports_status_codes(bindings):
    """The raw kernel entry: the same codes for a non-finite or infeasible augmented state."""
    ex = "robot_link"
    law = law_of(ex)
    c = bindings[ex].Controller()
    theta = np.zeros(law.chain.N)
    s = law.state_vector(0.0, np.zeros(law.chain.N), theta, None, None)
    assert c.evaluate(s)["status"] == OK
    s_nan = np.array(s, float)
    s_nan[0] = math.nan
    assert c.evaluate(s_nan)["status"] == NONFINITE
    s_out = np.array(s, float)
    s_out[1] = 2 * law.chain.steps[0].kb
    assert c.evaluate(s_out)["status"] == CONSTRAINT


# --------------------------------------------------------------------------------------------
# Makefile and CMake
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("example", ["robot_link", "paper_example_a"])
def test_cmake_build(example, tmp_path):
    if shutil.which("cmake") is None:
        pytest.skip("cmake not installed")
    d = write_files(rendered(example, "double"), tmp_path / example)
    b = tmp_path / "build"
    for cmd in (["cmake", "-S", str(d), "-B", str(b)], ["cmake", "--build", str(b)]):
        proc = subprocess.run(cmd, capture_output=True, text=True)
        assert proc.returncode == 0, f"{' '.join(cmd)}:\n{proc.stdout}\n{proc.stderr}"
    assert (b / f"lib{example}.a").is_file()
    assert (b / f"lib{example}.so").is_file()
    assert not any(p.suffix in (".o", ".so", ".a") for p in d.iterdir()), "built in the source"


@pytest.mark.parametrize("example", ["robot_link", "nonaffine_benchmark"])
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_make_builds_and_binding_loads_it(example, tmp_path):
    if shutil.which("make") is None:
        pytest.skip("make not installed")
    d = write_files(rendered(example, "double"), tmp_path / example)
    proc = subprocess.run(["make", "-C", str(d)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (d / f"lib{example}.a").is_file() and (d / f"lib{example}.so").is_file()
    import fxtgen

    mod = fxtgen.load(d)  # must use the make-built library, not compile another
    c = mod.Controller(str(d / f"lib{example}.so"))
    u = c.step(0.0, law_of(example).chain.initial_state)
    assert c.status == OK and math.isfinite(u)
    proc = subprocess.run(["make", "-C", str(d), "clean"], capture_output=True, text=True)
    assert proc.returncode == 0
    assert not list(d.glob("*.o")) and not list(d.glob("lib*"))


@pytest.mark.parametrize(
    "x0, t0", [((1.8, 0.0, 0.0), 0.0), ((-0.6, 0.5, 0.0), 0.25), ((0.4, -0.8, 2.5), 1.1)]
)
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_smooth_start_captured_from_the_measurement(bindings, x0, t0):
    """One build, started from x(0) other than the spec's (1.8 is beyond kb_1 = 1.5 from y_d),
    late (t0 = 0.25, 1.1) and off rest: the first step captures (t0, c_0, c_1, c_2), the Taylor
    coefficients of x_1 - y_d at t0 along the nominal flow (c_1 = f_1(x) - y_d'(t0), computed
    here by hand), so every z_i = 0 there, and the loop matches the reference controller's
    sample by sample; init re-captures."""
    from fxtgen.reference import ReferenceController
    from fxtgen.sim.closed_loop import plant_rk4

    ch = replace(law_of("paper_example_a").chain, initial_state=x0)
    assert ch.transition == 2.0 and ch.start_order == 3
    c, r = bindings["paper_example_a"].Controller(), ReferenceController(ch)
    rk4 = plant_rk4(ch, ch.sample_time)
    x, worst = np.array(x0), 0.0
    x1, x2 = x0[0], x0[1]
    f1 = x2 * math.sin(x1) + (3 + x1**2) * (x2 + x2**3)  # the spec's f_1 (s1 = 1)
    for k in range(400):
        t = k * ch.sample_time + t0
        u, ur = c.step(t, x), r.step(t, x)
        assert c.status == r.status == OK
        worst = max(worst, abs(u - ur) / max(1.0, abs(ur)))
        if k == 0:
            np.testing.assert_allclose(c.start, r.start, rtol=1e-14, atol=1e-14)
            np.testing.assert_allclose(
                c.start[:3], [t0, x1 - math.sin(t0), f1 - math.cos(t0)], rtol=1e-14, atol=1e-14
            )
            assert np.max(np.abs(c.z / law_of("paper_example_a").kb)) <= 1e-12
        x = np.asarray(rk4(t, x, u), float).ravel()
    assert worst <= 1e-8
    first = c.start
    c.step(t0 + 0.5, x)
    np.testing.assert_array_equal(c.start, first)  # held after the first step
    c.reset()  # init: the next step captures again
    assert c.start is None
    c.step(3.0, np.array([0.2, 0.0, 0.0]))
    assert c.start[0] == 3.0 and c.start[1] == pytest.approx(0.2 - math.sin(3.0), abs=1e-15)
    assert np.max(np.abs(c.z)) <= 1e-12


def test_start_offset_loop_is_the_kernel_bit_for_bit(bindings):
    """The C's start_offset (the start's head kernel printed into it, then the other bisections
    of log T_d in a loop of the template) captures what fxtgen.derive.law.start_rate computes
    in CasADi, bit for bit, on first samples where T itself fits (r = 1 / T) and where the
    bisection picks a shorter T_d."""
    law = law_of("paper_example_a")
    lo, hi = np.array([law.chain.box[x] for x in law.chain.plant_states]).T
    rng = np.random.default_rng(7)
    rates = set()
    for _ in range(200):
        x, t = rng.uniform(lo, hi) * rng.choice([1e-3, 0.1, 1.0]), rng.uniform(0.0, 5.0)
        c = bindings["paper_example_a"].Controller()
        c.step(t, x)
        want = law.start_at(t, x)
        np.testing.assert_array_equal(c.start, want)
        rates.add(want[-1] == 1.0 / law.chain.transition)
    assert rates == {True, False}


def test_transition_0_compiles_no_smooth_start():
    """`transition: 0`: s, the state struct and the kernels are the paper's (nothing captured)."""
    from fxtgen.derive.law import derive

    law = derive(replace(law_of("robot_link").chain, transition=0.0))
    files = Codegen(law, "double", "robot_link.yaml").render()
    assert law.start is None and law.ns == 1 + 2 + 2
    assert "S_START" not in files["robot_link.c"] and "start_offset" not in files["robot_link.c"]
    assert "start[2]" not in files["robot_link.h"]
    assert "start = property" not in files["robot_link.py"]
    smooth = rendered("robot_link", "double")
    assert "start_offset(s, &s[S_START + 1]);" in smooth["robot_link.c"]
    assert "start[4]" in smooth["robot_link.h"]  # (t0, c_0, c_1, r): value and slope matched


def test_kernels_printed_once_per_law_render_as_printed_afresh(monkeypatch):
    """A law rendered at another sample time reuses its printed kernels (codegen.build._PRINTED):
    the files equal a render with nothing remembered; another precision is printed anew."""
    import fxtgen.codegen.build as build

    law = law_of("paper_example_a")
    other = replace(law, chain=replace(law.chain, sample_time=0.004))
    Codegen(law, "double", "a.yaml").render()
    calls, printer = [], build.print_kernel
    monkeypatch.setattr(
        build, "print_kernel", lambda *a, **k: calls.append(a[1]) or printer(*a, **k)
    )
    remembered = Codegen(other, "double", "a.yaml").render()
    assert calls == []
    build._PRINTED.clear()
    assert Codegen(other, "double", "a.yaml").render() == remembered
    assert calls  # printed again once forgotten
    calls.clear()
    Codegen(other, "float", "a.yaml").render()
    assert calls


def test_printed_kernel_memo_never_serves_another_print(monkeypatch):
    """Renders that share kernel objects but not the printing options (another name, so
    another real type; another precision; another sample time, the same print) and another
    law's kernels, interleaved through codegen.build._PRINTED, give the files of each render
    with nothing remembered: the key holds everything the print reads (the memo alias, lazy
    paths and unread slots are read from the kernels, the memo offsets follow from their
    output sizes)."""
    import fxtgen.codegen.build as build

    paper, robot = law_of("paper_example_a"), law_of("robot_link")
    renamed = replace(paper, chain=replace(paper.chain, name="renamed"))
    slower = replace(paper, chain=replace(paper.chain, sample_time=0.004))
    renders = [
        (paper, "double"),
        (renamed, "double"),
        (robot, "double"),
        (paper, "float"),
        (slower, "double"),
        (robot, "float"),
    ]
    monkeypatch.setattr(build, "_PRINTED", {})
    through = [Codegen(law, p, "a.yaml").render() for law, p in renders]
    assert len(build._PRINTED) == 5  # slower's render is paper's print
    for (law, p), files in zip(renders, through, strict=True):
        build._PRINTED.clear()
        assert Codegen(law, p, "a.yaml").render() == files
