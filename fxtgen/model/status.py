"""The status codes of a controller step, one definition for Python, the templates and the docs.

The generated C returns them from ``<name>_step`` (``<NAME>_OK`` ...), the numpy reference and
the CasADi-side driver report the same values; the closed-loop simulator in C adds two codes
of its own for the plant side.
"""

from __future__ import annotations

STATUS_OK = 0  # a fresh output
STATUS_NONFINITE = 1  # non-finite t, x or intermediate value
STATUS_CONSTRAINT = 2  # some |z_i| >= kb_i: outside the constrained set
STATUS_NEWTON = 3  # an implicit virtual control did not converge

#: what `<name>_set_parameter` returns besides OK (docs/spec.md, "tunable:")
STATUS_PARAM_RANGE = 7  # an unknown parameter, or a value non-finite or outside its range
STATUS_PARAM_RULE = 8  # a value its mid-run rule refuses now (kb_i not above |z_i|)

#: the controller codes by value, as the generated header names them
STATUS_NAMES = {
    STATUS_OK: "OK",
    STATUS_NONFINITE: "NONFINITE",
    STATUS_CONSTRAINT: "CONSTRAINT",
    STATUS_NEWTON: "NEWTON",
}

#: the C closed-loop simulator's own codes (fxtgen.targets.sim)
PLANT_NONFINITE = 4  # the plant state became non-finite
BAD_SCENARIO = 5  # a scenario the simulator refused
ESCAPED = 6  # some |x_j| left the scenario's escape bound
