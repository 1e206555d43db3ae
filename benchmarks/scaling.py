"""Derivation cost against chain length N (docs/control-law.md section 3).

A synthetic pure-feedback chain of order N with non-affine middle steps (Newton + implicit
function theorem) and the full law (exact coupling, patched powers, tanh NN terms, ramp):

    x_i' = x_{i+1} + x_{i+1}^3 / 5 + 0.1 x_i sin(x_1)     (i < N)
    x_N' = x_1 x_N + u

For each N: derivation time (analysis excluded), CasADi instructions of all kernels, generated
C lines, gcc -O2 compile time and ns per controller step in a tight C loop.

    python benchmarks/scaling.py [--max-order 12] [--out benchmarks/scaling.md]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fxtgen.analysis import analyze
from fxtgen.codegen import Codegen, write_atomically
from fxtgen.law import derive
from fxtgen.spec import spec_from_dict


def synthetic_spec(order: int) -> dict:
    states = [f"x{i}" for i in range(1, order + 1)]
    dyn = {}
    for i in range(1, order):
        dyn[f"x{i}"] = f"x{i + 1} + x{i + 1}^3/5 + 0.1*x{i}*sin(x1)"
    dyn[f"x{order}"] = f"x1*x{order} + u"
    return {
        "name": f"chain{order}", "states": states, "input": "u", "dynamics": dyn,
        "reference": "0.5*sin(t)", "initial_state": [0.0] * order,
        "box": {s: [-2, 2] for s in states},
        "controller": {"kb": "auto", "nn": {"nodes": 3}},
    }


HARNESS = r"""
#include <stdio.h>
#include <time.h>
#include "{name}.h"
int main(void) {{
    {name}_state st; {name}_real x[{nx}] = {{0}}; {name}_real u = 0; double acc = 0;
    long k, reps = {reps}; struct timespec a, b;
    {name}_init(&st);
    clock_gettime(CLOCK_MONOTONIC, &a);
    for (k = 0; k < reps; ++k) {{
        x[0] = 0.001 * (double)(k % 100);
        {name}_step(&st, 0.001 * (double)k, x, &u);
        acc += u;
    }}
    clock_gettime(CLOCK_MONOTONIC, &b);
    printf("%.3f %g\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / reps, acc);
    return 0;
}}
"""


def measure(order: int, reps: int) -> dict:
    chain = analyze(spec_from_dict(synthetic_spec(order))).chain
    t0 = time.perf_counter()
    law = derive(chain)
    t_derive = time.perf_counter() - t0
    gen = Codegen(law, "double", f"synthetic order {order}")
    files = gen.render()
    instructions = sum(f.n_instructions() for f in gen.kernels())
    with tempfile.TemporaryDirectory() as tmp:
        d = write_atomically(files, Path(tmp) / chain.name, False, chain.name)
        (d / "bench.c").write_text(HARNESS.format(name=chain.name, nx=order, reps=reps))
        t0 = time.perf_counter()
        subprocess.run(["gcc", "-std=c99", "-O2", "-c", str(d / f"{chain.name}.c"), "-o",
                        str(d / "c.o")], check=True)
        t_compile = time.perf_counter() - t0
        subprocess.run(["gcc", "-O2", "-o", str(d / "bench"), str(d / "bench.c"), str(d / "c.o"),
                        "-I", str(d), "-lm"], check=True)
        runs = [float(subprocess.run([str(d / "bench")], capture_output=True, text=True,
                                     check=True).stdout.split()[0]) for _ in range(3)]
    return {"N": order, "derive_s": t_derive, "instructions": instructions,
            "c_lines": files[f"{chain.name}.c"].count("\n"), "compile_s": t_compile,
            "ns_per_step": statistics.median(runs), "implicit": len(chain.implicit_steps)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--min-order", type=int, default=2)
    ap.add_argument("--max-order", type=int, default=12)
    ap.add_argument("--reps", type=int, default=20000)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    rows = []
    for order in range(args.min_order, args.max_order + 1):
        rows.append(measure(order, args.reps))
        r = rows[-1]
        print(f"N={r['N']:2d} derive {r['derive_s']:7.3f} s  instr {r['instructions']:8d}  "
              f"C lines {r['c_lines']:7d}  compile {r['compile_s']:6.2f} s  "
              f"{r['ns_per_step']:10.0f} ns/step", flush=True)
    ns = np.array([r["N"] for r in rows], float)
    ins = np.array([r["instructions"] for r in rows], float)
    slope, _ = np.polyfit(np.log(ns), np.log(ins), 1)
    ratio = (ins[1:] / ins[:-1]).tolist()
    lines = [
        "# Derivation cost against chain length", "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, {platform.processor() or ''} "
        f"Python {sys.version.split()[0]}. Produced by `python benchmarks/scaling.py`.", "",
        "| N | Newton steps | derive (s) | instructions | C lines | gcc -O2 (s) | ns/step |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [f"| {r['N']} | {r['implicit']} | {r['derive_s']:.3f} | {r['instructions']} | "
              f"{r['c_lines']} | {r['compile_s']:.2f} | {r['ns_per_step']:.0f} |" for r in rows]
    lines += ["", f"Fitted growth: instructions ~ N^{slope:.2f} (log-log least squares); "
              f"ratio per order {ratio[0]:.2f} at N = {rows[1]['N']} falling to {ratio[-1]:.2f} "
              f"at N = {rows[-1]['N']} (exponential growth would keep it constant).", ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
