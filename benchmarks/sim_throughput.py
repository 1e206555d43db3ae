"""Closed-loop simulation throughput: simulated seconds per wall-clock second.

``fxtgen.sim.closed_loop.simulate`` (sampled mode: controller step + RK4 of the true plant per
sample,
h = the spec's sample time) on the paper example with three controllers driving the same plant:
the generated C through its ctypes binding, the numpy reference (ReferenceController) and the
CasADi kernels (LawController). Median of the repetitions; ratios against the binding.

    python benchmarks/sim_throughput.py [--t-final 2] [--reps 3] [--spec examples/...yaml]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import EXAMPLES, machine_line, median, table, write_report  # noqa: E402

from fxtgen.codegen.loader import build_temporary  # noqa: E402
from fxtgen.pipeline import prepare  # noqa: E402
from fxtgen.reference import ReferenceController
from fxtgen.sim.closed_loop import LawController, simulate  # noqa: E402


class _Reference(ReferenceController):
    """ReferenceController with the z/zeta attributes simulate() records."""

    @property
    def z(self):
        return self.last_evaluation.z

    @property
    def zeta(self):
        return self.last_evaluation.zeta


def main(argv=None) -> list[str]:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default=str(EXAMPLES / "paper_example_a.yaml"))
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    print(machine_line(), flush=True)
    _, _, law = prepare(args.spec)
    with tempfile.TemporaryDirectory():
        binding = build_temporary(law, "double", Path(args.spec).name)
    engines = {
        "C binding": binding.Controller(),
        "numpy reference": _Reference(law.chain),
        "CasADi LawController": LawController(law),
    }
    wall: dict[str, list[float]] = {e: [] for e in engines}
    final = {}
    for _ in range(args.reps):
        for e, ctrl in engines.items():
            t0 = time.perf_counter()
            traj = simulate(law, t_final=args.t_final, controller=ctrl)
            wall[e].append(time.perf_counter() - t0)
            final[e] = (traj.message, float(traj.t[-1]), float(traj.u[-1]))
    base = args.t_final / median(wall["C binding"])
    rows = []
    for e in engines:
        rate = args.t_final / median(wall[e])
        rows.append(
            [
                e,
                f"{median(wall[e]):.3f}",
                f"{rate:.3g}",
                f"{base / rate:.1f}x",
                f"{final[e][2]:.6g}",
                final[e][0] or "completed",
            ]
        )
    lines = [
        "## 3. Closed-loop simulation throughput",
        "",
        f"`fxtgen.sim.closed_loop.simulate` of {law.chain.name} (sampled, h = "
        f"{law.chain.sample_time:g} s, RK4 true plant via CasADi), {args.t_final:g} "
        f"simulated seconds, median of {args.reps}.",
        "",
    ]
    lines += table(
        [
            "controller",
            "wall (s)",
            "simulated s / wall s",
            "slower than binding",
            "u at t_final",
            "run",
        ],
        rows,
    )
    lines.append("")
    print("\n".join(lines))
    write_report(args.out, lines)
    return lines


if __name__ == "__main__":
    main()
