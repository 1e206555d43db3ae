"""Run-time parameters (docs/spec.md `tunable:`): quantities the generated code reads from a
caller-owned parameter block instead of folding them into the kernels as constants.

A :class:`Tunable` names one entry of that block: a per-step gain (k_i, kp_i, kq_i, mu_i,
rho_p_i, rho_q_i, kb_i of eq. 4-19), an actuator limit or a parameter of the model f_i or of
y_d (kept by name in the chain's expressions), with its admissible range. Its value
is always the chain's own (``Step.k``, ``Chain.u_max``: :meth:`Chain.parameter_values`), so a
chain with other values (:meth:`Chain.with_parameters`) is what the numpy reference and the
derived kernels both evaluate. Pure Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: per-step gains that may stay run-time parameters (each the name of its Step field)
GAINS = ("k", "kp", "kq", "mu", "rho_p", "rho_q")
#: the constraint bound kb_i (eq. 4): changing it mid-run has a rule (only above |z_i|)
BOUND = "kb"
#: actuator limits that may stay run-time parameters: spec key -> (Chain field, C name)
ACTUATOR = {"actuator.max": ("u_max", "u_max"), "actuator.rate": ("u_rate", "u_rate")}
#: every key `tunable:` accepts
KEYS = (*GAINS, BOUND, *ACTUATOR)


@dataclass(frozen=True)
class Range:
    """An admissible interval: lo < v (lo <= v when not ``lo_open``) and v <= hi."""

    lo: float
    hi: float
    lo_open: bool = False

    def holds(self, value: float) -> bool:
        above = value > self.lo if self.lo_open else value >= self.lo
        return math.isfinite(value) and above and value <= self.hi

    def __str__(self) -> str:
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}]"


@dataclass(frozen=True)
class Tunable:
    """One run-time parameter: spec ``key`` (a gain, kb, an actuator limit, or a parameter of
    the model or the reference by its name), its ``step`` (1-based; 0 for a chain-wide one) and
    the values a setter accepts."""

    key: str
    step: int
    range: Range

    @property
    def name(self) -> str:
        """How the C header, the binding and the FMU call it: k_1, kb_2, u_max."""
        if self.key in ACTUATOR:
            return ACTUATOR[self.key][1]
        return f"{self.key}_{self.step}" if self.step else self.key

    @property
    def macro(self) -> str:
        """Its index macro's suffix in the C header (<NAME>_P_<macro>): a gain's or a limit's
        name in capitals (K_1, U_MAX), a parameter's as the spec writes it (M and m differ)."""
        return self.name.upper() if self.step or self.key in ACTUATOR else self.name
