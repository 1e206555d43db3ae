"""Monte-Carlo campaigns: closed-loop throughput of the C simulator, Dask scaling, overhead.

On the paper example (h = 1 ms), all in one run:

1. throughput: ``Engine.run`` (the whole loop in C) against ``fxtgen.sim.closed_loop.simulate`` with
   the generated C through its binding (the plant by CasADi), simulated seconds per wall
   second and per CPU second of this process (one core);
2. Dask: the same campaign (``--samples`` scenarios of ``--t-final`` s, x1(0), s1 and noise
   drawn) on a LocalCluster of 1 and of 2 worker processes, wall time without the cluster's
   start (reported apart); results identical;
3. scheduler overhead per scenario: (wall x workers - time inside the tasks) / scenarios, and a
   campaign of 1-sample scenarios (t_final = h) where nothing but overhead is left;
4. a ``--big`` scenario campaign of ``--t-final`` s on 2 workers, against the 10 min target.

    python benchmarks/campaign_bench.py [--samples 2000] [--big 10000] [--t-final 20] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import EXAMPLES, machine_line, median, table, write_report  # noqa: E402

from fxtgen.codegen.loader import build_temporary  # noqa: E402
from fxtgen.evaluate import campaign as C  # noqa: E402
from fxtgen.pipeline import prepare  # noqa: E402
from fxtgen.sim.closed_loop import simulate  # noqa: E402
from fxtgen.targets.sim import Engine  # noqa: E402

VARY = ["x1=uniform(0.6, 1.4)", "s1=normal(0.8, 0.05, 0.7, 0.9)", "noise=1e-4"]


def _verdict(ok: bool) -> str:
    return "met" if ok else "MISSED"


def throughput(law, engine, binding, t_final: float, reps: int) -> tuple[list, dict]:
    sc = engine.scenarios(1)
    sc["t_final"] = t_final
    c_wall, c_cpu = [], []
    for _ in range(reps):
        w, c = time.perf_counter(), time.process_time()
        m = engine.run(sc)
        c_wall.append(time.perf_counter() - w)
        c_cpu.append(time.process_time() - c)
    t_bind = min(t_final, 5.0)
    b_wall, b_cpu = [], []
    for _ in range(reps):
        w, c = time.perf_counter(), time.process_time()
        simulate(law, t_final=t_bind, controller=binding.Controller())
        b_wall.append(time.perf_counter() - w)
        b_cpu.append(time.process_time() - c)
    r = {
        "c_wall": t_final / median(c_wall),
        "c_cpu": t_final / median(c_cpu),
        "b_wall": t_bind / median(b_wall),
        "b_cpu": t_bind / median(b_cpu),
        "status": int(m["status"][0]),
    }
    rows = [
        [
            "C simulator (`Engine.run`)",
            f"{t_final:g}",
            f"{r['c_wall']:.0f}",
            f"{r['c_cpu']:.0f}",
            "1.0x",
        ],
        [
            "binding-driven loop (`simulate`)",
            f"{t_bind:g}",
            f"{r['b_wall']:.1f}",
            f"{r['b_cpu']:.1f}",
            f"{r['c_cpu'] / r['b_cpu']:.0f}x slower",
        ],
    ]
    return rows, r


#: the modules this script imports at its top
SCRIPT_IMPORTS = (
    "common",
    "fxtgen.codegen.loader",
    "fxtgen.evaluate.campaign",
    "fxtgen.pipeline",
    "fxtgen.sim.closed_loop",
    "fxtgen.targets.sim",
)


def startup_once(spec_path: str) -> dict:
    """One campaign start-up in this (fresh) process, the simulator cached (what `fxtgen
    campaign` costs before its first scenario, analysis aside; the workers' server started
    before the analysis, as the command does): ``Engine.build`` (render,
    content key, the cache entry verified and loaded), then the 2-worker local cluster's start
    and warm-up (``startup_s`` of a one-scenario campaign)."""
    # as `fxtgen campaign` does, before the analysis, with what this script imports (each
    # forked worker runs it again, as the command's do with fxtgen.cli)
    C.start_worker_server(main_imports=SCRIPT_IMPORTS)
    spec, _, law = prepare(spec_path)
    load = os.getloadavg()[0]
    w, c = time.perf_counter(), time.process_time()
    engine = Engine.build(law, spec, Path(spec_path).name)
    build, cpu = time.perf_counter() - w, time.process_time() - c
    one = C.Campaign.from_spec(spec, samples=1, seed=1, t_final=law.chain.sample_time)
    cluster = C.run(engine, one, workers=2)[1]["startup_s"]
    return {"build": build, "build_cpu": cpu, "cluster": cluster, "load": load}


def startup(spec_path: str, reps: int) -> dict:
    """Medians of :func:`startup_once` over ``reps`` fresh processes (the simulator cached by
    a first one), and the range of the load."""
    runs = []
    for k in range(reps + 1):
        cmd = [sys.executable, __file__, "--startup", spec_path]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
        if k:  # the first one fills the cache
            runs.append(json.loads(out.strip().splitlines()[-1]))
    total = [r["build"] + r["cluster"] for r in runs]
    return {
        "build": median(r["build"] for r in runs),
        "build_cpu": median(r["build_cpu"] for r in runs),
        "cluster": median(r["cluster"] for r in runs),
        "total": median(total),
        "load": (min(r["load"] for r in runs), max(r["load"] for r in runs)),
    }


def startup_lines(s: dict, name: str) -> list[str]:
    return [
        f"- campaign start-up with the simulator cached ({name}, 2 local workers; median of "
        f"fresh processes): simulator build {s['build']:.2f} s ({s['build_cpu']:.2f} s "
        f"CPU: render, content key, cache entry verified and loaded) + cluster start and "
        f"warm-up {s['cluster']:.2f} s = {s['total']:.2f} s at load "
        f"{s['load'][0]:.1f}-{s['load'][1]:.1f} (target <= 3 s -> "
        f"{_verdict(s['total'] <= 3.0)})",
        "",
    ]


def main(argv=None) -> list[str]:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default=str(EXAMPLES / "paper_example_a.yaml"))
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--big", type=int, default=10000)
    ap.add_argument("--t-final", type=float, default=20.0)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--startup", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.startup:
        print(json.dumps(startup_once(args.startup)))
        return []
    if args.quick:
        args.samples, args.big, args.t_final, args.reps = 8, 8, 0.05, 1
    print(machine_line(), flush=True)
    load = os.getloadavg()
    busy = load[0] > 0.5 * (os.cpu_count() or 1)  # other jobs on the cores at the start
    spec, _, law = prepare(args.spec)
    engine = Engine.build(law, spec, Path(args.spec).name)
    binding = build_temporary(law, "double", Path(args.spec).name)
    rows, r = throughput(law, engine, binding, args.t_final, args.reps)
    lines = [
        "## 4. Monte-Carlo campaigns (the closed loop in C, Dask)",
        "",
        f"`benchmarks/campaign_bench.py` on {law.chain.name} (true plant, h = "
        f"{law.chain.sample_time:g} s, RK4 one step per sample). Load average when it "
        f"started: {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min) on "
        f"{os.cpu_count()} cores"
        + (
            ": other jobs were running, so wall-clock rates are lower than on a quiet "
            "machine and the CPU-second rates are the per-core figures."
            if busy
            else " (otherwise idle)."
        )
        + "",
        "",
        f"Closed-loop throughput (one scenario from the spec's x(0), median of {args.reps}):",
        "",
    ]
    lines += table(
        [
            "loop",
            "simulated s",
            "simulated s / wall s",
            "simulated s / CPU s",
            "vs the C simulator",
        ],
        rows,
    )
    target = r["c_cpu"] >= 500
    lines += [
        "",
        f"- target >= 500 simulated s per wall s per core: {r['c_cpu']:.0f} per CPU "
        f"second ({r['c_wall']:.0f} per wall second) -> "
        f"{_verdict(target)}; {r['c_cpu'] / r['b_cpu']:.0f}x the binding-driven loop",
        "",
    ]
    lines += startup_lines(startup(args.spec, args.reps), law.chain.name)
    cfg = C.Campaign.from_spec(spec, samples=args.samples, seed=1, vary=VARY, t_final=args.t_final)
    res = {}
    for w in (1, 2):
        cols, timing = C.run(engine, cfg, workers=w)
        res[w] = (C.results_bytes(cols)[1], timing)
    same = res[1][0] == res[2][0]
    t1, t2 = res[1][1], res[2][1]
    speed = t1["wall_s"] / t2["wall_s"]
    tiny = C.Campaign.from_spec(
        spec, samples=args.samples, seed=1, vary=VARY, t_final=law.chain.sample_time
    )
    _, t_tiny = C.run(engine, tiny, workers=2)
    lines += [
        f"Dask LocalCluster, {args.samples} scenarios of {args.t_final:g} s (x1(0) "
        f"uniform, s1 truncated normal, noise 1e-4), chunks of "
        f"{C._chunks(args.samples, 2, None)[0][1]} (2 workers) / "
        f"{C._chunks(args.samples, 1, None)[0][1]} (1 worker):",
        "",
    ]
    lines += table(
        [
            "workers",
            "campaign wall (s)",
            "cluster start + warm-up (s)",
            "simulated s / wall s",
            "time in tasks (s)",
            "overhead / scenario (ms)",
        ],
        [
            [
                str(w),
                f"{res[w][1]['wall_s']:.1f}",
                f"{res[w][1]['startup_s']:.1f}",
                f"{res[w][1]['simulated_per_wall_s']:.0f}",
                f"{res[w][1]['compute_s']:.1f}",
                f"{res[w][1]['overhead_per_scenario_ms']:.2f}",
            ]
            for w in (1, 2)
        ],
    )
    lines += [
        "",
        f"- 2 workers vs 1: {speed:.2f}x (target >= 1.7x -> {_verdict(speed >= 1.7)}"
        + ("; the cores are shared with other jobs" if busy else "")
        + "); results identical: "
        f"{'yes' if same else 'NO'}",
        f"- scheduler overhead: {t2['overhead_per_scenario_ms']:.2f} ms per scenario "
        f"in the campaign above (2 workers); a campaign of {args.samples} one-sample "
        f"scenarios takes {t_tiny['wall_s']:.2f} s, "
        f"{1e3 * t_tiny['wall_s'] / args.samples:.2f} ms per scenario, all overhead "
        f"(draws, tasks, transfer)",
        "",
    ]
    big = C.Campaign.from_spec(spec, samples=args.big, seed=2, vary=VARY, t_final=args.t_final)
    t0 = time.perf_counter()
    _, tb = C.run(engine, big, workers=2)
    total = time.perf_counter() - t0
    lines += [
        f"- {args.big} scenarios of {args.t_final:g} s on 2 workers: {total:.0f} s "
        f"including the cluster's start ({tb['startup_s']:.0f} s) and the draws; "
        f"{tb['simulated_per_wall_s']:.0f} simulated s per wall s (target under 10 min "
        f"-> {_verdict(total < 600)}); the tasks used {tb['cpu_s']:.0f} CPU s, i.e. "
        f"{tb['cpu_s'] / 2 + tb['startup_s']:.0f} s on two otherwise idle cores",
        "",
    ]
    print("\n".join(lines))
    write_report(args.out, lines)
    return lines


if __name__ == "__main__":
    main()
