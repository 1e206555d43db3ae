"""The step's stack budget measured by the build itself (quoted in the generated header).

The library's own compile writes GCC's ``-fstack-usage -fcallgraph-info=su`` files
(:func:`fxtgen.codegen.build.compile_controller`; one pair per link-time partition under
``-flto=jobs``); the deepest call chain from the step function is summed over all of them by
:func:`static_stack` (the same analysis `fxtgen pil` runs for the Cortex-M4F).
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

from fxtgen.errors import FxtError


class StackError(FxtError):
    """The compiler's stack-usage files do not describe one acyclic call graph of the step."""


def static_stack(su_file: Path, ci_file: Path, root: str) -> dict:
    """Worst static stack of ``root`` and everything it calls in the controller object.

    Frame sizes from GCC's .su file (-fstack-usage), call edges from its .ci file
    (-fcallgraph-info). Calls leaving the object (libm, libgcc soft-float) are listed in
    ``external`` and count 0 here: the measured (painted) stack includes them.
    """
    su: dict[str, tuple[int, str]] = {}
    for line in su_file.read_text().splitlines():
        where, size, kind = line.rsplit("\t", 2)
        su[where] = (int(size), kind)
    text = ci_file.read_text()
    # .ci node titles carry clone numbers ("f.isra.0"); the label gives the .su key (name, place)
    frames: dict[str, int] = {}
    qualifiers: dict[str, str] = {}
    names: dict[str, str] = {}
    for title, label in re.findall(r'node: \{ title: "([^"]*)" label: "([^"]*)"', text):
        parts = label.split("\\n")
        if len(parts) < 3 or "bytes" not in parts[2]:
            continue  # defined elsewhere (libm, libgcc)
        key = f"{parts[1]}:{parts[0]}"
        if key not in su:
            raise StackError(f"{key} of {ci_file.name} is not in {su_file.name}")
        frames[title], qualifiers[title] = su[key]
        names[title] = parts[0]
    edges: dict[str, set[str]] = {}
    for src, dst in re.findall(r'edge: \{ sourcename: "([^"]*)" targetname: "([^"]*)"', text):
        edges.setdefault(src, set()).add(dst)
    roots = [t for t, n in names.items() if n == root]
    if len(roots) != 1:
        raise StackError(f"{root} not found (once) in {ci_file.name}")
    root = roots[0]
    external: set[str] = set()
    memo: dict[str, tuple[int, list[str]]] = {}

    def worst(fn: str, active: tuple[str, ...]) -> tuple[int, list[str]]:
        if fn in active:
            raise StackError(
                f"recursion in the call graph of {root}: {' -> '.join(active + (fn,))}"
            )
        if fn in memo:
            return memo[fn]
        best: tuple[int, list[str]] = (0, [])
        for callee in sorted(edges.get(fn, ())):
            if callee not in frames:
                external.add(callee)
                continue
            best = max(best, worst(callee, active + (fn,)), key=lambda v: v[0])
        memo[fn] = (frames[fn] + best[0], [fn, *best[1]])
        return memo[fn]

    total, path = worst(root, ())
    return {
        "bytes": total,
        "path": [f"{names[f]} ({frames[f]})" for f in path],
        "bounded": all(qualifiers[f] == "static" for f in path),
        "external": sorted(external),
    }


def stack_of(aux: Path, step: str, compiler: str) -> dict:
    """{bytes, path, compiler} of ``step``'s worst static call chain from the .su/.ci files in
    ``aux``, or {note} saying why it could not be measured."""

    su, ci = sorted(aux.glob("*.su")), sorted(aux.glob("*.ci"))
    if not su or not ci:
        return {"note": f"{compiler} wrote no -fstack-usage/-fcallgraph-info files"}
    (aux / "all.su.txt").write_text("".join(p.read_text() for p in su))
    (aux / "all.ci.txt").write_text("".join(p.read_text() for p in ci))
    try:
        result = static_stack(aux / "all.su.txt", aux / "all.ci.txt", step)
    except (OSError, StackError) as err:
        return {"note": f"{compiler}: {err}"}
    return {
        "bytes": result["bytes"],
        "path": [p.split(" (")[0] for p in result["path"]],
        "compiler": compiler,
    }


def compiler_text(cc: str, opt: str) -> str:
    """``cc`` name, version and optimisation flag, as the header quotes them."""
    for flag in ("-dumpfullversion", "-dumpversion"):
        out = subprocess.run([cc, flag], capture_output=True, text=True).stdout.strip()
        if out:
            return f"{Path(cc).name} {out}, {opt}"
    return f"{Path(cc).name} (version unknown), {opt}"
