"""Cost per sample of the numpy reference: one sample at a time against a batch.

For each example: the reference controller drives the true plant (verify's RK4) for ``--samples``
samples, one ``Reference.evaluate`` per sample (CPU timed); then ``Reference.evaluate_batch``
evaluates the same recorded (t, x, theta, warm starts, smooth start) at once (CPU timed) and
every Evaluation is checked equal, bit for bit, to the one-at-a-time one. This is what
`fxtgen verify` pays for its pointwise points and its replayed closed loops.

    python benchmarks/reference_batch.py [--samples 500] [--examples a.yaml ...] [--out F]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import EXAMPLES, machine_line, write_report  # noqa: E402

from fxtgen.pipeline import prepare  # noqa: E402
from fxtgen.reference import Reference  # noqa: E402
from fxtgen.sim.closed_loop import buffered, plant_rk4  # noqa: E402

DEFAULT = ["paper_example_a", "robot_link", "nonaffine_benchmark", "flexible_joint", "three_mass"]


def measure(example: str, samples: int) -> dict:
    ch = prepare(str(EXAMPLES / f"{example}.yaml")).law.chain
    ref = Reference(ch)
    rk4 = buffered(plant_rk4(ch, ch.sample_time))
    x = np.array(ch.initial_state, float)
    X0 = np.append(x, ch.u0) if ch.extended else x
    start = ref.start_at(0.0, X0)
    theta, warm = np.zeros(ch.N), np.array(ch.newton_start, float)
    rows: list[tuple] = []
    one = []
    cpu = time.process_time()
    for k in range(samples):
        t = k * ch.sample_time
        X = np.append(x, ch.u0) if ch.extended else x
        rows.append((t, X.copy(), theta.copy(), warm.copy()))
        ev = ref.evaluate(t, X, theta, warm=warm, start=start)
        one.append(ev)
        if ev.status != 0:
            break
        theta = theta + ch.sample_time * ev.theta_dot
        warm = ev.a
        x = rk4(t, x, ev.control if not ch.extended else ch.u0)
    scalar = time.process_time() - cpu
    t, X, th, w = (np.array(v) for v in zip(*rows, strict=True))
    starts = None if start is None else np.tile(start, (len(rows), 1))
    cpu = time.process_time()
    batch = ref.evaluate_batch(t, X, th, warm=w, start=starts)
    batched = time.process_time() - cpu
    for a, b in zip(one, batch, strict=True):
        for key, value in vars(a).items():
            other = getattr(b, key)
            if key == "alpha_derivs":
                assert all(
                    np.array_equal(p, q, equal_nan=True) for p, q in zip(value, other, strict=True)
                )
            else:
                assert np.array_equal(np.asarray(value), np.asarray(other), equal_nan=True), key
    n = len(rows)
    return {"example": example, "N": ch.N, "samples": n, "one": scalar / n, "batch": batched / n}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--examples", nargs="*", default=DEFAULT)
    ap.add_argument("--out", help="write the markdown section here")
    args = ap.parse_args(argv)
    results = [measure(Path(e).stem, args.samples) for e in args.examples]
    lines = [
        "| example | N | samples | one at a time (ms/sample) | batch (ms/sample) | ratio |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r['example']} | {r['N']} | {r['samples']} | {1e3 * r['one']:.3f} | "
            f"{1e3 * r['batch']:.3f} | {r['one'] / r['batch']:.1f} |"
        )
    print(machine_line())
    print("\n".join(lines))
    write_report(args.out, lines, "Numpy reference: one sample at a time and in a batch")
    return results


if __name__ == "__main__":
    main()
