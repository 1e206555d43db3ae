"""`fxtgen.load(DIR)`: import a generated binding (compiling its library when missing)."""

from __future__ import annotations

import importlib.util
import json
import tempfile
from pathlib import Path
from types import ModuleType


def build_temporary(law, precision: str = "double", spec_file: str = "<python>") -> ModuleType:
    """Generate, compile and load a controller in a throw-away directory."""
    from fxtgen.codegen.build import Codegen, write_atomically

    with tempfile.TemporaryDirectory(prefix="fxtgen-") as tmp:
        target = write_atomically(
            Codegen(law, precision, spec_file).render(),
            Path(tmp) / law.chain.name,
            True,
            law.chain.name,
        )
        module = load(target)
        module.load_library()  # keep the library mapped once the directory is gone
        return module


def load(directory: str | Path) -> ModuleType:
    """The Python binding module of the controller generated in ``directory``."""
    from fxtgen.codegen.build import compile_shared

    directory = Path(directory)
    name = json.loads((directory / "manifest.json").read_text())["name"]
    if not (directory / f"lib{name}.so").exists():
        compile_shared(directory, name)
    return import_file(directory / f"{name}.py", f"fxtgen_binding_{name}")


def import_file(path: Path, module_name: str) -> ModuleType:
    """Import the Python file ``path`` as a module called ``module_name``."""
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
