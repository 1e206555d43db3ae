"""MISRA C:2012 check of a generated controller (`fxtgen build --misra`).

Runs cppcheck with its MISRA C 2012 addon (``--addon=misra``; Debian: ``apt-get install
cppcheck``, the addon ships as ``/usr/lib/<triplet>/cppcheck/addons/misra.py``) over the
generated ``<name>.c`` (and the ``<name>.h`` it includes), plus cppcheck's own style, warning,
portability and performance checks. Without the (copyrighted, not distributed) rule texts file
the addon names rules by number only, which is all the report needs.

Every finding is attributed to the hand-written template parts or to a printed kernel: the
kernels are the exact texts :func:`fxtgen.codegen.printer.print_kernel` produced, located in the .c
by
line range. The templates are kept free of findings; the kernels' findings are deviations
recorded by rule in ``docs/misra-deviations.md``.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from fxtgen.errors import FxtError

REPORT = "misra-report.txt"
CPPCHECK_ARGS = [
    "--std=c99",
    "--language=c",
    "--addon=misra",
    "--enable=style,warning,portability,performance",
    "--inline-suppr",
    "-q",
    "--error-exitcode=0",
    "--template={file}\t{line}\t{column}\t{severity}\t{id}\t{message}",
]
#: Addon rules the printed kernels may deviate from (each recorded in docs/misra-deviations.md).
#: Empty: with the parenthesised conditionals of fxtgen.codegen.printer the kernels have no addon
#: finding; a finding in a kernel is then new, to be fixed in fxtgen/cprint.py or recorded.
KERNEL_DEVIATIONS: frozenset[str] = frozenset()


class MisraError(FxtError):
    """cppcheck is missing or failed."""


@dataclass(frozen=True)
class Finding:
    file: str
    line: int
    column: int
    severity: str
    id: str
    message: str
    part: str  # "template" or "kernel"

    @property
    def rule(self) -> str:
        return self.id.removeprefix("misra-c2012-")


@dataclass
class MisraResult:
    name: str
    version: str
    command: list[str]
    kernel_lines: list[tuple[int, int]]
    findings: list[Finding] = field(default_factory=list)

    def of(self, part: str) -> list[Finding]:
        return [f for f in self.findings if f.part == part]

    def by_rule(self, part: str) -> Counter:
        return Counter(f.id for f in self.of(part))

    def undocumented(self) -> list[Finding]:
        """Kernel findings in rules without a recorded deviation."""
        return [f for f in self.of("kernel") if f.id not in KERNEL_DEVIATIONS]


def cppcheck() -> str:
    exe = shutil.which("cppcheck")
    if exe is None:
        raise MisraError(
            "cppcheck not found; install it (Debian: apt-get install cppcheck) "
            "or build without --misra"
        )
    return exe


def kernel_ranges(c_text: str, kernels: list[str]) -> list[tuple[int, int]]:
    """1-based inclusive line ranges of every printed kernel in the generated .c."""
    ranges, pos = [], 0
    for k in kernels:
        at = c_text.find(k, pos)
        if at < 0:
            raise MisraError("a printed kernel is not in the generated .c verbatim")
        first = c_text.count("\n", 0, at) + 1
        ranges.append((first, first + k.count("\n") - (1 if k.endswith("\n") else 0)))
        pos = at + len(k)
    return ranges


def _parse(stderr: str, name: str, ranges: list[tuple[int, int]]) -> list[Finding]:
    out = []
    for ln in stderr.splitlines():
        parts = ln.split("\t")
        if len(parts) != 6 or not parts[1].isdigit():
            continue
        fname = Path(parts[0]).name
        line = int(parts[1])
        in_kernel = fname == f"{name}.c" and any(a <= line <= b for a, b in ranges)
        out.append(
            Finding(
                fname,
                line,
                int(parts[2]) if parts[2].isdigit() else 0,
                parts[3],
                parts[4],
                parts[5],
                "kernel" if in_kernel else "template",
            )
        )
    return sorted(out, key=lambda f: (f.file, f.line, f.column, f.id))


def check_files(files: dict[str, str], name: str, kernels: list[str]) -> MisraResult:
    """Run cppcheck + misra over the rendered ``files`` (in a temporary directory)."""
    exe = cppcheck()
    version = subprocess.run([exe, "--version"], capture_output=True, text=True).stdout.strip()
    ranges = kernel_ranges(files[f"{name}.c"], kernels)
    with tempfile.TemporaryDirectory(prefix="fxtgen-misra-") as tmp:
        for fname in (f"{name}.c", f"{name}.h"):
            (Path(tmp) / fname).write_text(files[fname])
        cmd = [exe, *CPPCHECK_ARGS, f"--cppcheck-build-dir={tmp}", f"{name}.c"]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp)
    if proc.returncode != 0 or re.search(r"(?m)^(Traceback|.*[Bb]ad addon)", proc.stderr):
        raise MisraError(f"cppcheck failed ({' '.join(cmd)}):\n{proc.stdout}{proc.stderr}")
    result = MisraResult(name, version, [Path(exe).name, *CPPCHECK_ARGS, f"{name}.c"], ranges)
    result.findings = _parse(proc.stderr, name, ranges)
    return result


def check_codegen(gen) -> MisraResult:
    """The check of one :class:`~fxtgen.codegen.build.Codegen` (renders it)."""
    return check_files(gen.render(), gen.name, gen.context()["kernels"])


def format_report(result: MisraResult) -> str:
    tmpl, kern = result.of("template"), result.of("kernel")
    ranges = ", ".join(f"{a}-{b}" for a, b in result.kernel_lines)
    lines = [
        f"MISRA C:2012 check of {result.name}.c / {result.name}.h",
        f"tool: {result.version}, misra addon (no rule texts file: rules by number only)",
        f"command: {' '.join(result.command)}",
        f"printed kernels (fxtgen.codegen.printer) at lines {ranges} of {result.name}.c",
        "",
        f"hand-written template parts: {len(tmpl)} findings",
        f"printed kernels: {len(kern)} findings (deviations: docs/misra-deviations.md)",
    ]
    for rule, n in sorted(result.by_rule("kernel").items(), key=lambda kv: _rule_key(kv[0])):
        mark = "" if rule in KERNEL_DEVIATIONS else "  NOT IN THE DEVIATION RECORD"
        lines.append(f"  {rule:<22} {n:>6}{mark}")
    lines += ["", "all findings (file:line:column part id severity):"]
    lines += [
        f"{f.file}:{f.line}:{f.column} {f.part} {f.id} {f.severity}"
        + ("" if f.id.startswith("misra-") else f" {f.message}")
        for f in result.findings
    ]
    return "\n".join(lines) + "\n"


def _rule_key(rule_id: str):
    nums = re.findall(r"\d+", rule_id.removeprefix("misra-c2012-"))
    return (not rule_id.startswith("misra-"), [int(n) for n in nums], rule_id)
