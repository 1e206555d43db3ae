"""Derivation cost against chain length N (docs/control-law.md section 3), fxtgen vs naive.

A synthetic pure-feedback chain of order N with non-affine middle steps (Newton + implicit
function theorem) and the full law (exact coupling, patched powers, tanh NN terms, ramp):

    x_i' = x_{i+1} + x_{i+1}^3 / 20 + 0.05 x_i sin(x_1)     (i < N)
    x_N' = 0.2 x_1 x_N + u,     y_d = 0.5 sin(t / 2),     box [-2, 2] per state

started on its reference path: x(0) is the state whose output and first N - 1 derivatives
are y_d's at t = 0 (the chain's flat inverse, by truncated power series: :func:`on_reference`),
so the law starts with every z_i(0) = 0 and `transition: 0` (nothing to blend). What holds
the loop for N up to 12 (benchmarks/results.md section 2, each measured with `fxtgen
simulate` over 20 s): y_d = 0.5 sin(t) drives the path out of the box from N = 10 on (|x_12|
up to 10: the cubic terms' harmonics), 0.5 sin(t / 2) keeps it within 0.5; from x(0) = 0
the start's blend must build y'..y^(N-1) itself (N = 8: |x_7| = 17 at 0.08 s, the sampled
loop diverged at 0.2 s); the default `transition: auto` with x(0) on the path holds N = 8
but not N = 12, where the blend's derivative terms turn x(0)'s 1e-11 rounding into |x_12| =
12 at 0.07 s.

For each N and each derivation (fxtgen: lazy Taylor series + graph cut + CSE; naive: nested
``jtimes`` along the flow, no cut, no CSE, see benchmarks/naive.py): derivation time (analysis
excluded), CasADi instructions of all kernels, generated C lines, build time (fxtgen: the whole
`fxtgen build` in a subprocess, wall and CPU; naive: derive + render + gcc -O2 -c) and ns per
successful controller step in a tight C loop (with the count of steps that returned OK), and the
closed loop of the built library on the plant over t_final (reached or where it stopped, and the
late error max |y - y_d| over the last half). Each
(N, derivation) runs
in a child process with a time limit; the naive sweep stops at the first N over the limit.
Fits instructions(N) with a power law and an exponential and plots both derivations.

    python benchmarks/scaling.py [--max-order 12] [--naive-max 12] [--limit 120]
                                 [--out benchmarks/scaling.md] [--plot benchmarks/scaling.png]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_line, table, write_report  # noqa: E402

from fxtgen.analysis.analyze import analyze  # noqa: E402
from fxtgen.codegen.build import Codegen, write_atomically  # noqa: E402
from fxtgen.derive.law import derive
from fxtgen.spec.load import spec_from_dict  # noqa: E402

#: seconds of the closed loop each chain must hold
T_FINAL = 20.0
#: y_d = AMPLITUDE sin(OMEGA t)
AMPLITUDE, OMEGA = 0.5, 0.5
#: x_i' = x_(i+1) + CUBIC x_(i+1)^3 + SWAY x_i sin(x_1) (i < N), x_N' = LAST x_1 x_N + u
CUBIC, SWAY, LAST = 1.0 / 20.0, 0.05, 0.2


def _times(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product of two truncated power series (coefficients of t^0, t^1, ..)."""
    return np.convolve(a, b)[: len(a)]


def _sin(s: np.ndarray) -> np.ndarray:
    """sin of a truncated power series: S' = C s', C' = -S s' coefficient by coefficient."""
    S, C = np.zeros(len(s)), np.zeros(len(s))
    S[0], C[0] = np.sin(s[0]), np.cos(s[0])
    for k in range(1, len(s)):
        j = np.arange(1, k + 1)
        S[k] = np.sum(j * s[j] * C[k - j]) / k
        C[k] = -np.sum(j * s[j] * S[k - j]) / k
    return S


def _solve_cubic(r: np.ndarray) -> np.ndarray:
    """The series x with x + CUBIC x^3 = r: Newton on the constant term, then each
    coefficient from the one linear equation it enters."""
    x = np.zeros(len(r))
    for _ in range(60):
        x[0] -= (x[0] + CUBIC * x[0] ** 3 - r[0]) / (1 + 3 * CUBIC * x[0] ** 2)
    for k in range(1, len(r)):
        x[k] = 0.0
        rest = _times(_times(x, x), x)[k]  # without the 3 x_0^2 x_k term
        x[k] = (r[k] - CUBIC * rest) / (1 + 3 * CUBIC * x[0] ** 2)
    return x


def on_reference(order: int) -> list[float]:
    """x(0) on the reference path: x_1 = y_d and, step by step, the x_(i+1) with
    f_i(x_1..x_(i+1)) = x_i' along it (t = 0; the flat inverse of the chain)."""
    terms = order + 1
    x = AMPLITUDE * np.array(
        [OMEGA**k * (0, 1, 0, -1)[k % 4] / math.factorial(k) for k in range(terms)]
    )
    path, s1 = [x], _sin(x)
    for _ in range(order - 1):
        dx = np.append(path[-1][1:] * np.arange(1, terms), 0.0)
        path.append(_solve_cubic(dx - SWAY * _times(path[-1], s1)))
    return [float(f"{p[0]:.15g}") for p in path]


def synthetic_spec(order: int) -> dict:
    states = [f"x{i}" for i in range(1, order + 1)]
    dyn = {}
    for i in range(1, order):
        dyn[f"x{i}"] = f"x{i + 1} + {CUBIC:g}*x{i + 1}^3 + {SWAY:g}*x{i}*sin(x1)"
    dyn[f"x{order}"] = f"{LAST:g}*x1*x{order} + u"
    return {
        "name": f"chain{order}",
        "states": states,
        "input": "u",
        "dynamics": dyn,
        "reference": f"{AMPLITUDE:g}*sin({OMEGA:g}*t)",
        "initial_state": on_reference(order),
        "box": {s: [-2, 2] for s in states},
        "controller": {"kb": "auto", "nn": {"nodes": 3}, "transition": 0},
        "simulation": {"t_final": T_FINAL},
    }


HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "{name}.h"
int main(void) {{
    {name}_state st; {name}_real x[{nx}] = {{{x0}}}; {name}_real u = 0; double acc = 0;
    long k, ok = 0, reps = {reps}; struct timespec a, b;
    {name}_init(&st);
    clock_gettime(CLOCK_MONOTONIC, &a);
    for (k = 0; k < reps; ++k) {{
        x[0] = 1e-9 * (double)(k % 10);   /* near x(0): every step can succeed */
        ok += {name}_step(&st, 0.0, x, &u) == {NAME}_OK;
        acc += u;
    }}
    clock_gettime(CLOCK_MONOTONIC, &b);
    printf("%.3f %ld %ld %g\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / reps,
           ok, reps, acc);
    return 0;
}}
"""


def fxtgen_build(spec: Path, out: Path) -> tuple[float, float, float]:
    """(wall s, CPU s of the process and its children, 1-minute load average before it) of
    `fxtgen build SPEC -o OUT --no-footprint`, as a user runs it (check, kb: auto, derive,
    render, compile; not the Cortex-M4F size, benchmarks/footprint.py)."""
    load = os.getloadavg()[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "fxtgen.cli", "--quiet", "build", str(spec), "-o", str(out)]
        + ["--no-footprint"],
        check=True,
        capture_output=True,
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), load


def closed_loop(law, directory: Path) -> dict:
    """The built library (``directory``) driving the plant over t_final: how far it got, why it
    stopped, the late error max |y - y_d| over the last half of the run."""
    from fxtgen.codegen.loader import load
    from fxtgen.sim.closed_loop import simulate

    traj = simulate(law, controller=load(directory).Controller())
    late = traj.t >= 0.5 * law.chain.t_final
    err = np.abs(traj.x[late, 0] - traj.yd[late])
    return {
        "loop_t": float(traj.t[-1]),
        "loop_message": traj.message,
        "late_error": float(err.max()) if err.size and traj.message is None else None,
        "peak_u": float(np.max(np.abs(traj.u))),
    }


def measure(order: int, reps: int, engine: str = "fxtgen", compile_limit: float = 120.0) -> dict:
    """One (N, derivation) in this process; the C part is skipped past ``compile_limit``."""
    chain = analyze(spec_from_dict(synthetic_spec(order))).chain
    t0 = time.perf_counter()
    if engine == "naive":
        from naive import derive_naive

        law = derive_naive(chain)
    else:
        law = derive(chain)
    t_derive = time.perf_counter() - t0
    t0 = time.perf_counter()
    gen = Codegen(law, "double", f"synthetic order {order}")
    files = gen.render()
    t_render = time.perf_counter() - t0
    instructions = sum(f.n_instructions() for f in gen.kernels())
    row = {
        "N": order,
        "engine": engine,
        "derive_s": t_derive,
        "render_s": t_render,
        "instructions": instructions,
        "c_lines": files[f"{chain.name}.c"].count("\n"),
        "implicit": len(chain.implicit_steps),
        "compile_s": None,
        "ns_per_step": None,
        "build_s": None,
        "build_cpu_s": None,
        "load": None,
        "steps_ok": None,
        "steps": None,
        "loop_t": None,
        "loop_message": None,
        "late_error": None,
        "peak_u": None,
    }
    name = chain.name
    with tempfile.TemporaryDirectory() as tmp:
        if engine == "naive":  # no `fxtgen build` for it: derive + render + gcc -O2 -c
            d = write_atomically(files, Path(tmp) / name, False, name)
            t0 = time.perf_counter()
            try:
                subprocess.run(
                    ["gcc", "-std=c99", "-O2", "-c", str(d / f"{name}.c"), "-o", str(d / "c.o")],
                    check=True,
                    timeout=compile_limit,
                )
            except subprocess.TimeoutExpired:
                row["compile_s"] = f"> {compile_limit:.0f}"
                return row
            row["compile_s"] = time.perf_counter() - t0
            row["build_s"] = t_derive + t_render + row["compile_s"]
            link = [str(d / "c.o")]
        else:
            spec = Path(tmp) / f"{name}.yaml"
            spec.write_text(yaml.safe_dump(synthetic_spec(order)))
            row["build_s"], row["build_cpu_s"], row["load"] = fxtgen_build(spec, Path(tmp) / "out")
            d = Path(tmp) / "out" / name
            link = [f"-L{d}", f"-Wl,-rpath,{d}", f"-l{name}"]
            row.update(closed_loop(law, d))
        (d / "bench.c").write_text(
            HARNESS.format(
                name=name,
                NAME=name.upper(),
                nx=order,
                x0=", ".join(map(repr, on_reference(order))),
                reps=reps,
            )
        )
        subprocess.run(
            ["gcc", "-O2", "-o", str(d / "bench"), str(d / "bench.c"), *link, "-I", str(d), "-lm"],
            check=True,
        )
        runs = [
            subprocess.run(
                [str(d / "bench")], capture_output=True, text=True, check=True
            ).stdout.split()
            for _ in range(3)
        ]
    row["ns_per_step"] = statistics.median(float(r[0]) for r in runs)
    row["steps_ok"], row["steps"] = int(runs[0][1]), int(runs[0][2])
    return row


def measure_child(order: int, reps: int, engine: str, limit: float) -> dict | None:
    """``measure`` in a child process (fresh memory, killed after ``limit`` s: None)."""
    cmd = [
        sys.executable,
        __file__,
        "--one",
        str(order),
        "--engine",
        engine,
        "--reps",
        str(reps),
        "--limit",
        str(limit),
    ]
    try:
        out = subprocess.run(
            cmd, capture_output=True, text=True, check=True, timeout=limit + 30
        ).stdout
    except subprocess.TimeoutExpired:
        return None
    return json.loads(out.strip().splitlines()[-1])


def fits(rows: list[dict]) -> dict:
    """Least squares in log space: power law log y = a + b log N, exponential log y = a + c N."""
    n = np.array([r["N"] for r in rows], float)
    y = np.log(np.array([r["instructions"] for r in rows], float))
    out = {}
    for kind, xvar in (("power", np.log(n)), ("exp", n)):
        coef = np.polyfit(xvar, y, 1)
        resid = y - np.polyval(coef, xvar)
        ss = float(np.sum((y - y.mean()) ** 2)) or 1.0
        out[kind] = {
            "slope": float(coef[0]),
            "intercept": float(coef[1]),
            "rms": float(np.sqrt(np.mean(resid**2))),
            "r2": 1.0 - float(np.sum(resid**2)) / ss,
        }
    out["best"] = "power" if out["power"]["rms"] < out["exp"]["rms"] else "exp"
    return out


def fit_text(label: str, f: dict) -> str:
    p, e = f["power"], f["exp"]
    best = "power law" if f["best"] == "power" else "exponential"
    return (
        f"{label}: power law instructions ~ N^{p['slope']:.2f} (rms log residual "
        f"{p['rms']:.3f}, R^2 {p['r2']:.4f}); exponential ~ {np.exp(e['slope']):.2f}^N "
        f"(rms {e['rms']:.3f}, R^2 {e['r2']:.4f}): the {best} fits better."
    )


def plot(ours: list[dict], naive: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for rows, label, mk in (
        (ours, "fxtgen (Taylor jets + cut + CSE)", "o"),
        (naive, "naive (nested jtimes, no CSE)", "s"),
    ):
        if not rows:
            continue
        n = np.array([r["N"] for r in rows], float)
        ins = np.array([r["instructions"] for r in rows], float)
        ax1.semilogy(n, ins, mk, label=label)
        f = fits(rows)
        nn = np.linspace(n.min(), n.max(), 100)
        ax1.semilogy(
            nn,
            np.exp(f["power"]["intercept"]) * nn ** f["power"]["slope"],
            "--",
            lw=0.8,
            label=f"  power fit N^{f['power']['slope']:.2f}",
        )
        ax1.semilogy(
            nn,
            np.exp(f["exp"]["intercept"] + f["exp"]["slope"] * nn),
            ":",
            lw=0.8,
            label=f"  exp fit {np.exp(f['exp']['slope']):.2f}^N",
        )
        built = [r for r in rows if isinstance(r["build_s"], float)]
        ax2.semilogy(
            [r["N"] for r in rows],
            [r["derive_s"] for r in rows],
            mk + "-",
            label=f"{label.split()[0]} derive",
        )
        ax2.semilogy(
            [r["N"] for r in built],
            [r["build_s"] for r in built],
            mk + "--",
            label=f"{label.split()[0]} build",
        )
    ax1.set_xlabel("chain length N")
    ax1.set_ylabel("CasADi instructions (all kernels)")
    ax1.legend(fontsize=7)
    ax1.grid(True, which="both", alpha=0.3)
    ax2.set_xlabel("chain length N")
    ax2.set_ylabel("seconds")
    ax2.legend(fontsize=7)
    ax2.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(v, spec: str) -> str:
    if v is None:
        return "-"
    return format(v, spec) if isinstance(v, float) else str(v)


#: whole `fxtgen build` targets: N -> seconds (wall and CPU judged apart)
BUILD_TARGETS = {8: 8.0, 12: 25.0}


def _ok(r: dict) -> str:
    return "-" if r["steps"] is None else f"{r['steps_ok']}/{r['steps']}"


def _loop(r: dict) -> str:
    """How far the closed loop got: 'held 20 s', or where and why it stopped."""
    if r.get("loop_t") is None:
        return "-"
    if r["loop_message"] is None:
        return f"held {r['loop_t']:g} s"
    return f"stopped: {r['loop_message']}"


def report(ours: list[dict], naive: list[dict], naive_stop: str | None, limit: float) -> list[str]:
    lines = [
        "## 2. Derivation and code size against chain length",
        "",
        "Synthetic pure-feedback chain (benchmarks/scaling.py docstring). fxtgen: "
        "`fxtgen.derive.law.derive` (timed alone), and the whole `fxtgen build SPEC` as a user "
        "runs it (check, kb: auto, derive, render, compile: a subprocess; wall time and CPU time "
        "of the process and its compilers; on a loaded host the CPU time is the steadier "
        "number). naive: the same law with alpha_{i-1}' by nested forward-mode products "
        "(`ca.jtimes` along the nominal flow), no graph cut, no CSE (benchmarks/naive.py), "
        "built as derive + render + gcc -O2 -c. ns/step: tight C loop (the library as built) "
        "at t = 0 with x = x(0) + (1e-9 (k mod 10), 0, ..): steps ok counts the steps that "
        "returned OK (all timed steps are successful steps when it is complete). closed loop: the "
        "built library (`fxtgen build`'s lib<name>.so through its binding) driving the plant "
        "from x(0) on the reference path along y_d = 0.5 sin(t / 2), h = 1 ms; late: over the "
        "second half of the run. "
        "load: the 1-minute load average of the host's 2 cores just before that build.",
        "",
    ]
    naive_by = {r["N"]: r for r in naive}
    rows = []
    for r in ours:
        nv = naive_by.get(r["N"])
        rows.append(
            [
                r["N"],
                r["implicit"],
                _fmt(r["derive_s"], ".3f"),
                _fmt(r["build_s"], ".2f"),
                _fmt(r["build_cpu_s"], ".2f"),
                _fmt(r.get("load"), ".1f"),
                r["instructions"],
                r["c_lines"],
                _fmt(r["ns_per_step"], ".0f"),
                _ok(r),
                _loop(r),
                _fmt(r.get("late_error"), ".2g"),
                _fmt(r.get("peak_u"), ".3g"),
                _fmt(nv["derive_s"], ".3f") if nv else "-",
                _fmt(nv["build_s"], ".2f") if nv else "-",
                nv["instructions"] if nv else "-",
                _fmt(nv["ns_per_step"], ".0f") if nv else "-",
                f"{nv['instructions'] / r['instructions']:.1f}x" if nv else "-",
            ]
        )
    lines += table(
        [
            "N",
            "Newton steps",
            "derive (s)",
            "fxtgen build wall (s)",
            "fxtgen build CPU (s)",
            "load (1 min, 2 cores)",
            "instructions",
            "C lines",
            "ns/step",
            "steps ok",
            f"closed loop (t_final {T_FINAL:g} s)",
            "late max abs(y - y_d)",
            "peak abs(u)",
            "naive derive (s)",
            "naive build (s)",
            "naive instructions",
            "naive ns/step",
            "naive / fxtgen instr.",
        ],
        rows,
    )
    lines.append("")
    if naive_stop:
        lines += [naive_stop, ""]
    lines.append(fit_text("fxtgen", fits(ours)))
    if len(naive) >= 3:
        lines += ["", fit_text("naive", fits(naive))]
    lines += ["", *target_lines(ours)]
    return lines + [""]


def target_lines(ours: list[dict]) -> list[str]:
    by = {r["N"]: r for r in ours}
    out = []
    for n, target in BUILD_TARGETS.items():
        if n in by and isinstance(by[n]["build_s"], float):
            r = by[n]
            out.append(
                f"- whole `fxtgen build` of the N = {n} chain under {target:.0f} s: "
                f"{r['build_s']:.1f} s wall, {r['build_cpu_s']:.1f} s CPU (load average "
                f"{_fmt(r.get('load'), '.1f')} on 2 cores) -> "
                f"{'met' if r['build_s'] < target else 'MISSED'} (wall), "
                f"{'met' if r['build_cpu_s'] < target else 'MISSED'} (CPU)"
            )
    held = [r for r in ours if r.get("loop_t") is not None]
    if held:
        lost = [r["N"] for r in held if r["loop_message"] is not None]
        out.append(
            f"- every synthetic chain holds its closed loop over {T_FINAL:g} s "
            f"(N = {held[0]['N']}..{held[-1]['N']}): "
            + (f"lost at N = {', '.join(map(str, lost))} -> MISSED" if lost else "-> met")
            + f"; worst late error {max(r['late_error'] or 0 for r in held):.2g}"
        )
    f = fits(ours)["power"]["slope"] if len(ours) >= 3 else None
    if f is not None:
        out.append(
            f"- instructions growing no faster than N^3.1: N^{f:.2f} -> "
            f"{'met' if f <= 3.15 else 'MISSED'}"
        )
    return out


def main(argv=None) -> list[str]:
    ap = argparse.ArgumentParser()
    ap.add_argument("--min-order", type=int, default=2)
    ap.add_argument("--max-order", type=int, default=12)
    ap.add_argument("--naive-max", type=int, default=None, help="default: --max-order")
    ap.add_argument("--reps", type=int, default=20000)
    ap.add_argument("--limit", type=float, default=120.0, help="seconds per (N, derivation)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--plot", default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--engine", default="fxtgen", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one is not None:
        print(json.dumps(measure(args.one, args.reps, args.engine, args.limit)))
        return []
    print(machine_line(), flush=True)
    ours, naive, stop = [], [], None
    naive_max = args.max_order if args.naive_max is None else args.naive_max
    for order in range(args.min_order, args.max_order + 1):
        for engine, rows in (("fxtgen", ours), ("naive", naive)):
            if engine == "naive" and (stop or order > naive_max):
                continue
            t0 = time.perf_counter()
            r = measure_child(order, args.reps, engine, args.limit)
            wall = time.perf_counter() - t0
            if r is None:
                if engine == "naive":
                    stop = (
                        f"Naive sweep stopped at N = {order}: over the {args.limit:.0f} s "
                        f"limit for one N (killed after {wall:.0f} s)."
                    )
                    print(stop, flush=True)
                    continue
                note = (
                    f"fxtgen N = {order}: over the {args.limit:.0f} s limit (killed after "
                    f"{wall:.0f} s; gcc -O2 on the generated C dominates)."
                )
                print(note, flush=True)
                stop = stop or None
                continue
            rows.append(r)
            print(
                f"{engine:6s} N={r['N']:2d} derive {r['derive_s']:7.3f} s  instr "
                f"{r['instructions']:9d}  C lines {r['c_lines']:8d}  build "
                f"{_fmt(r['build_s'], '.2f')} s  {_fmt(r['ns_per_step'], '.0f')} ns/step "
                f"ok {_ok(r)}  loop {_loop(r)}",
                flush=True,
            )
            if (
                engine == "naive"
                and not stop
                and (wall > args.limit or not isinstance(r["compile_s"], float))
            ):
                stop = (
                    f"Naive sweep stopped after N = {order}: {wall:.0f} s for that N "
                    f"(derive {r['derive_s']:.0f} s, gcc {_fmt(r['compile_s'], '.0f')} s) "
                    f"against the {args.limit:.0f} s limit per N."
                )
                print(stop, flush=True)
    if naive and not stop and naive[-1]["N"] < args.max_order:
        stop = f"Naive sweep capped at N = {naive[-1]['N']} (--naive-max)."
    lines = report(ours, naive, stop, args.limit)
    print("\n".join(lines))
    if args.plot:
        plot(ours, naive, args.plot)
    if args.json:
        Path(args.json).write_text(
            json.dumps({"fxtgen": ours, "naive": naive, "stop": stop}, indent=1)
        )
    write_report(args.out, lines, "# Derivation cost against chain length")
    return lines


if __name__ == "__main__":
    main()
