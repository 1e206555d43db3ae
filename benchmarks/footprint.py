"""Flash and static RAM of each example's controller object on a Cortex-M4F.

`fxtgen pil`'s cross-compile of `<name>.c` alone (arm-none-eabi-gcc, -mcpu=cortex-m4 -mthumb
-mfloat-abi=hard -mfpu=fpv4-sp-d16, -ffunction-sections -fdata-sections, the strict warnings),
float and double, -Os and -O2 (fxtgen.targets.pil.footprint): flash = text + data, static RAM =
data + bss (arm-none-eabi-size), and the step's static stack (the deepest call chain of the .su/.ci
files, libm/libgcc frames excluded; `fxtgen pil` also paints it on the target).

    python benchmarks/footprint.py [--examples a.yaml ...] [--out F]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import EXAMPLES, machine_line, table, write_report  # noqa: E402

from fxtgen.codegen.build import Codegen  # noqa: E402
from fxtgen.pipeline import prepare  # noqa: E402
from fxtgen.targets.pil import footprint  # noqa: E402

DEFAULT_EXAMPLES = [
    "paper_example_a.yaml",
    "robot_link.yaml",
    "nonaffine_benchmark.yaml",
    "three_mass.yaml",
    "flexible_joint.yaml",
    "robot_link_blf.yaml",
]
VARIANTS = [("float", "-Os"), ("float", "-O2"), ("double", "-Os"), ("double", "-O2")]
#: flash targets (float, -Os): example -> KiB
TARGETS = {"paper_example_a": 12, "three_mass": 64}


def _kib(b: int) -> str:
    return f"{b / 1024:.1f}"


def report(rows: list[dict], seconds: float) -> list[str]:
    lines = [
        "## 5. Flash and RAM on a Cortex-M4F",
        "",
        "The controller object `<name>.o` cross-compiled as `fxtgen pil` does "
        "(`python benchmarks/footprint.py`, arm-none-eabi-gcc, -mcpu=cortex-m4 -mthumb "
        "-mfloat-abi=hard -mfpu=fpv4-sp-d16 -ffunction-sections -fdata-sections); "
        "flash = text + data, static RAM = data + bss (arm-none-eabi-size; 0: the generated C "
        "has no globals, its RAM is the caller's state struct and the step's stack); stack: "
        "the step's deepest static call chain in bytes (libm and libgcc frames excluded; "
        f"`fxtgen pil` also measures it by painting). All {len(rows)} builds in one run, "
        f"{seconds:.0f} s.",
        "",
    ]
    head = ["example"]
    for prec, opt in VARIANTS:
        head += [f"{prec} {opt} flash KiB", f"{prec} {opt} stack B"]
    head.append("static RAM B")
    by: dict[str, dict] = {}
    for r in rows:
        by.setdefault(r["name"], {})[(r["precision"], r["opt"])] = r
    body = []
    for name, d in by.items():
        cells = [name]
        for v in VARIANTS:
            cells += [_kib(d[v]["flash"]), d[v]["stack"]] if v in d else ["-", "-"]
        cells.append(max(r["ram"] for r in d.values()))
        body.append(cells)
    lines += table(head, body)
    lines.append("")
    for name, kib in TARGETS.items():
        r = by.get(name, {}).get(("float", "-Os"))
        if r:
            ok = "met" if r["flash"] <= kib * 1024 else "MISSED"
            lines.append(
                f"- flash of {name} (float, -Os) <= {kib} KiB: {_kib(r['flash'])} KiB -> {ok}"
            )
    return lines + [""]


def main(argv=None) -> list[str]:
    ap = argparse.ArgumentParser()
    ap.add_argument("--examples", nargs="*", default=DEFAULT_EXAMPLES)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if not (shutil.which("arm-none-eabi-gcc") and shutil.which("arm-none-eabi-size")):
        lines = ["## 5. Flash and RAM on a Cortex-M4F", "", "Skipped: no arm-none-eabi-gcc.", ""]
        print("\n".join(lines))
        return lines
    t0 = time.perf_counter()
    rows = []
    for ex in args.examples:
        spec = Path(ex) if Path(ex).exists() else EXAMPLES / ex
        _, _, law = prepare(str(spec))
        for prec, opt in VARIANTS:
            f = footprint(Codegen(law, prec, spec.name), opt)
            print(f"{law.chain.name}: {f.line()}", flush=True)
            rows.append(
                {
                    "name": law.chain.name,
                    "precision": prec,
                    "opt": opt,
                    "flash": f.flash,
                    "ram": f.ram,
                    "stack": f.stack_static,
                }
            )
    lines = report(rows, time.perf_counter() - t0)
    print("\n".join(lines))
    write_report(args.out, lines, "# Flash and RAM on a Cortex-M4F")
    print(machine_line())
    return lines


if __name__ == "__main__":
    main()
