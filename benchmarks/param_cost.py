"""Cost of keeping quantities run-time parameters (`tunable:`, docs/spec.md): instructions per
controller step of the generated C with each key tunable, against the build that folds them.

For each example: record the closed loop of the folded build (its binding on the true plant),
then replay those (t, x) samples through the C of every variant (one `tunable:` key at a time,
then all of them) in the tight loop of step_harness.c, counting instructions of ``<name>_step``
per call with valgrind callgrind (gcc -O2, host): the count does not depend on the load. The
parameters stay at their defaults, so every variant computes the same u (checked: the largest
|du| against the folded build over the loop is reported).

    python benchmarks/param_cost.py [--examples a.yaml ...] [--json F]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CFLAGS, EXAMPLES, compile_c, machine_line, table  # noqa: E402
from step_cost import callgrind  # noqa: E402

from fxtgen.codegen.build import Codegen, write_atomically  # noqa: E402
from fxtgen.codegen.loader import load  # noqa: E402
from fxtgen.pipeline import prepare_spec  # noqa: E402
from fxtgen.sim.closed_loop import simulate  # noqa: E402
from fxtgen.spec.load import spec_from_text  # noqa: E402

HERE = Path(__file__).resolve().parent
DEFAULT_EXAMPLES = ["paper_example_a.yaml", "robot_link.yaml"]
#: the variants: one key at a time, then every gain and kb together (and the actuator limit
#: where the spec declares one)
KEYS = ["k", "kp", "kq", "mu", "rho_p", "kb"]
#: samples of the recorded loop replayed (the first 5 s at h = 1 ms)
ROWS = 5000


def _build(text: str, source: str, tmp: Path, tag: str):
    law = prepare_spec(spec_from_text(text, source)).law
    name = law.chain.name
    d = write_atomically(Codegen(law, "double", source).render(), tmp / tag / name, True, name)
    harness = ((HERE / "step_harness.c").read_text().replace("NAME_UPPER", name.upper())).replace(
        "NAME", name
    )
    (d / "bench.c").write_text(harness)
    exe = d / "bench"
    compile_c([d / "bench.c", d / f"{name}.c"], exe, include=d, flags=[*CFLAGS, "-g"])
    return law, d, exe


def measure(spec: Path, tmp: Path, rows: int) -> list[dict]:
    text = spec.read_text()
    folded, d0, exe0 = _build(text, spec.name, tmp, "folded")
    name, ch = folded.chain.name, folded.chain
    binding = load(d0)
    traj = simulate(folded, t_final=min(ch.t_final, rows * ch.sample_time))
    traj_file = tmp / f"{name}.bin"
    np.column_stack([traj.t, traj.x]).astype(np.float64).tofile(traj_file)
    n = len(traj.t)
    base = callgrind(exe0, traj_file, n, name, tmp)["ir_per_step"]
    variants = [[k] for k in KEYS] + [KEYS + (["actuator.max"] if ch.u_max is not None else [])]
    out = [{"tunable": "(none)", "parameters": 0, "ir": base, "delta": 0.0, "maxdu": 0.0}]
    ref = binding.Controller()
    u_ref = [ref.step(t, x) for t, x in zip(traj.t, traj.x, strict=True)]
    for keys in variants:
        tag = "-".join(keys).replace(".", "_")
        law, d, exe = _build(text + f"\ntunable: [{', '.join(keys)}]\n", spec.name, tmp, tag)
        ir = callgrind(exe, traj_file, n, name, tmp)["ir_per_step"]
        c = load(d).Controller()
        du = max(abs(c.step(t, x) - u) for t, x, u in zip(traj.t, traj.x, u_ref, strict=True))
        out.append(
            {
                "tunable": ", ".join(keys),
                "parameters": len(law.chain.tunables),
                "ir": ir,
                "delta": ir - base,
                "maxdu": float(du),
            }
        )
    return out


def main(argv=None) -> list[str]:
    ap = argparse.ArgumentParser()
    ap.add_argument("--examples", nargs="*", default=DEFAULT_EXAMPLES)
    ap.add_argument("--rows", type=int, default=ROWS)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    results = {}
    lines = [
        "## 6. Run-time parameters: instructions per step",
        "",
        "Re-measured by `python benchmarks/param_cost.py`: instructions per call of `<name>_step`"
        f" (callgrind, gcc -O2) over the first {args.rows} samples of the folded build's closed "
        "loop, each `tunable:` variant at its defaults replaying the same (t, x); max |du| "
        "against the folded build over the same samples. " + machine_line(),
        "",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for example in args.examples:
            spec = Path(example) if Path(example).exists() else EXAMPLES / example
            rows = measure(spec, Path(tmp), args.rows)
            results[spec.stem] = rows
            base = rows[0]["ir"]
            lines += [f"{spec.stem}:", ""]
            lines += table(
                ["tunable", "parameters", "instructions / step", "cost", "max abs du"],
                [
                    [
                        r["tunable"],
                        str(r["parameters"]),
                        f"{r['ir']:.0f}",
                        "-"
                        if not r["parameters"]
                        else f"{r['delta']:+.0f} ({100 * r['delta'] / base:+.1f} %)",
                        f"{r['maxdu']:.2g}",
                    ]
                    for r in rows
                ],
            )
            lines.append("")
    lines += [
        "The cost is the block's copy into s and the kernels' arithmetic on the parameters "
        "(1/kb_i, kb_i^2, mu_i R(t), ... at run time instead of folded constants); gcc's "
        "inlining and scheduling move with the code, so a variant can also come out a few % "
        "cheaper. kb's max |du| is rounding: 1/kb_i computed at run time, not folded.",
        "",
    ]
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    print("\n".join(lines))
    return lines


if __name__ == "__main__":
    main()
