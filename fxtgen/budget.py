"""The step's stack budget measured by the build itself (quoted in the generated header).

The controller is compiled once more, as an object, with the host compiler and GCC's
``-fstack-usage -fcallgraph-info=su``; the deepest call chain from the step function is summed
by :func:`fxtgen.pil.static_stack` (the same analysis `fxtgen pil` runs for the Cortex-M4F).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from .codegen import STRICT_FLAGS, BuildError, compile_plan


def measure_stack(files: dict[str, str], name: str, step: str) -> dict:
    """{bytes, path, compiler} of ``step``'s worst static call chain in ``name``.c, or
    {note} saying why it could not be measured (a compiler without GCC's stack options)."""
    from .pil import PilError, static_stack

    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        raise BuildError(f"C compiler {cc!r} not found; install gcc or set CC, or use "
                         "--no-compile")
    opt, _ = compile_plan(files[f"{name}.c"].count("\n"))
    with tempfile.TemporaryDirectory(prefix="fxtgen-stack-") as tmp:
        work = Path(tmp)
        for fname in (f"{name}.c", f"{name}.h"):
            (work / fname).write_text(files[fname])
        cmd = [cc, *STRICT_FLAGS, opt, "-fstack-usage", "-fcallgraph-info=su", "-c",
               f"{name}.c", "-o", f"{name}.o"]
        proc = subprocess.run(cmd, cwd=work, capture_output=True, text=True)
        compiler = f"{Path(cc).name} {_version(cc)}, {opt}"
        if proc.returncode != 0:
            return {"note": f"{compiler} did not compile it with -fstack-usage "
                            "-fcallgraph-info=su (GCC's options)"}
        try:
            result = static_stack(work / f"{name}.su", work / f"{name}.ci", step)
        except (OSError, PilError) as err:
            return {"note": f"{compiler}: {err}"}
    return {"bytes": result["bytes"], "path": [p.split(" (")[0] for p in result["path"]],
            "compiler": compiler}


def _version(cc: str) -> str:
    for flag in ("-dumpfullversion", "-dumpversion"):
        out = subprocess.run([cc, flag], capture_output=True, text=True).stdout.strip()
        if out:
            return out
    return "(version unknown)"
