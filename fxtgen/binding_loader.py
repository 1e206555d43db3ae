"""`fxtgen.load(DIR)`: import a generated binding (compiling its library when missing)."""

from __future__ import annotations

import importlib.util
import json
import tempfile
from pathlib import Path
from types import ModuleType


def build_temporary(law, precision: str = "double", spec_file: str = "<python>",
                    files: dict[str, str] | None = None) -> ModuleType:
    """Generate, compile and load a controller in a throw-away directory (``files``: the
    already rendered ``Codegen(law, precision, spec_file).render()``)."""
    from .codegen import Codegen, write_atomically

    files = files or Codegen(law, precision, spec_file).render()
    with tempfile.TemporaryDirectory(prefix="fxtgen-") as tmp:
        target = write_atomically(files, Path(tmp) / law.chain.name, True, law.chain.name)
        module = load(target)
        module.load_library()  # keep the library mapped once the directory is gone
        return module


def load(directory: str | Path) -> ModuleType:
    """The Python binding module of the controller generated in ``directory``."""
    from .codegen import compile_shared

    directory = Path(directory)
    name = json.loads((directory / "manifest.json").read_text())["name"]
    if not (directory / f"lib{name}.so").exists():
        compile_shared(directory, name)
    spec = importlib.util.spec_from_file_location(f"fxtgen_binding_{name}",
                                                  directory / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
