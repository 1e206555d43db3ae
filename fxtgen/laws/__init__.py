"""Law families: what a backstepping step feeds back, on the shared chain (docs/control-law.md).

The chain machinery (z_i = x_i - alpha_{i-1}, alpha_{i-1}' by Taylor series, the inversion
f_i(x_1..x_i, alpha_i) = w_i in closed form or by Newton, codegen) lives in :mod:`fxtgen.law`
and, independently, in :mod:`fxtgen.reference`. A family supplies the per-step hook: the
feedback v_i in w_i = alpha_{i-1}' + v_i, the reported zeta_i and, when it adapts, theta_i'.
Each family has two implementations that share no code: ``symbolic`` (CasADi, over
:mod:`fxtgen.jets`) and ``reference`` (numpy, over :class:`fxtgen.reference.Series`). This
module is plain Python (no CasADi): spec checking and the reference import it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass


@dataclass(frozen=True)
class Family:
    """A law family: its name and where its two implementations live."""

    name: str
    summary: str
    symbolic: str       # module with the CasADi step hook (class Terms)
    reference: str      # module with the numpy step hook (class Terms)


FAMILIES: dict[str, Family] = {
    "fxt": Family("fxt", "adaptive fixed-time NN backstepping (Entropy 2022, 24(5), 737)",
                  "fxtgen.laws.fxt", "fxtgen.laws.fxt_reference"),
}


def symbolic_terms(name: str):
    """The CasADi step hook class of family ``name``."""
    return importlib.import_module(FAMILIES[name].symbolic).Terms


def reference_terms(name: str):
    """The numpy step hook class of family ``name``."""
    return importlib.import_module(FAMILIES[name].reference).Terms
