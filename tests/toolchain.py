"""The host C toolchain's sanitizer runtimes, for the tests that rebuild generated C under
AddressSanitizer and UBSan (not a test module)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest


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
