"""MATLAB / Octave MEX gateway of a controller (`fxtgen build --mex`, docs/fmu.md "MATLAB and
Octave").

``<name>_mex.c`` wraps the generated C of :mod:`fxtgen.codegen.build` unchanged, with the
header's calling contract: init, step (or step_ref), reset, the run-time parameters, state
inspection, and the true plant's RK4 step of :func:`fxtgen.sim.closed_loop.plant_rk4` (printed by
:mod:`fxtgen.codegen.printer`) for a closed loop in MATLAB; the controller state is a uint8
array owned by MATLAB. ``<name>_example.m`` runs that loop. :func:`compile_mex` builds the MEX
file with Octave's ``mkoctfile --mex`` when it is installed.
"""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import tempfile
from pathlib import Path

from fxtgen.codegen.build import Codegen
from fxtgen.codegen.printer import print_kernel
from fxtgen.errors import FxtError
from fxtgen.model.status import (
    STATUS_NAMES,
    STATUS_PARAM_RANGE,
    STATUS_PARAM_RULE,
)
from fxtgen.sim.closed_loop import plant_rk4

#: what `mkoctfile --mex` may take (a large controller's C compiles in minutes)
COMPILE_SECONDS = 1800


def mex_files(gen: Codegen) -> dict[str, str]:
    """``<name>_mex.c`` and ``<name>_example.m`` of ``gen``'s controller."""
    ch, name = gen.chain, gen.name
    params = gen.parameter_context()["params"]
    codes = [(text, code) for code, text in STATUS_NAMES.items()]
    if params:
        codes += [("PARAM_RANGE", STATUS_PARAM_RANGE), ("PARAM_RULE", STATUS_PARAM_RULE)]
    kernel = print_kernel(
        plant_rk4(ch, ch.sample_time), "plant_rk4_fixed", "double", "double", args=("t", "x", "u")
    )
    context = {
        "name": name,
        "NAME": name.upper(),
        "N": ch.N,
        "real": f"{name}_real",
        "reference_input": ch.reference is None,
        "params": params,
        "NP": len(params),
        "states": ch.plant_states,
        "input": ch.input,
        "codes": codes,
        "tag": hashlib.sha256(f"mex\0{ch.spec_hash}".encode()).hexdigest()[:8],
        "plant_kernel": kernel,
        "t_final": repr(float(ch.t_final)),
        "h": repr(float(ch.sample_time)),
        "x0": [repr(float(v)) for v in ch.initial_state],
    }
    gateway = gen.env.get_template("mex/gateway.c.j2").render(context, banner=gen.banner("c"))
    example = gen.env.get_template("mex/example.m.j2").render(context, banner=gen.banner("%"))
    return {f"{name}_mex.c": gateway, f"{name}_example.m": example}


def mkoctfile() -> str | None:
    """Octave's mkoctfile on PATH, or None."""
    return shutil.which("mkoctfile")


def compile_mex(directory: Path, name: str) -> Path:
    """``<name>_mex.mex`` in ``directory`` from its ``<name>_mex.c`` and ``<name>.c``, by
    Octave's ``mkoctfile --mex`` in a temporary folder (so that its object files stay there)."""
    tool = mkoctfile()
    if tool is None:
        raise FxtError(
            "--mex: Octave's mkoctfile is not on PATH (Debian: apt install octave "
            f"liboctave-dev); in MATLAB, build it with: mex {name}_mex.c {name}.c"
        )
    out = directory / f"{name}_mex.mex"
    with tempfile.TemporaryDirectory(prefix=f"fxtgen-mex-{name}-") as tmp_name:
        tmp = Path(tmp_name)
        for fname in (f"{name}_mex.c", f"{name}.c", f"{name}.h"):
            shutil.copyfile(directory / fname, tmp / fname)
        cmd = [tool, "--mex", "-o", out.name, f"{name}_mex.c", f"{name}.c"]
        try:
            proc = subprocess.run(
                cmd, cwd=tmp, capture_output=True, text=True, timeout=COMPILE_SECONDS
            )
        except subprocess.TimeoutExpired as err:
            raise FxtError(f"mkoctfile --mex took over {COMPILE_SECONDS} s") from err
        if proc.returncode != 0:
            raise FxtError(f"mkoctfile --mex failed:\n{proc.stderr.strip()}")
        shutil.move(str(tmp / out.name), out)
    return out
