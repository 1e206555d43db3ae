"""The host C toolchain for the tests that rebuild generated C: gcc's sanitizer runtimes and
options (AddressSanitizer and UBSan), and the build of an unzipped FMU's sources (not a test
module)."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

import pytest

#: gcc's options for a library under AddressSanitizer and UBSan that stops at the first error
SANITIZE = [
    "-fsanitize=address,undefined",
    "-fno-sanitize-recover=undefined",
    "-fno-omit-frame-pointer",
    "-g",
    "-O1",
]


def sanitizer_libs() -> list[str]:
    """Absolute paths of gcc's libasan.so and libubsan.so (to LD_PRELOAD into a host process
    that loads a sanitized library); skips the calling test when gcc or either runtime is
    missing."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc needed")
    libs = [
        subprocess.run(
            ["gcc", f"-print-file-name={n}"], capture_output=True, text=True
        ).stdout.strip()
        for n in ("libasan.so", "libubsan.so")
    ]
    if not all(Path(p).is_absolute() for p in libs):
        pytest.skip("gcc with libasan and libubsan needed")
    return libs


def fmu_build(
    out: Path, lib: Path, flags: Sequence[str] = (), cc: str = "gcc", extra: Sequence[Path] = ()
) -> list[str]:
    """The command that builds the sources of the FMU unzipped into ``out`` (and ``extra``)
    as the shared library ``lib`` with ``flags``, against the FMI headers that FMPy ships."""
    import fmpy

    sources = out / "sources"
    return [
        cc,
        "-std=c99",
        *flags,
        "-fPIC",
        "-shared",
        "-fvisibility=hidden",
        f"-I{Path(fmpy.__file__).parent / 'c-code'}",
        f"-I{sources}",
        "-o",
        str(lib),
        *sorted(str(p) for p in sources.glob("*.c")),
        *map(str, extra),
        "-lm",
    ]
