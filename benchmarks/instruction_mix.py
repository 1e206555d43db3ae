"""Where the instructions of a step go: fxtgen's C against the strong peer, by kind.

For each example: the recorded closed loop of step_cost (the binding driving the true plant),
replayed by step_cost's pair executable of fxtgen's C and CasADi's C of the same kernels (the
strong peer: same Functions, template, Newton loop, compiler and flags), each side alone under
callgrind with per-instruction counts (``--dump-instr=yes``). The instructions executed in the
executable are classed by their x86 mnemonic (objdump): floating-point arithmetic (with a memory
operand or not), loads, stores, register moves, branches and compares, floating-point logic
(sign masks, zeroing), the rest; libm's are summed per function, with the calls per step.
Everything per step of the whole loop; the harness's own loop (``main``, ``run_fx``,
``run_cg``) left out.

    python benchmarks/instruction_mix.py [--examples a.yaml ...] [--precision double] [--out F]
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import EXAMPLES, machine_line, table, write_report  # noqa: E402
from step_cost import DEFAULT_EXAMPLES, _pair  # noqa: E402

from fxtgen.codegen.build import Codegen, write_atomically  # noqa: E402
from fxtgen.codegen.loader import load  # noqa: E402
from fxtgen.pipeline import prepare  # noqa: E402
from fxtgen.sim.closed_loop import simulate  # noqa: E402

KINDS = [
    "fp arith",
    "fp arith, memory operand",
    "load",
    "store",
    "register move",
    "branch, compare",
    "fp logic",
    "other",
]
HARNESS = {"main", "run_fx", "run_cg"}
_FP_COMPARE = ("ucomisd", "comisd", "ucomiss", "comiss")
_FP_LOGIC = ("pxor", "xorpd", "xorps", "andpd", "andps", "andnpd", "andnps", "orpd", "orps")


def kind(op: str, args: str) -> str:
    """The class of one x86 instruction (AT&T syntax: the destination is the last operand)."""
    mem = "(" in args
    if op.startswith("mov") or op.startswith("unpck"):
        if not mem:
            return "register move"
        return "store" if "(" in args.rsplit(",", 1)[-1] else "load"
    if op in _FP_COMPARE or op.startswith(("j", "cmp", "test", "set", "cmov")):
        return "branch, compare"
    if op in _FP_LOGIC:
        return "fp logic"
    if op.endswith(("sd", "ss")) or op.startswith("cvt"):
        return "fp arith, memory operand" if mem else "fp arith"
    return "other"


def _libm_name(fn: str) -> str:
    """glibc's entry or internal name as the C name: __ieee754_exp_fma -> exp."""
    return re.sub(r"^(__ieee754_|__)|@.*$|_fma$|_finite$", "", fn)


def profile(
    exe: Path, args: list[str], out: Path, step: str
) -> tuple[Counter, Counter, Counter, int, int]:
    """Instructions of ``exe`` by kind (its own code), libm instructions and calls by function,
    the steps replayed and the inclusive instructions of the function ``step`` (all over the
    run)."""
    proc = subprocess.run(
        [
            "valgrind",
            "--tool=callgrind",
            "--dump-instr=yes",
            "--compress-pos=no",
            "--compress-strings=no",
            f"--callgrind-out-file={out}",
            str(exe),
            *args,
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    steps = int(next(ln for ln in proc.stdout.splitlines() if ln.startswith("calls")).split()[1])
    asm: dict[int, tuple[str, str]] = {}
    dump = subprocess.run(
        ["objdump", "-d", "--no-show-raw-insn", str(exe)], capture_output=True, text=True
    ).stdout
    for line in dump.splitlines():
        m = re.match(r"^\s+([0-9a-f]+):\s+(\S+)\s*(.*)$", line)
        if m:
            asm[int(m.group(1), 16)] = (m.group(2), m.group(3))
    own: Counter = Counter()
    libm: Counter = Counter()
    calls: Counter = Counter()
    ob = fn = cfn = ""
    cob: str | None = None  # the called object, when not the caller's own
    after_call = False
    for line in out.read_text().splitlines():
        if line.startswith(("ob=", "fn=", "cob=", "cfn=")):
            key, value = line.split("=", 1)
            if key == "ob":
                ob = value
            elif key == "fn":
                fn = value
            elif key == "cob":
                cob = value
            else:
                cfn = value
            continue
        if line.startswith("calls="):
            after_call = True
            if ob == str(exe) and "libm" in (cob or ob) and fn not in HARNESS:
                calls[_libm_name(cfn)] += int(line.split("=", 1)[1].split()[0])
            cob = None
            continue
        if not line.startswith("0x"):
            continue
        if after_call:  # the inclusive cost of the call just named
            after_call = False
            continue
        parts = line.split()
        cost = int(parts[2]) if len(parts) > 2 else 0
        if ob == str(exe) and fn not in HARNESS:
            op, a = asm.get(int(parts[0], 16), ("?", ""))
            own[kind(op, a)] += cost
        elif "libm" in ob:
            libm[_libm_name(fn)] += cost
    incl = subprocess.run(
        ["callgrind_annotate", "--inclusive=yes", str(out)], capture_output=True, text=True
    ).stdout
    pat = re.compile(rf"^\s*([\d,]+)\s.*[:\s]{step}(\s|$)")
    total = next(
        int(m.group(1).replace(",", "")) for ln in incl.splitlines() if (m := pat.match(ln))
    )
    return own, libm, calls, steps, total


def measure(spec: Path, precision: str, tmp: Path) -> dict:
    _, _, law = prepare(str(spec))
    name = law.chain.name
    gen = Codegen(law, "double", spec.name)
    d = write_atomically(gen.render(), tmp / f"bind-{name}", True, name)
    traj = simulate(law, controller=load(d).Controller())
    traj_file = tmp / f"{name}.bin"
    np.column_stack([traj.t, traj.x]).astype(np.float64).tofile(traj_file)
    exe = _pair(law, law, precision, spec.name, tmp, "mix")
    rows = str(len(traj.t))
    sides = {}
    for side, step in (("fx", f"{name}_step"), ("cg", f"{name}_cg_step")):
        own, libm, calls, steps, total = profile(
            exe, [str(traj_file), rows, "1", "0", side], tmp / f"cg.{name}.{side}", step
        )
        sides[side] = {
            "step": total / steps,
            "own": {k: v / steps for k, v in own.items()},
            "libm": {k: v / steps for k, v in libm.items()},
            "calls": {k: v / steps for k, v in calls.items()},
        }
    return {"name": name, "precision": precision, "sides": sides}


def report(results: list[dict]) -> list[str]:
    lines = [
        "## 1b. Where the instructions go (fxtgen against the strong peer)",
        "",
        "`python benchmarks/instruction_mix.py`: each side of step_cost's pair executable (the "
        "strong peer: CasADi's C of fxtgen's own kernels in the same template) alone under "
        "callgrind over the whole recorded loop, per instruction; the executable's "
        "instructions classed by mnemonic (loads, stores and register moves are `mov*`/`unpck*` "
        "by where the memory operand is; the harness's loop left out), libm's summed; "
        "step (inclusive): callgrind's inclusive count of `<name>_step`, which the classes "
        "add up to (classed: their sum, with `<name>_init` once per run). Instructions per "
        "step.",
        "",
    ]
    head = ["example", "side", "step (inclusive)", "classed", "libm", *KINDS]
    body = []
    for r in results:
        for side, label in (("fx", "fxtgen"), ("cg", "strong peer")):
            s = r["sides"][side]
            own = sum(s["own"].values())
            libm = sum(s["libm"].values())
            body.append(
                [
                    f"{r['name']} ({r['precision']})",
                    label,
                    f"{s['step']:.0f}",
                    f"{own + libm:.0f}",
                    f"{libm:.0f}",
                    *(f"{s['own'].get(k, 0):.0f}" for k in KINDS),
                ]
            )
    lines += table(head, body)
    lines.append("")
    for r in results:
        for side, label in (("fx", "fxtgen"), ("cg", "strong peer")):
            s = r["sides"][side]
            per = ", ".join(
                f"{f} {c:.1f}"
                for f, c in sorted(s["calls"].items(), key=lambda x: -x[1])
                if c >= 0.05
            )
            cost = ", ".join(
                f"{f} {c:.0f}" for f, c in sorted(s["libm"].items(), key=lambda x: -x[1]) if c >= 1
            )
            lines.append(
                f"- {r['name']} {label}: libm calls per step: {per}; libm instructions: {cost}"
            )
    return lines + [""]


def main(argv=None) -> list[str]:
    ap = argparse.ArgumentParser()
    ap.add_argument("--examples", nargs="*", default=DEFAULT_EXAMPLES)
    ap.add_argument("--precision", default="double", choices=("double", "float"))
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    print(machine_line(), flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="fxtgen-mix-"))
    try:
        results = []
        for ex in args.examples:
            p = Path(ex) if Path(ex).exists() else EXAMPLES / ex
            results.append(measure(p, args.precision, tmp))
            print(f"{results[-1]['name']}: done", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    lines = report(results)
    print("\n".join(lines))
    write_report(args.out, lines)
    return lines


if __name__ == "__main__":
    main()
