"""`make bench`: every benchmark in one run, written to benchmarks/run.md (a fresh file each
run; benchmarks/results.md is the curated log whose sections quote such runs and say what
changed between them, so a run never overwrites its notes).

    python benchmarks/run_all.py [--quick] [--out benchmarks/run.md]

--quick: tiny sizes (the smoke test of tests/release/test_benchmarks.py), not for the
committed results.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import campaign_bench  # noqa: E402
import footprint  # noqa: E402
import instruction_mix  # noqa: E402
import param_cost  # noqa: E402
import scaling  # noqa: E402
import sim_throughput  # noqa: E402
import step_cost  # noqa: E402
from common import machine, machine_line  # noqa: E402

HERE = Path(__file__).resolve().parent


#: speed-up over CasADi's C of the same kernels, per example
PEER_TARGETS = {"paper_example_a": 1.4, "robot_link": 1.1, "nonaffine_benchmark": 1.4}
#: instructions per step at most (gcc -O2, double): 1.4x fewer than the strong peer measured
#: when the target was set (CasADi's C of fxtgen's own kernels)
STRONG_TARGETS = {
    "paper_example_a": 4636,
    "robot_link": 1566,
    "nonaffine_benchmark": 4295,
    "three_mass": 14450,
}


def strong_peer_lines(step: list[dict]) -> list[str]:
    """The targets against the strong peer: instructions per step (double), and float ahead
    of the tgmath peer."""
    lines = []
    for r in step:
        want = STRONG_TARGETS.get(r["name"])
        if want is None:
            continue
        d, f = r["peer"]["double"], r["peer"]["float"]
        lines.append(
            f"- {r['name']} <= {want} instructions per step (1.4x the strong peer): "
            f"{d['ir']:.0f}, {d['ir_strong'] / d['ir']:.2f}x the strong peer's "
            f"{d['ir_strong']:.0f} (time {d['ns_strong'] / d['ns_strong_fx']:.2f}x) -> "
            f"{verdict(d['ir'] <= want)}; float ahead of the tgmath peer: "
            f"{f['ir_strong'] / f['ir']:.2f}x -> {verdict(f['ir'] < f['ir_strong'])}"
        )
    return lines


def verdict(ok: bool) -> str:
    return "met" if ok else "MISSED"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(HERE / "run.md"))
    ap.add_argument("--plot", default=str(HERE / "run-scaling.png"))
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        sj, cj = Path(tmp) / "step.json", Path(tmp) / "scaling.json"
        if args.quick:
            step_args = [
                "--examples",
                "robot_link.yaml",
                "--rows",
                "60",
                "--reps",
                "1",
                "--passes",
                "1",
                "--throughput-n",
                "200000",
            ]
            scale_args = ["--max-order", "3", "--reps", "200", "--limit", "60"]
            sim_args = ["--t-final", "0.05", "--reps", "1"]
        else:
            step_args, scale_args, sim_args = [], [], ["--t-final", "5", "--reps", "3"]
        s1 = step_cost.main(step_args + ["--json", str(sj)])
        s1b = instruction_mix.main(["--examples", "robot_link.yaml"] if args.quick else [])
        s2 = scaling.main(scale_args + ["--json", str(cj), "--plot", args.plot])
        s3 = sim_throughput.main(sim_args)
        s4 = campaign_bench.main(["--quick"] if args.quick else [])
        s5 = footprint.main(["--examples", "robot_link.yaml"] if args.quick else [])
        s6 = param_cost.main(
            ["--examples", "robot_link.yaml", "--rows", "60"] if args.quick else []
        )
        step = json.loads(sj.read_text())["results"]
        scal = json.loads(cj.read_text())

    m = machine()
    quick = " --quick" if args.quick else ""
    head = [
        "# fxtgen benchmarks",
        "",
        f"Produced by `make bench` (`python benchmarks/run_all.py{quick}`) in "
        f"{time.perf_counter() - t_start:.0f} s on:",
        "",
        f"- CPU: {m['cpu']} ({m['arch']}), {m['cores']} cores, Linux {m['kernel']}",
        f"- Python {m['python']}, {m['gcc']}, CasADi {m['casadi']}, numpy {m['numpy']}",
        "",
        "All timings are medians of repetitions in one run; ratios are against the "
        "generated C unless stated. This host is shared and loaded (other jobs on its "
        "cores during the run): wall times and time ratios carry that noise; callgrind "
        "instruction counts do not (they are the same on an idle host).",
        "",
        "## Targets",
        "",
    ]
    pa = next((r for r in step if r["name"] == "paper_example_a"), step[0])
    targets = [
        f"- C step of {pa['name']} < 1 us: {pa['c_ns']:.0f} ns -> {verdict(pa['c_ns'] < 1000)}",
        f"- >= 50x faster than CasADi from Python: {pa['casadi_ns'] / pa['c_ns']:.0f}x -> "
        f"{verdict(pa['casadi_ns'] / pa['c_ns'] >= 50)}",
        f"- within 3x of the arithmetic limit (throughput bound {pa['limit_ind_ns']:.0f} ns): "
        f"{pa['c_ns'] / pa['limit_ind_ns']:.2f}x -> "
        f"{verdict(pa['c_ns'] / pa['limit_ind_ns'] <= 3)}",
    ]
    # against CasADi's C of the baseline kernels (time ratio, double; instructions too)
    for r in step:
        want = PEER_TARGETS.get(r["name"])
        if want is None:
            continue
        p = r["peer"]["double"]
        ratio, iratio = p["ns_cg"] / p["ns"], p["ir_cg"] / p["ir"]
        targets.append(
            f"- {r['name']} >= {want}x faster than CasADi's C of the baseline kernels: "
            f"{ratio:.2f}x in time (one run, loaded host) -> {verdict(ratio >= want)}; "
            f"{iratio:.2f}x in instructions (callgrind) -> {verdict(iratio >= want)}"
        )
    if pa["name"] == "paper_example_a":
        ir = pa["peer"]["double"]["ir"]
        targets.append(
            f"- paper example <= 6000 instructions per step: {ir:.0f} -> {verdict(ir <= 6000)}"
        )
    targets += strong_peer_lines(step)
    targets += scaling.target_lines(scal["fxtgen"])
    targets += [ln for ln in s5 if ln.startswith("- flash")]
    print("\n".join(targets))
    text = "\n".join(
        head
        + targets
        + [""]
        + s1
        + s1b
        + s2
        + [f"![scaling]({Path(args.plot).name})", ""]
        + s3
        + s4
        + s5
        + s6
    )
    Path(args.out).write_text(text)
    print(f"wrote {args.out}  ({machine_line()})")


if __name__ == "__main__":
    main()
