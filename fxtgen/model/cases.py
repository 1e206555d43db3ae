"""The robustness battery's cases and settings as plain data (docs/robustness.md).

A :class:`Case` is a sampled closed loop of the true plant (or the nominal model) with some
departures from the ideal loop; they compose, so a case may combine several. The default
battery is :data:`DEFAULT_CASES`; the spec's optional ``robustness:`` section can replace it
(validated in :mod:`fxtgen.spec.load`). Pure Python: no CasADi.
"""

from __future__ import annotations

from dataclasses import dataclass

from fxtgen.model.expr import Binary, Call, Expr, Num, Var


@dataclass(frozen=True)
class Case:
    """One row of the battery.

    ``plant``: ``true`` (the spec's plant) or ``nominal`` (the controller's model).
    ``noise``: sensor noise sigma, one number for every state or one per state (absolute).
    ``sample_time``: the controller rebuilt at this h. ``saturation``: applied |u| clipped at
    this level; ``saturation_factor``: at this multiple of the nominal loop's peak |u| over
    [5 s, t_final]; ``actuator_factor``: at this multiple of ``actuator.max`` (taking precedence
    over saturation_factor when the spec has an actuator.max).
    ``params``: every parameter the true plant sets (the model's, without a plant) scaled by this
    factor. ``disturbance``: an expression in t added to the last state equation.
    ``x0_sweep``: (count, span): x_1(0) = y_d(0) + s kb_1 for ``count`` values of s evenly over
    [-span, span] (inside the box), the other plant states at rest through it
    (:func:`fxtgen.evaluate.robustness.rest_state`), the spec's kb kept.
    """

    name: str
    plant: str = "true"
    noise: float | tuple[float, ...] | None = None
    sample_time: float | None = None
    saturation: float | None = None
    saturation_factor: float | None = None
    actuator_factor: float | None = None
    params: float | None = None
    disturbance: Expr | None = None
    x0_sweep: tuple[int, float] | None = None


#: keys of a case mapping in the spec besides ``name`` (the fields of :class:`Case`)
CASE_KEYS = (
    "plant",
    "noise",
    "sample_time",
    "saturation",
    "saturation_factor",
    "actuator_factor",
    "params",
    "disturbance",
    "x0_sweep",
)

PRESETS: dict[str, Case] = {
    c.name: c
    for c in (
        Case("nominal", plant="nominal"),
        Case("true"),
        Case("noise1e-3", noise=1e-3),
        Case("noise1e-2", noise=1e-2),
        Case("h5", sample_time=0.005),
        Case("h10", sample_time=0.010),
        Case("h20", sample_time=0.020),
        Case("sat-hi", saturation_factor=10.0, actuator_factor=1.0),
        Case("sat-lo", saturation_factor=3.0, actuator_factor=0.3),
        Case("params+50", params=1.5),
        Case("params-50", params=0.5),
        Case(
            "disturbance",
            disturbance=Binary("*", Num(0.5), Call("sin", (Binary("*", Num(3.0), Var("t")),))),
        ),
        Case("x0-sweep", x0_sweep=(13, 0.95)),
    )
}
DEFAULT_CASES = tuple(PRESETS)


@dataclass(frozen=True)
class Settings:
    """The ``robustness:`` section: ``window`` (late metrics over [window, t_final]; capped at
    t_final / 2), ``plant_step`` (RK4 step of the plant; None: min(h, 1 ms)), ``seed`` (noise),
    ``t_final`` (None: the simulation's), ``cases``."""

    window: float = 10.0
    plant_step: float | None = None
    seed: int = 0
    t_final: float | None = None
    cases: tuple[Case, ...] = tuple(PRESETS.values())
