"""Plain data describing a control problem: the parsed spec and the resolved chain.

``Spec`` is what a front end (YAML file or Python) produces: the user's words, unresolved.
``Chain`` is what :func:`fxtgen.analysis.analyze.analyze` makes of it: chain length N, input
handling,
one fully resolved :class:`Step` per backstepping step. Both hold only Python data and
:mod:`fxtgen.model.expr` trees, so the numpy reference can consume a ``Chain`` without CasADi.
Equation numbers refer to the paper (Entropy 2022, 24(5), 737); section numbers to
docs/control-law.md.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any

from fxtgen.model import scale, tunable
from fxtgen.model.expr import Expr, Num, substitute
from fxtgen.model.settings import (
    ActuatorSettings,
    CampaignSettings,
    ControllerSettings,
    SensorSettings,
    SimulationSettings,
)
from fxtgen.model.tunable import Range, Tunable

if TYPE_CHECKING:
    from fxtgen.model.cases import Settings

#: Controller settings that may be given per step (a scalar or one value per step).
PER_STEP_KEYS = (
    "k",
    "kp",
    "kq",
    "kb",
    "mu",
    "rho_p",
    "rho_q",
    "eps",
    "a",
    "theta0",
    "nodes",
    "width",
    "blf_k",
    "theta_max",
)


@dataclass(frozen=True)
class Where:
    """A place in a spec, for error messages: ``file:line:col: key``."""

    file: str = "<python>"
    line: int = 0
    col: int = 0
    key: str = ""

    def __str__(self) -> str:
        loc = f"{self.file}:{self.line}:{self.col}" if self.line else self.file
        return f"{loc}: {self.key}" if self.key else loc


@dataclass(frozen=True)
class Spec:
    """The user's problem statement, as written (see docs/spec.md)."""

    name: str
    states: tuple[str, ...]
    input: str
    parameters: dict[str, float]
    dynamics: tuple[Expr, ...]  # nominal model f_i, one per state (eq. 1)
    plant: tuple[Expr, ...] | None  # true plant for simulation (None: = dynamics)
    plant_parameters: dict[str, float]  # parameter overrides for the true plant
    reference: Expr | None  # y_d(t); None means `reference: input`
    initial_state: tuple[float, ...]
    box: dict[str, tuple[float, float]]  # operating box per state name (and optionally yd)
    controller: ControllerSettings  # the `controller:` section, validated, defaults filled
    simulation: SimulationSettings
    actuator: ActuatorSettings
    sensors: SensorSettings
    campaign: CampaignSettings  # the `campaign:` section (fxtgen campaign); defaults if absent
    source: str = "<python>"  # file the spec came from
    text_hash: str = ""  # sha256 of the spec text (or of its canonical dump)
    where: dict[str, Where] = field(default_factory=dict, compare=False)
    # where["dynamics.x2"], where["controller.kb"], ... : places for later error messages
    robustness: Settings | None = None  # the `robustness:` section (None: the defaults)
    units: dict[str, str] = field(default_factory=dict)  # `units:`: state or input -> unit
    # what the loop must hold (`constraints:`): x_1 a band b (|x_1 - y_d| < b), any state an
    # interval (lo, hi); mapped to kb by the analysis
    constraints: dict[str, float | tuple[float, float]] = field(default_factory=dict)
    # `tunable:`: spec key (k, kb, actuator.max, ..) -> the values its setter accepts
    tunable: dict[str, Range] = field(default_factory=dict)

    def place(self, key: str) -> Where:
        """Where ``key`` is written in the spec (the file alone, named ``key``, where not)."""
        return self.where.get(key, Where(self.source, key=key))


@dataclass(frozen=True)
class Step:
    """Everything step i of the chain needs (docs/control-law.md section 2)."""

    index: int  # i, 1-based
    state: str  # x_i (chain state name; under `extend` x_{n+1} is the input)
    next: str  # last argument of f_i: x_{i+1}, the input u, or "v" (extend)
    f: Expr  # f_i of the nominal model, parameters inlined
    affine: bool  # f_i affine in `next` (closed-form inversion)
    k: float  # k_i of the chain's law family (blf: controller.blf.k)
    kp: float
    kq: float
    kb: float
    mu: float
    rho_p: float
    rho_q: float
    eps: float  # tanh robust term smoothing
    a: float  # young robust term constant
    theta0: float
    width: float  # RBF width b_i
    features: tuple[str, ...]  # names of Z_i: chain states x_1..x_min(i,n) and "yd"
    grid: tuple[tuple[float, ...], ...] | None  # tensor-grid nodes per feature, or
    centres: tuple[tuple[float, ...], ...] | None  # an explicit list of centres
    robust: str  # tanh | young | sign
    patched: bool  # S_p, S_q patched near 0 at this step (section 4)
    theta_max: float | None = None  # smooth projection of theta_i onto [0, theta_max] (None: off)
    theta_cap: float | None = None  # `gains: auto`: theta_i clipped to it after each update
    noise: float | None = None  # sensors.noise: std of the measured z_i (section 4, noise)
    dead_zone: float | None = None  # delta_i: theta_i adapts only where |z_i| > delta_i (None: off)
    patch_eps: float | None = None  # S_p, S_q of zeta_i patched at this width (None: the chain's)


#: The per-step settings that are a plain number of each :class:`Step` (the rest: ``nodes``
#: sizes the grid, ``blf_k`` is the blf family's k, ``theta_max`` may be ``none``).
STEP_NUMBERS = tuple(f.name for f in fields(Step) if f.name in PER_STEP_KEYS and f.type == "float")


#: The smooth start's terms k >= 1, c_k (t - t0)^k, fade out together over T_d = 1 / r <= T
#: (docs/control-law.md section 2): the largest T_d in [T / START_MAX_RATE, T] (START_BISECTIONS
#: bisections of log T_d) with sum_k fade_peak(k) |c_k| T_d^k <= START_SHARE (kb_1 - |c_0|), the
#: room left by the offset c_0 (at least START_FLOOR kb_1), so that y_r stays within kb_1 of y_d.
START_SHARE = 0.5
START_FLOOR = 0.05
START_MAX_RATE = 20.0
START_BISECTIONS = 20


@functools.cache
def fade_peak(k: int) -> float:
    """max over [0, 1] of tau^k (1 - R(tau)), R the ramp's rise (docs/control-law.md section 2;
    0.279 for k = 1, 1/8 for k = 2): term k of the smooth start is at most |c_k| T_k^k fade_peak(k).
    On a grid of 4001 points (the maximum is smooth: relative error below 1e-6)."""

    def value(tau: float) -> float:
        e0, e1 = math.exp(-1.0 / tau), math.exp(-1.0 / (1.0 - tau))
        return tau**k * e1 / (e0 + e1)

    return max(value(j / 4000) for j in range(1, 4000))


@dataclass(frozen=True)
class Budget:
    """The loop the law is designed for (docs/spec.md `actuator`, `sensors`; docs/control-law.md
    section 4, loop-gain budget): dead time between the measurement and the input acting
    (compute, sensor and actuator delays), the actuator's first-order lag, the sensor quantum of
    each measured state; ``declared``: which of them the spec states (the rest are defaults);
    ``fineness``: how many times finer than the default (each box at 16 bit) the coarsest
    quantum is, the factor by which the robust terms may raise the loop gain beyond the
    default's (quantisation chatter is |du/dx| q / sqrt(12)); ``headroom``: how many times
    the law at theta = 0 leaves that chatter under its target at the default quantum, the
    further factor the robust terms may raise the loop gain by (docs/control-law.md section 4,
    loop-gain budget)."""

    delay: float  # s
    lag: float  # s
    resolution: tuple[float, ...]  # quantum of x_1..x_n as measured
    declared: tuple[str, ...] = ()
    fineness: float = 1.0  # min_j (box_j / 2^16) / resolution_j; 1 for the default
    headroom: float = 1.0  # in [1, ROOM_MAX] (fxtgen.laws.fxt.gains.chatter_room)

    def tau(self, h: float) -> float:
        """The loop's effective dead time: h / 2 of the zero-order hold, the delays, the lag."""
        return 0.5 * h + self.delay + self.lag


@dataclass(frozen=True)
class Chain:
    """A resolved backstepping chain, ready for derivation, reference and code generation."""

    name: str
    source: str
    spec_hash: str
    plant_states: tuple[str, ...]  # x_1..x_n as the user named them
    input: str  # u
    chain_states: tuple[str, ...]  # x_1..x_N (x_{n+1} = u under `extend`)
    mode: str  # affine | extend | invert
    steps: tuple[Step, ...]  # N steps
    p: float
    q: float
    coupling: str  # exact | paper
    compensation: str  # model | none | filter
    nonsingular_eps: float | None  # None: raw S_a (`nonsingular: none`)
    quad_nodes: int  # Gauss-Legendre nodes of the exact coupling
    ramp: float  # adaptation ramp duration, 0 = off
    reference: Expr | None  # y_d(t) or None for `reference: input`
    nominal: tuple[Expr, ...]  # f_1..f_n of the model, parameters inlined
    plant: tuple[Expr, ...]  # f_1..f_n of the true plant, parameters inlined
    initial_state: tuple[float, ...]  # x(0) of the plant (n values)
    u0: float  # initial input (state x_{n+1} under `extend`)
    sample_time: float
    t_final: float
    newton_max_iter: int
    newton_tol: float
    filter_omega: float
    filter_damping: float
    box: dict[str, tuple[float, float]]
    law: str = "fxt"  # law family (fxtgen.laws.FAMILIES)
    fallback: float | None = None  # clipping margin delta of the fallback, None: hold
    u_max: float | None = None  # actuator: |u| <= u_max (None: no limit)
    u_rate: float | None = None  # actuator: |du/dt| <= u_rate (None: no limit)
    transition: float = 0.0  # smooth start: blend duration T (0: off)
    transition_match: str = "derivatives"  # smooth start: derivatives | value (y only)
    transition_offset: tuple[float, ...] = ()  # c_0..c_(K-1) of the spec's initial state (the
    #                                        start `check` judges; the controller captures its own)
    noise: tuple[float, ...] | None = None  # sensors.noise: std of x_1..x_n as measured
    flow: str = "nominal"  # alpha' along: nominal | compensated (model plus
    #                                        the robust terms' estimate of its error)
    gains_auto: tuple[str, ...] = ()  # what `gains: auto` changed (fxtgen.laws.fxt.gains)
    units: dict[str, str] = field(default_factory=dict)  # the spec's `units:` (figures only)
    budget: Budget | None = None  # the loop-gain budget `gains: auto` designs to
    #: run-time parameters (`tunable:`): read by the kernels from the end of s, not folded
    tunables: tuple[Tunable, ...] = ()
    #: the tunable parameters of the model and the reference: their values (the steps' f_i and
    #: the reference keep their names; :meth:`fold` puts the values in)
    model_parameters: dict[str, float] = field(default_factory=dict)

    @property
    def N(self) -> int:
        return len(self.steps)

    def fold(self, e: Expr) -> Expr:
        """``e`` with the tunable model parameters (:attr:`model_parameters`) at their values."""
        if not self.model_parameters:
            return e
        return substitute(e, {k: Num(v) for k, v in self.model_parameters.items()})

    def parameter_value(self, t: Tunable) -> float:
        """The value of run-time parameter ``t`` in this chain."""
        if t.key in self.model_parameters:
            return self.model_parameters[t.key]
        if t.key in tunable.ACTUATOR:
            v = getattr(self, tunable.ACTUATOR[t.key][0])
            assert v is not None  # an actuator limit is tunable only when declared
            return float(v)
        return float(getattr(self.steps[t.step - 1], t.key))

    def parameter_values(self) -> list[float]:
        """The parameter block (`tunable:`) of this chain, in its order."""
        return [self.parameter_value(t) for t in self.tunables]

    def with_parameters(self, new: Mapping[str, float]) -> Chain:
        """This chain with the run-time parameters named in ``new`` (:attr:`Tunable.name`)
        set; a name that is not one of its parameters, or a value outside its range, is a
        ValueError."""
        known = {t.name: t for t in self.tunables}
        steps = list(self.steps)
        model = dict(self.model_parameters)
        fields: dict[str, Any] = {}
        for name, value in new.items():
            if name not in known:
                raise ValueError(
                    f"'{name}' is not a run-time parameter of {self.name}; they are: "
                    f"{', '.join(known) or 'none (the spec has no tunable: section)'}"
                )
            t = known[name]
            if not t.range.holds(float(value)):
                raise ValueError(f"{name} = {value!r} is outside its range {t.range}")
            if t.key in model:
                model[t.key] = float(value)
            elif t.key in tunable.ACTUATOR:
                fields[tunable.ACTUATOR[t.key][0]] = float(value)
            else:
                change: dict[str, Any] = {t.key: float(value)}
                steps[t.step - 1] = replace(steps[t.step - 1], **change)
        return replace(self, steps=tuple(steps), model_parameters=model, **fields)

    @property
    def n(self) -> int:
        return len(self.plant_states)

    @property
    def extended(self) -> bool:
        return self.mode == "extend"

    @property
    def start_order(self) -> int:
        """K, the Taylor coefficients of y - y_d the smooth start matches (docs/control-law.md
        section 2): y, y', .., y^(N-1) under compensation `model` (x_1's series along the nominal
        flow, a function of X), the value only otherwise; 0 without a smooth start."""
        if self.transition == 0.0:
            return 0
        return self.N if self.compensation == "model" and self.transition_match != "value" else 1

    def outside_first(self, x) -> bool:
        """True when x (the plant state measured) may not be the first sample after a reset:
        it would anchor the smooth start or prime the command filter, and some measured state
        is outside its box (docs/control-law.md section 4). NaN is not outside (the
        finiteness test reports it)."""
        if self.start_order == 0 and self.compensation != "filter":
            return False
        return any(
            float(v) < self.box[s][0] or float(v) > self.box[s][1]
            for s, v in zip(self.plant_states, x, strict=True)
            if s in self.box
        )

    @property
    def start_size(self) -> int:
        """Entries of the smooth start's state: (t0, c_0..c_(K-1)[, r]), r only for K > 1."""
        K = self.start_order
        return 0 if K == 0 else (2 if K == 1 else K + 2)

    @property
    def implicit_steps(self) -> tuple[int, ...]:
        """1-based indices of the steps whose virtual control needs a Newton solve."""
        if self.compensation == "none":
            return ()
        return tuple(s.index for s in self.steps if not s.affine)

    @property
    def newton_start(self) -> tuple[float, ...]:
        """Newton's start of each implicit step before there is a solution to warm-start from
        (after init, and at every point evaluation): the centre of the box of the step's
        unknown x_{i+1} (or u), where the spec's checks hold. 0 may lie outside that box, where
        the slope can vanish (a coil current of 0 A: d f/d i = 0) or f be undefined (sqrt of a
        level)."""
        return tuple(scale.of(self.box, self.steps[i - 1].next).centre for i in self.implicit_steps)
