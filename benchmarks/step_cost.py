"""Cost of one controller step per example: generated C vs binding vs CasADi vs numpy.

For each example: record a closed loop (the binding driving the true plant, so the states are the
ones the controller sees in use), then replay its (t, x) samples through

- the generated C in a tight C loop (gcc -O2, host), each pass restarting the controller;
- the ctypes binding's ``Controller.step`` from Python;
- the CasADi kernels from Python (``LawController.step``, i.e. ``Law.evaluate``);
- the numpy reference (``ReferenceController.step``);

all in this one process/run, median over repetitions, ratios against the C loop. Plus: instructions
per step (valgrind callgrind, inclusive cost of ``<name>_step`` / calls), the floating-point
operations per step (manifest flops: output + stages + residual x measured residual evaluations per
step) and the arithmetic limit from the machine throughput measured by ``throughput.c``.

    python benchmarks/step_cost.py [--rows 1000] [--reps 5] [--examples a.yaml ...] [--json F]
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from casadi_peer import baseline_law, casadi_variant  # noqa: E402
from common import (  # noqa: E402
    CFLAGS,
    EXAMPLES,
    compile_c,
    machine_line,
    median,
    table,
    write_report,
)

from fxtgen.codegen.build import Codegen, write_atomically  # noqa: E402
from fxtgen.codegen.loader import load  # noqa: E402
from fxtgen.derive.symbolic import LIBM_CALLS  # noqa: E402
from fxtgen.pipeline import prepare  # noqa: E402
from fxtgen.reference import ReferenceController
from fxtgen.sim.closed_loop import LawController, simulate  # noqa: E402

HERE = Path(__file__).resolve().parent
DEFAULT_EXAMPLES = [
    "paper_example_a.yaml",
    "robot_link.yaml",
    "nonaffine_benchmark.yaml",
    "three_mass.yaml",
]
CALL_NAMES = dict(LIBM_CALLS)


# ------------------------------------------------------------------ machine throughput
def machine_throughput(tmp: Path, n: int = 20_000_000) -> dict[str, float]:
    """ns per operation from throughput.c (ind_* = independent operands, dep_* = chained)."""
    exe = tmp / "throughput"
    compile_c([HERE / "throughput.c"], exe)
    out = subprocess.run([str(exe), str(n)], capture_output=True, text=True, check=True).stdout
    return {k: float(v) for k, v in (line.split() for line in out.splitlines())}


def call_histogram(f: ca.Function) -> dict[str, int]:
    hist: dict[str, int] = {}
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        if op in CALL_NAMES:
            hist[CALL_NAMES[op]] = hist.get(CALL_NAMES[op], 0) + 1
    return hist


def limit_ns(
    counts: dict[str, float], calls: dict[str, float], tp: dict[str, float], kind: str
) -> float:
    """Arithmetic limit: every operation at the measured ``kind`` (ind/dep) cost."""
    t = (counts["add/sub/mul"] + counts["other"]) * tp[f"{kind}_muladd"]
    t += counts["div"] * tp[f"{kind}_div"]
    for name, c in calls.items():
        key = f"{kind}_{name}"
        if name in ("fabs", "fmin", "fmax", "copysign", "floor", "ceil"):
            t += c * tp[f"{kind}_muladd"]  # single instructions after inlining
        else:
            t += c * tp.get(key, tp[f"{kind}_exp"])  # unmeasured libm: priced like exp
    return t


# ------------------------------------------------------------------ per example
class Counting:
    """Wraps a residual kernel to count its evaluations (= Newton iterations + final checks)."""

    def __init__(self, f: ca.Function):
        self.f, self.calls = f, 0

    def __call__(self, *args):
        self.calls += 1
        return self.f(*args)


def snapshot(binding_ctrl) -> dict:
    """The internal states of the binding's controller (to start another engine from them)."""
    c = binding_ctrl
    return {
        "theta": np.array(c.theta, float),
        "warm": np.array(getattr(c, "warm", []), float),
        "warm_prev": np.array(getattr(c, "warm_prev", []), float),
        "u_ext": float(getattr(c, "u_ext", 0.0)),
        "filt": np.array(getattr(c, "filt", []), float),
        "primed": bool(c.state.primed),
        "last_u": float(c.last_u),
    }


def replay(ctrl, ts, xs, start: int, snap: dict | None) -> float:
    """Seconds for ctrl.step over samples start.. after bringing ctrl to its state at start (the
    binding: untimed replay of the samples before; the Python engines: the binding's states)."""
    ctrl.reset()
    if snap is None:
        for t, x in zip(ts[:start], xs[:start], strict=True):
            ctrl.step(t, x)
    else:
        ctrl.theta, ctrl.warm = snap["theta"].copy(), snap["warm"].copy()
        ctrl.warm_prev = snap["warm_prev"].copy()
        ctrl.u_ext, ctrl.filt = snap["u_ext"], snap["filt"].copy()
        ctrl.primed, ctrl.last_u = snap["primed"], snap["last_u"]
    t0 = time.perf_counter()
    for t, x in zip(ts[start:], xs[start:], strict=True):
        ctrl.step(t, x)
    return time.perf_counter() - t0


def run_c(exe: Path, traj: Path, rows: int, passes: int, start: int = 0) -> tuple[list[float], int]:
    out = subprocess.run(
        [str(exe), str(traj), str(rows), str(passes), str(start)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split("\n")
    ns = [float(line.split()[1]) for line in out if line.startswith("pass")]
    calls = int(next(line for line in out if line.startswith("calls")).split()[1])
    return ns, calls


def callgrind(
    exe: Path, traj: Path, rows: int, name: str, tmp: Path, extra: tuple[str, ...] = ()
) -> dict:
    out_file = tmp / f"callgrind.{name}.out"
    proc = subprocess.run(
        [
            "valgrind",
            "--tool=callgrind",
            f"--callgrind-out-file={out_file}",
            str(exe),
            str(traj),
            str(rows),
            "1",
            *extra,
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    calls = int(
        next(line for line in proc.stdout.split("\n") if line.startswith("calls")).split()[1]
    )
    incl = subprocess.run(
        ["callgrind_annotate", "--inclusive=yes", str(out_file)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    pat = re.compile(rf"^\s*([\d,]+)\s.*[:\s]{name}_step(\s|$)")
    step_ir = next(
        int(m.group(1).replace(",", "")) for line in incl.splitlines() if (m := pat.match(line))
    )
    excl = subprocess.run(
        ["callgrind_annotate", str(out_file)], capture_output=True, text=True, check=True
    ).stdout
    funcs = []
    for line in excl.splitlines():
        m = re.match(r"^\s*([\d,]+)\s+\(\s*([\d.]+)%\)\s+(\S+)", line)
        if m and ":" in m.group(3) and "PROGRAM TOTALS" not in line:
            fn = m.group(3).split(":", 1)[1]
            funcs.append((fn, int(m.group(1).replace(",", "")) / calls))
    return {"ir_per_step": step_ir / calls, "functions": funcs[:8], "calls": calls}


#: CasADi's C in float: its calls made type-generic and its constants single (else every exp
#: is the double one and every constant promotes the expression to double)
CG_FLOAT_FLAGS = ("-include", "tgmath.h", "-fsingle-precision-constant")


def _pair(law, kernels_law, precision: str, spec_name: str, tmp: Path, tag: str) -> Path:
    """The pair executable: fxtgen's C of ``law`` and CasADi's C of ``kernels_law``."""
    name = law.chain.name
    gen = Codegen(law, precision, spec_name)
    d = write_atomically(gen.render(), tmp / f"pair-{tag}-{precision}" / name, False, name)
    for fname, text in casadi_variant(gen, kernels_law).items():
        (d / fname).write_text(text)
    harness = (
        (HERE / "pair_harness.c")
        .read_text()
        .replace("NAME_UPPER", name.upper())
        .replace("NAME", name)
    )
    (d / "pair.c").write_text(harness)
    cg_flags = CG_FLOAT_FLAGS if precision == "float" else ()
    cg_obj = d / f"{name}_cg.o"
    cmd = ["gcc", *CFLAGS, "-g", *cg_flags, "-I", str(d), "-c", str(d / f"{name}_cg.c")]
    subprocess.run([*cmd, "-o", str(cg_obj)], check=True)
    exe = d / "pair"
    compile_c([d / "pair.c", d / f"{name}.c", cg_obj], exe, include=d, flags=[*CFLAGS, "-g"])
    return exe


def _race(
    exe: Path, name: str, traj_file: Path, rows: int, start: int, end: int, passes: int, tmp: Path
) -> dict:
    """Both sides of one pair executable: median ns per step over alternating passes of the
    window, callgrind instructions per step over the whole loop, largest |du|."""
    lines = subprocess.run(
        [str(exe), str(traj_file), str(end), str(passes), str(start), "both"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    ns = {
        w: median([float(ln.split()[2]) for ln in lines if ln.startswith(f"pass {w}")])
        for w in ("fx", "cg")
    }
    whole = subprocess.run(
        [str(exe), str(traj_file), str(rows), "1", "0", "both"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    maxdu = float(next(ln for ln in whole.splitlines() if ln.startswith("maxdu")).split()[1])
    ir = {
        w: callgrind(exe, traj_file, rows, cname, tmp, ("0", w))["ir_per_step"]
        for w, cname in (("fx", name), ("cg", f"{name}_cg"))
    }
    return {"ns": ns["fx"], "ns_cg": ns["cg"], "ir": ir["fx"], "ir_cg": ir["cg"], "maxdu": maxdu}


def against_casadi_codegen(
    law, spec_name: str, traj_file: Path, rows: int, start: int, end: int, passes: int, tmp: Path
) -> dict:
    """fxtgen's C vs two CasADi-codegen peers in the same template, per precision, each pair in
    one executable (:func:`_race`): the baseline peer, CasADi's C of the baseline kernels
    (casadi_peer.baseline_law), and the strong peer, CasADi's C of fxtgen's own kernels (the
    printers on equal work); float: CasADi's C with CG_FLOAT_FLAGS."""
    name = law.chain.name
    base = baseline_law(law.chain)
    out = {}
    for precision in ("double", "float"):
        args = (name, traj_file, rows, start, end, passes, tmp)
        b = _race(_pair(law, base, precision, spec_name, tmp, "base"), *args)
        s = _race(_pair(law, law, precision, spec_name, tmp, "same"), *args)
        out[precision] = {
            **b,
            "ns_strong_fx": s["ns"],
            "ns_strong": s["ns_cg"],
            "ir_strong": s["ir_cg"],
            "maxdu_strong": s["maxdu"],
        }
    return out


def measure_example(
    spec: Path, rows: int, reps: int, passes: int, tmp: Path, tp: dict[str, float]
) -> dict:
    _, _, law = prepare(str(spec))
    gen = Codegen(law, "double", spec.name)
    files = gen.render()
    name = law.chain.name
    d = write_atomically(files, tmp / name, True, name)
    binding = load(d)
    manifest = json.loads(files["manifest.json"])

    # closed loop through the binding: the trajectory every engine then replays
    traj = simulate(law, controller=binding.Controller())
    ts, xs = traj.t, traj.x
    traj_file = tmp / f"{name}.bin"
    np.column_stack([ts, xs]).astype(np.float64).tofile(traj_file)
    harness = (
        (HERE / "step_harness.c")
        .read_text()
        .replace("NAME_UPPER", name.upper())
        .replace("NAME", name)
    )
    (d / "bench.c").write_text(harness)
    exe = d / "bench"
    compile_c([d / "bench.c", d / f"{name}.c"], exe, include=d, flags=[*CFLAGS, "-g"])

    k = min(rows, len(ts))
    start = (len(ts) - k) // 2  # a window in the middle of the run
    end = start + k
    tw, xw = ts[:end], xs[:end]
    c_full, _ = run_c(exe, traj_file, len(ts), passes)
    c_win, _ = run_c(exe, traj_file, end, passes, start)
    peer = against_casadi_codegen(law, spec.name, traj_file, len(ts), start, end, passes, tmp)

    bind = binding.Controller()
    law_ctrl = LawController(law)
    ref = ReferenceController(law.chain)
    engines = {"binding": bind, "casadi": law_ctrl, "numpy": ref}
    times: dict[str, list[float]] = {e: [] for e in engines}
    bind.reset()
    for t, x in zip(ts[:start], xs[:start], strict=True):
        bind.step(t, x)
    snap = snapshot(bind)
    for _ in range(reps):  # interleaved: same conditions for every engine
        for e, ctrl in engines.items():
            times[e].append(replay(ctrl, tw, xw, start, None if e == "binding" else snap) / k * 1e9)

    # Newton work: residual evaluations per step along the same window (CasADi driver)
    counters = [Counting(f) for f in law.residuals]
    law.residuals[:] = counters
    replay(LawController(law), tw, xw, start, snap)
    law.residuals[:] = [c.f for c in counters]
    res_per_step = {c.f.name(): c.calls / k for c in counters}

    flops = manifest["sizes"]["flops"]
    total = {key: 0.0 for key in ("add/sub/mul", "div", "call", "other")}
    calls: dict[str, float] = {}
    for f in gen.kernels():
        weight = res_per_step.get(f.name(), 1.0)
        for key, v in flops[f.name()].items():
            total[key] += weight * v
        for cname, c in call_histogram(f).items():
            calls[cname] = calls.get(cname, 0.0) + weight * c
    cg = callgrind(exe, traj_file, len(ts), name, tmp)
    c_ns = median(c_win)
    return {
        "name": name,
        "N": law.chain.N,
        "samples": len(ts),
        "window": k,
        "start": start,
        "traj_ok": traj.message is None,
        "c_ns_full": median(c_full),
        "c_ns": c_ns,
        "binding_ns": median(times["binding"]),
        "casadi_ns": median(times["casadi"]),
        "numpy_ns": median(times["numpy"]),
        "residual_evals_per_step": res_per_step,
        "flops": total,
        "ops": sum(total.values()),
        "calls": calls,
        "limit_ind_ns": limit_ns(total, calls, tp, "ind"),
        "limit_dep_ns": limit_ns(total, calls, tp, "dep"),
        "ir_per_step": cg["ir_per_step"],
        "profile": cg["functions"],
        "peer": peer,
    }


def report(results: list[dict], tp: dict[str, float]) -> list[str]:
    lines = ["## 1. Step cost per example", ""]
    lines += [
        f"Each engine replays the same recorded closed loop (the binding driving the true "
        f"plant from the spec's initial state, h = 1 ms). Ratios on a window of "
        f"{results[0]['window']} consecutive samples in the middle of the run (the C loop "
        f"replays the samples before it untimed; the Python engines start from the "
        f"binding's internal states there), all measured in one process, interleaved, "
        f"median of the repetitions; the whole-run C column is every sample from t = 0. "
        f"C: gcc {' '.join(CFLAGS)}, tight loop, `<name>_step` per sample. Instructions: "
        f"callgrind over the whole run.",
        "",
    ]
    rows = []
    for r in results:
        rows.append(
            [
                r["name"],
                r["N"],
                f"{r['c_ns']:.0f}",
                f"{r['c_ns_full']:.0f}",
                f"{r['binding_ns']:.0f} ({r['binding_ns'] / r['c_ns']:.1f}x)",
                f"{r['casadi_ns']:.0f} ({r['casadi_ns'] / r['c_ns']:.0f}x)",
                f"{r['numpy_ns']:.0f} ({r['numpy_ns'] / r['c_ns']:.0f}x)",
            ]
        )
    lines += table(
        [
            "example",
            "N",
            "C ns/step",
            "C ns/step (whole run)",
            "binding ns (x C)",
            "CasADi ns (x C)",
            "numpy ns (x C)",
        ],
        rows,
    )
    lines += [
        "",
        "fxtgen's C against the fair peer: CasADi's own C code generator applied to the "
        "kernel Functions of the same law derived without the step-cost economies of "
        "the generator (one exp per RBF node and step, pow for S_p and S_q, f_i whole in every "
        "Newton residual, the smooth start's blend in the first kernel at every step, no "
        "value handed from kernel to kernel beyond the memo of the Taylor series: "
        "benchmarks/casadi_peer.py; the template's Newton and finiteness tests and the "
        "tanh/atanh forms of fxtgen.derive.jets are shared by both), wrapped in the same template "
        "(Newton, faults, state) and linked into the same executable as `<name>_cg` "
        "(pair_harness.c); alternating passes over the same window, median ns per step; "
        "instructions per step by callgrind over the whole recorded loop (independent of "
        "the load on the host); max |du| between the two over the whole loop. The strong "
        "peer: CasADi's C of fxtgen's own kernels (the printers on equal work: same "
        "Functions, template, Newton loop, compiler and flags; float: CasADi's C compiled "
        "with `-include tgmath.h -fsingle-precision-constant`), in its own pair executable "
        "(its time ratio against fxtgen's passes in that executable). Each ratio names its "
        "peer; above 1: fxtgen ahead.",
        "",
    ]
    rows = []
    for r in results:
        for prec, p in r["peer"].items():
            rows.append(
                [
                    r["name"],
                    prec,
                    f"{p['ir']:.0f}",
                    f"{p['ir_cg']:.0f}",
                    f"{p['ir_cg'] / p['ir']:.2f}x",
                    f"{p['ns']:.0f}",
                    f"{p['ns_cg']:.0f}",
                    f"{p['ns_cg'] / p['ns']:.2f}x",
                    f"{p['maxdu']:.2g}",
                    f"{p['ir_strong']:.0f}",
                    f"{p['ir_strong'] / p['ir']:.2f}x",
                    f"{p['ns_strong']:.0f}",
                    f"{p['ns_strong'] / p['ns_strong_fx']:.2f}x",
                    f"{p['maxdu_strong']:.2g}",
                ]
            )
    lines += table(
        [
            "example",
            "precision",
            "fxtgen instr/step",
            "baseline peer instr/step",
            "instr ratio vs baseline peer",
            "fxtgen ns/step",
            "baseline peer ns/step",
            "time ratio vs baseline peer",
            "max |du| vs baseline peer",
            "strong peer instr/step",
            "instr ratio vs strong peer",
            "strong peer ns/step",
            "time ratio vs strong peer",
            "max |du| vs strong peer",
        ],
        rows,
    )
    lines += [
        "",
        "Work per step and the arithmetic limit (limit = every operation at the "
        "measured machine cost, independent operands = throughput bound; chained = latency "
        "bound):",
        "",
    ]
    rows = []
    for r in results:
        f = r["flops"]
        res = ", ".join(f"{k} {v:.2f}" for k, v in r["residual_evals_per_step"].items()) or "-"
        rows.append(
            [
                r["name"],
                f"{r['ir_per_step']:.0f}",
                res,
                f"{f['add/sub/mul']:.0f} / {f['div']:.0f} / {f['call']:.0f} / {f['other']:.0f}",
                f"{r['ops']:.0f}",
                f"{r['limit_ind_ns']:.0f}",
                f"{r['limit_dep_ns']:.0f}",
                f"{r['c_ns'] / r['limit_ind_ns']:.2f}x",
            ]
        )
    lines += table(
        [
            "example",
            "instructions/step (callgrind)",
            "residual evals/step",
            "ops add-mul / div / call / other",
            "ops total",
            "limit ns (throughput)",
            "limit ns (latency)",
            "C / limit",
        ],
        rows,
    )
    lines += [
        "",
        "libm calls per step (weighted by the Newton evaluations): "
        + "; ".join(
            f"{r['name']}: " + ", ".join(f"{k} {v:.0f}" for k, v in sorted(r["calls"].items()))
            for r in results
        ),
        "",
    ]
    lines += ["Machine throughput (`benchmarks/throughput.c`, ns per operation, median of 5):", ""]
    keys = sorted({k.split("_", 1)[1] for k in tp})
    lines += table(
        ["operation", "independent (throughput)", "chained (latency)"],
        [[k, f"{tp['ind_' + k]:.2f}", f"{tp['dep_' + k]:.2f}"] for k in keys],
    )
    lines += [
        "",
        "Callgrind profile of the C loop (exclusive instructions per step, top "
        "functions; kernels are inlined into `<name>_step` at -O2):",
        "",
    ]
    for r in results:
        lines.append(f"- {r['name']}: " + ", ".join(f"{fn} {ir:.0f}" for fn, ir in r["profile"]))
    return lines + [""]


def main(argv=None) -> list[str]:
    ap = argparse.ArgumentParser()
    ap.add_argument("--examples", nargs="*", default=DEFAULT_EXAMPLES)
    ap.add_argument("--rows", type=int, default=1000)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--passes", type=int, default=7)
    ap.add_argument("--throughput-n", type=int, default=20_000_000)
    ap.add_argument("--json", default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    print(machine_line(), flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="fxtgen-bench-"))
    try:
        tp = machine_throughput(tmp, args.throughput_n)
        results = []
        for ex in args.examples:
            # per operation, the fastest of the measurements: robust to other load on the host
            tp = {k: min(v, tp[k]) for k, v in machine_throughput(tmp, args.throughput_n).items()}
            p = Path(ex) if Path(ex).exists() else EXAMPLES / ex
            results.append(measure_example(p, args.rows, args.reps, args.passes, tmp, tp))
            r = results[-1]
            print(
                f"{r['name']}: C {r['c_ns']:.0f} ns, binding {r['binding_ns']:.0f}, CasADi "
                f"{r['casadi_ns']:.0f}, numpy {r['numpy_ns']:.0f}; {r['ir_per_step']:.0f} "
                f"instr/step, limit {r['limit_ind_ns']:.0f} ns",
                flush=True,
            )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    lines = report(results, tp)
    print("\n".join(lines))
    if args.json:
        Path(args.json).write_text(json.dumps({"results": results, "throughput": tp}, indent=1))
    write_report(args.out, lines)
    return lines


if __name__ == "__main__":
    main()
