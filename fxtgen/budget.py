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

from .codegen import STRICT_FLAGS, BuildError


def measure_stack(files: dict[str, str], name: str, step: str) -> dict:
    """{bytes, path, compiler} of ``step``'s worst static call chain in ``name``.c."""
    from .pil import static_stack

    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        raise BuildError(f"C compiler {cc!r} not found; install gcc or set CC, or use "
                         "--no-compile")
    with tempfile.TemporaryDirectory(prefix="fxtgen-stack-") as tmp:
        work = Path(tmp)
        for fname in (f"{name}.c", f"{name}.h"):
            (work / fname).write_text(files[fname])
        cmd = [cc, *STRICT_FLAGS, "-O2", "-fstack-usage", "-fcallgraph-info=su", "-c",
               f"{name}.c", "-o", f"{name}.o"]
        proc = subprocess.run(cmd, cwd=work, capture_output=True, text=True)
        if proc.returncode != 0:
            raise BuildError(f"measuring the stack of {name}.c failed ({' '.join(cmd)}):\n"
                             f"{proc.stderr}")
        result = static_stack(work / f"{name}.su", work / f"{name}.ci", step)
        version = subprocess.run([cc, "-dumpfullversion"], capture_output=True, text=True)
    return {"bytes": result["bytes"], "path": [p.split(" (")[0] for p in result["path"]],
            "compiler": f"{Path(cc).name} {version.stdout.strip() or '?'}"}
