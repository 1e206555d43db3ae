"""The scale of each quantity: its box (docs/spec.md, "Units and scaling").

Every default of fxtgen that has a unit follows the box of its quantity through these
functions, so that a plant written in metres with a 16 mm box gets the same defaults, relative
to its box, as one written in units where the box is of order 1. The box of the input u defaults
to +-``actuator.max`` when the spec gives a limit but no box, else to :data:`DEFAULT_INPUT_RANGE`.
"""

from __future__ import annotations

from dataclasses import dataclass

#: the box of the input u when the spec gives neither a box of u nor `actuator.max`
DEFAULT_INPUT_RANGE = (-10.0, 10.0)
#: `kb_floor` (default): this share of the box width of the step's state
KB_FLOOR_SHARE = 0.1
#: the output tolerance of the settling time (default): this share of the box's half-width of y
OUTPUT_TOL_SHARE = 1e-3
#: `fxtgen sweep` (default): starts x_1(0) over the middle share of the box of x_1
SWEEP_SHARE = 0.6


@dataclass(frozen=True)
class Scale:
    """The box [lo, hi] of one quantity."""

    lo: float
    hi: float

    @property
    def centre(self) -> float:
        return 0.5 * (self.lo + self.hi)

    @property
    def half_width(self) -> float:
        return 0.5 * (self.hi - self.lo)

    @property
    def width(self) -> float:
        return self.hi - self.lo


def of(
    box: dict[str, tuple[float, float]],
    name: str,
    default: tuple[float, float] = DEFAULT_INPUT_RANGE,
) -> Scale:
    """The scale of ``name`` (a state, the input, ``yd``) from ``box`` (``default`` without
    one)."""
    lo, hi = box.get(name, default)
    return Scale(float(lo), float(hi))


def output_tolerance(box: dict[str, tuple[float, float]], y: str) -> float:
    """The default tolerance of the output settling time |y - y_d| < tol: the share
    :data:`OUTPUT_TOL_SHARE` of the half-width of the box of y (1e-3 for a box [-1, 1]; 8e-6
    for a 16 mm box in metres); 1e-3 without a box of y."""
    if y not in box:
        return OUTPUT_TOL_SHARE
    return OUTPUT_TOL_SHARE * of(box, y).half_width


def sweep_range(box: dict[str, tuple[float, float]], y: str) -> tuple[float, float]:
    """`fxtgen sweep`'s default starts x_1(0): the middle :data:`SWEEP_SHARE` of the box of x_1
    ([-0.6, 0.6] for a box [-1, 1])."""
    b = of(box, y)
    return b.centre - SWEEP_SHARE * b.half_width, b.centre + SWEEP_SHARE * b.half_width
