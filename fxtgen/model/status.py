"""The status codes of a controller step, one definition for Python, the templates and the docs.

The generated C returns them from ``<name>_step`` (``<NAME>_OK`` ...), the numpy reference and
the CasADi-side driver report the same values; ``<name>_set_parameter`` adds two of its own and
the closed-loop simulator in C three for the plant side. The templates render the macros, the
bindings' names and the FMU's range from :data:`CODES` (``status`` in every template,
:func:`fxtgen.templating.environment`); docs/codegen.md lists them (checked by
tests/model/test_status.py).
"""

from __future__ import annotations

from dataclasses import dataclass

STATUS_OK = 0  # a fresh output
STATUS_NONFINITE = 1  # non-finite t, x or intermediate value
STATUS_CONSTRAINT = 2  # some |z_i| >= kb_i: outside the constrained set
STATUS_NEWTON = 3  # an implicit virtual control did not converge

#: what `<name>_set_parameter` returns besides OK (docs/spec.md, "tunable:")
STATUS_PARAM_RANGE = 7  # an unknown parameter, or a value non-finite or outside its range
STATUS_PARAM_RULE = 8  # a value its mid-run rule refuses now (kb_i not above |z_i|)

#: the C closed-loop simulator's own codes (fxtgen.targets.sim)
SIM_DONE = 0  # the run reached t_final
PLANT_NONFINITE = 4  # the plant state became non-finite
BAD_SCENARIO = 5  # a scenario the simulator refused
ESCAPED = 6  # some |x_j| left the scenario's escape bound


@dataclass(frozen=True)
class Code:
    """One return code: its name (the C macro is ``<NAME>_<name>``), value and meaning."""

    name: str
    value: int
    meaning: str


@dataclass(frozen=True)
class Codes:
    """The three families of codes, as the templates read them (``status.step`` ...)."""

    step: tuple[Code, ...]  # <name>_step, the reference, the Python driver
    parameter: tuple[Code, ...]  # <name>_set_parameter (besides OK)
    simulator: tuple[Code, ...]  # <name>_sim_run (besides the controller's)

    @property
    def step_max(self) -> int:
        """The largest code of a step (a stored status above it is corrupt)."""
        return max(c.value for c in self.step)


CODES = Codes(
    step=(
        Code("OK", STATUS_OK, "a fresh output"),
        Code("NONFINITE", STATUS_NONFINITE, "non-finite t, x or intermediate value"),
        Code("CONSTRAINT", STATUS_CONSTRAINT, "some |z_i| >= kb_i: outside the constrained set"),
        Code("NEWTON", STATUS_NEWTON, "an implicit virtual control did not converge"),
    ),
    parameter=(
        Code(
            "PARAM_RANGE",
            STATUS_PARAM_RANGE,
            "set_parameter: unknown index, or a value not finite or out of range",
        ),
        Code(
            "PARAM_RULE",
            STATUS_PARAM_RULE,
            "set_parameter: a kb_i not above |z_i| of the last step",
        ),
    ),
    simulator=(
        Code("SIM_DONE", SIM_DONE, "the run reached t_final"),
        Code("SIM_PLANT_NONFINITE", PLANT_NONFINITE, "the plant state became non-finite"),
        Code(
            "SIM_BAD_SCENARIO",
            BAD_SCENARIO,
            "invalid scenario (t_final, substeps, jitter, u_min > u_max, delay, lag, noise_hz, "
            "gain or a run-time parameter refused), nothing run",
        ),
        Code("SIM_ESCAPED", ESCAPED, "diverged (the plant state left its escape bounds)"),
    ),
)

#: the controller codes by value, as the generated header names them
STATUS_NAMES = {c.value: c.name for c in CODES.step}
#: why a closed loop stopped, by code: the step's faults and the simulator's
STATUS_TEXT = {c.value: c.meaning for c in CODES.step + CODES.simulator if c.value != STATUS_OK}
