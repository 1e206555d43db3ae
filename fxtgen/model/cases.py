"""The robustness battery's cases and settings as plain data (docs/robustness.md).

A :class:`Case` is a sampled closed loop of the true plant (or the nominal model) with some
departures from the ideal loop; they compose, so a case may combine several. The default
battery is :data:`DEFAULT_CASES`; :data:`DEPLOY_CASES` are the faults of a real loop (compute
delay, actuator lag and gain, sensor resolution, bias and undeclared noise, references the
spec was not tuned for, jitter), run by name or as the group ``deploy`` (:data:`GROUPS`); the
spec's optional ``robustness:`` section can replace the default (validated in
:mod:`fxtgen.spec.load`). Pure Python: no CasADi.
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

    Faults of a real loop, none of them declared to the controller (its build is the spec's):
    ``noise_box``: sensor noise sigma_j = noise_box x the half-width of x_j's box; ``noise_hz``:
    the noise (either kind) low-passed at this corner (Hz; None: white); ``delay``: compute
    delay, the output reaches the actuator this many samples late; ``lag``: first-order actuator
    lag of this time constant (s); ``adc_bits``: every measurement rounded to a step of (its box
    width) / 2^adc_bits; ``resolution``: to a step of this quantum (one per state, in its units:
    the sensor of `sensors.resolution`); ``bias``: every measurement offset by bias x its box
    width; ``gain_drift``: the actuator gain grows linearly by this fraction over the run;
    ``gain_step``: the actuator gain steps by this fraction at ``gain_step_at`` (s; None: a
    quarter of the run); ``reference``: the law rebuilt for another y_d, ``sin3t``, ``step`` or
    ``setpoint`` scaled to the spec's reference
    (:func:`fxtgen.evaluate.robustness.case_reference`) or an expression in t; ``jitter``: each
    measurement taken late by jitter x h x a uniform draw in [0, 1).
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
    noise_box: float | None = None
    noise_hz: float | None = None
    delay: int | None = None
    lag: float | None = None
    adc_bits: int | None = None
    resolution: float | tuple[float, ...] | None = None
    bias: float | None = None
    gain_drift: float | None = None
    gain_step: float | None = None
    gain_step_at: float | None = None
    reference: str | Expr | None = None
    jitter: float | None = None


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
    "noise_box",
    "noise_hz",
    "delay",
    "lag",
    "adc_bits",
    "resolution",
    "bias",
    "gain_drift",
    "gain_step",
    "gain_step_at",
    "reference",
    "jitter",
)
#: the shapes of ``Case.reference`` by name (scaled to the spec's reference, robustness.py)
REFERENCE_SHAPES = ("sin3t", "step", "setpoint")

DEFAULT = (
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
DEPLOY = (
    *(Case(f"delay{d}", delay=d) for d in (1, 2, 8, 16)),
    Case("h10+delay1", sample_time=0.010, delay=1),
    *(Case(f"lag{ms}ms", lag=ms / 1000) for ms in (2, 5, 10, 20)),
    Case("adc16", adc_bits=16),
    Case("adc12", adc_bits=12),
    Case("coloured1e-2", noise_box=1e-2, noise_hz=5.0),
    Case("undeclared1e-3", noise_box=1e-3),
    Case("undeclared1e-2", noise_box=1e-2),
    Case("bias", bias=0.01),
    Case("gain-drift", gain_drift=0.5),
    Case("gain-step", gain_step=-0.4),
    *(Case(f"ref-{shape}", reference=shape) for shape in REFERENCE_SHAPES),
    Case("jitter", jitter=0.5),
)
PRESETS: dict[str, Case] = {c.name: c for c in (*DEFAULT, *DEPLOY)}
DEFAULT_CASES = tuple(c.name for c in DEFAULT)
DEPLOY_CASES = tuple(c.name for c in DEPLOY)
#: names that stand for several cases on the command line (``--cases deploy``)
GROUPS = {"default": DEFAULT_CASES, "deploy": DEPLOY_CASES, "all": (*DEFAULT_CASES, *DEPLOY_CASES)}


@dataclass(frozen=True)
class Settings:
    """The ``robustness:`` section: ``window`` (late metrics over [window, t_final]; capped at
    t_final / 2), ``plant_step`` (RK4 step of the plant; None: min(h, 1 ms)), ``seed`` (noise),
    ``t_final`` (None: the simulation's), ``cases``."""

    window: float = 10.0
    plant_step: float | None = None
    seed: int = 0
    t_final: float | None = None
    cases: tuple[Case, ...] = DEFAULT
