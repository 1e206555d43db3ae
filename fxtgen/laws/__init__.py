"""Law families: what a backstepping step feeds back, on the shared chain (docs/control-law.md).

The chain machinery (z_i = x_i - alpha_{i-1}, alpha_{i-1}' by Taylor series, the inversion
f_i(x_1..x_i, alpha_i) = w_i in closed form or by Newton, codegen) lives in :mod:`fxtgen.derive.law`
and, independently, in :mod:`fxtgen.reference`. A family supplies the per-step hook: the
feedback v_i in w_i = alpha_{i-1}' + v_i, the reported zeta_i and, when it adapts, theta_i'.
Each family has two implementations that share no code: ``symbolic`` (CasADi, over
:mod:`fxtgen.derive.jets`) and ``reference`` (numpy, over :class:`fxtgen.reference.Series`). This
module is plain Python (no CasADi): spec checking and the reference import it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Family:
    """A law family: its name, where its two implementations live, what applies to it."""

    name: str
    title: str  # what the generated header and `fxtgen check` call it
    symbolic: str  # module with the CasADi step hook (class Terms)
    reference: str  # module with the numpy step hook (class Terms)
    fixed_time: bool  # the settling-time bounds (section 5) apply
    adaptive: bool  # theta_i' is not identically 0 (NN on/off makes sense)
    compensations: tuple[str, ...]  # admissible `compensation` options
    #: `controller:` keys (as written in the spec) that mean nothing for this family: a spec
    #: giving one is an error naming it, with the reason
    excluded: dict[str, str] = field(default_factory=dict)
    #: the flattened `controller:` setting that holds k_i (blf keeps its own, `blf.k`)
    k_setting: str = "k"
    #: `k: auto` of this family: k_1, then k_i for i >= 2 (empty: k is never auto)
    k_auto: tuple[float, ...] = ()


_NOT_FIXED_TIME = "the fixed-time terms (S_p, S_q powers) are not part of the law"
_NO_NN = "the law has no NN and no adaptation"
FAMILIES: dict[str, Family] = {
    "fxt": Family(
        "fxt",
        "Adaptive fixed-time NN backstepping controller (Entropy 2022, 24(5), 737)",
        "fxtgen.laws.fxt.symbolic",
        "fxtgen.laws.fxt.reference",
        fixed_time=True,
        adaptive=True,
        compensations=("model", "none", "filter"),
    ),
    "blf": Family(
        "blf",
        "Asymptotic log-barrier Lyapunov backstepping controller (Tee, Ge, Tay, Automatica 2009)",
        "fxtgen.laws.blf.symbolic",
        "fxtgen.laws.blf.reference",
        fixed_time=False,
        adaptive=False,
        compensations=("model",),
        k_setting="blf_k",
        k_auto=(3.0, 10.0),  # docs/control-law.md, "The `blf` law": gains
        excluded={
            "k": "its gains are `blf: {k: ..}`, apart from fxt's k",
            "k_rate": "its gains are `blf: {k: ..}`, apart from fxt's k",
            "p": _NOT_FIXED_TIME,
            "q": _NOT_FIXED_TIME,
            "kp": _NOT_FIXED_TIME,
            "kq": _NOT_FIXED_TIME,
            "nonsingular": _NOT_FIXED_TIME,
            "coupling": "its coupling is fixed: c_i = gbar_{i-1} d_{i-1} "
            "(kb_i^2 - z_i^2), the exact cancellation",
            "robust": _NO_NN,
            "nn": _NO_NN,
            "adaptation": _NO_NN,
            "flow": "the law has no robust terms to estimate the model error with",
            "gains": "its gains are `blf: {k: ..}` as written (the sample-time "
            "limits of `gains: auto` are the fxt law's)",
        },
    ),
}


def symbolic_terms(name: str):
    """The CasADi step hook class of family ``name``."""
    return importlib.import_module(FAMILIES[name].symbolic).Terms


def reference_terms(name: str):
    """The numpy step hook class of family ``name``."""
    return importlib.import_module(FAMILIES[name].reference).Terms
