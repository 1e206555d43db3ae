"""The step's stack budget measured by the build itself (quoted in the generated header).

The library's own compile writes GCC's ``-fstack-usage -fcallgraph-info=su`` files
(:func:`fxtgen.codegen.build.compile_controller`; one pair per link-time partition under
``-flto=jobs``); the deepest call chain from the step function is summed over all of them by
:func:`fxtgen.targets.pil.static_stack` (the same analysis `fxtgen pil` runs for the Cortex-M4F).
"""

from __future__ import annotations

import subprocess
from pathlib import Path


def stack_of(aux: Path, step: str, compiler: str) -> dict:
    """{bytes, path, compiler} of ``step``'s worst static call chain from the .su/.ci files in
    ``aux``, or {note} saying why it could not be measured."""
    from fxtgen.targets.pil import PilError, static_stack

    su, ci = sorted(aux.glob("*.su")), sorted(aux.glob("*.ci"))
    if not su or not ci:
        return {"note": f"{compiler} wrote no -fstack-usage/-fcallgraph-info files"}
    (aux / "all.su.txt").write_text("".join(p.read_text() for p in su))
    (aux / "all.ci.txt").write_text("".join(p.read_text() for p in ci))
    try:
        result = static_stack(aux / "all.su.txt", aux / "all.ci.txt", step)
    except (OSError, PilError) as err:
        return {"note": f"{compiler}: {err}"}
    return {"bytes": result["bytes"], "path": [p.split(" (")[0] for p in result["path"]],
            "compiler": compiler}


def compiler_text(cc: str, opt: str) -> str:
    """``cc`` name, version and optimisation flag, as the header quotes them."""
    for flag in ("-dumpfullversion", "-dumpversion"):
        out = subprocess.run([cc, flag], capture_output=True, text=True).stdout.strip()
        if out:
            return f"{Path(cc).name} {out}, {opt}"
    return f"{Path(cc).name} (version unknown), {opt}"
