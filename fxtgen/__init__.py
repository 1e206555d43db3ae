"""fxtgen: adaptive fixed-time neural-network backstepping controllers, derived and generated.

Imports are lazy so that light modules (``fxtgen.reference``, ``fxtgen.model.expr``) load without
CasADi.
"""

from __future__ import annotations

from fxtgen.version import __version__

__all__ = ["__version__"]

_LAZY = {
    "load_spec": ("fxtgen.spec.load", "load_spec"),
    "analyze": ("fxtgen.analysis.analyze", "analyze"),
    "Plant": ("fxtgen.api", "Plant"),
    "Controller": ("fxtgen.api", "Controller"),
    "load": ("fxtgen.codegen.loader", "load"),
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'fxtgen' has no attribute {name!r}")
