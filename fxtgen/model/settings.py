"""The spec's settings sections as typed values (docs/spec.md): one dataclass per section.

:mod:`fxtgen.spec.load` validates every value once, fills the defaults of its schema and builds
these; the stages after it read attributes (``spec.controller.sample_time``), never string keys.
Per-step gains (``k``, ``kb``, ...) are one value or a tuple of one value per step; words the
schema admits (``kb: auto``, ``theta_max: none``, ``fallback: hold``) stay words. Pure Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: a per-step setting: one number for every step, or one per step
Gain = float | tuple[float, ...]
#: a per-step setting that also admits a word (``auto``, ``none``)
GainOrWord = float | str | tuple[float | str, ...]


@dataclass(frozen=True)
class ControllerSettings:
    """The ``controller:`` section, flattened (``nn.nodes`` -> ``nodes``, ``newton.tol`` ->
    ``newton_tol``, ``blf.k`` -> ``blf_k``, ``input`` -> ``input_mode``; docs/spec.md)."""

    law: str
    p: float
    q: float
    k: Gain
    kp: Gain
    kq: Gain
    kb: GainOrWord  # kb_i of eq. 4, or auto
    kb_floor: float | str  # the smallest kb_i of kb: auto, or auto (0.1 box widths)
    kb_box: float
    kb_ratio: float
    coupling: str  # exact | paper
    compensation: str  # model | none | filter
    robust: str  # tanh | young | sign
    nonsingular_eps: float | None  # None: `nonsingular: none`
    nodes: int | tuple[int, ...]
    width: Gain
    centres: tuple[tuple[float, ...], ...] | None
    mu: Gain
    rho_p: Gain
    rho_q: Gain
    eps: Gain
    a: Gain
    ramp: float
    theta0: Gain
    input_mode: str  # auto | extend | invert
    sample_time: float
    u0: float
    newton_max_iter: int
    newton_tol: float
    filter_omega: float
    filter_damping: float
    quad_nodes: int
    fallback: float | str  # clipping margin delta, or hold
    blf_k: GainOrWord  # k_i of law blf, or auto
    transition: float | str  # smooth start duration T, or auto
    transition_match: str  # derivatives | value: what the smooth start matches at t0
    theta_max: GainOrWord  # projection bound, or none
    flow: str  # compensated | nominal
    gains: str  # auto | spec
    k_rate: float


@dataclass(frozen=True)
class SimulationSettings:
    """The ``simulation:`` section."""

    t_final: float
    mode: str  # sampled | continuous


@dataclass(frozen=True)
class ActuatorSettings:
    """The ``actuator:`` section: |u| <= max, |du/dt| <= rate (None: no limit)."""

    max: float | None = None
    rate: float | None = None
    lag: float | None = None  # first-order lag time constant (s), the loop-gain budget's
    delay: float | None = None  # dead time (s), the loop-gain budget's


@dataclass(frozen=True)
class SensorSettings:
    """The ``sensors:`` section: the std of each measured state (None: exact measurements;
    a section whose sigmas are all 0 reads as None)."""

    noise: tuple[float, ...] | None = None
    resolution: tuple[float, ...] | None = None  # quantum of each measured state (budget)
    delay: float | None = None  # sensor and compute dead time (s), the loop-gain budget's


@dataclass(frozen=True)
class Distribution:
    """One varied quantity's law; ``text`` is how it was written (canonical form)."""

    kind: str  # constant | uniform | normal | around
    args: tuple[float, ...]
    text: str

    def support(self, nominal: float) -> tuple[float, float]:
        a = self.args
        if self.kind == "constant":
            return a[0], a[0]
        if self.kind == "uniform":
            return a[0], a[1]
        if self.kind == "around":
            return nominal - a[0], nominal + a[0]
        return (a[2], a[3]) if len(a) == 4 else (-math.inf, math.inf)

    def value(self, r: np.ndarray, nominal: float) -> np.ndarray:
        """The quantity at uniform draws r in [0, 1) (inverse CDF; scipy imported by the
        normal laws only)."""
        a, r = self.args, np.asarray(r, dtype=float)
        if self.kind == "constant":
            return np.full(r.shape, a[0])
        if self.kind == "uniform":
            return a[0] + (a[1] - a[0]) * r
        if self.kind == "around":
            return nominal - a[0] + 2 * a[0] * r
        if len(a) == 2:
            from scipy import special

            return np.asarray(a[0] + a[1] * special.ndtri(np.maximum(r, 1e-300)))
        from scipy import stats

        lo, hi = (a[2] - a[0]) / a[1], (a[3] - a[0]) / a[1]
        return np.clip(stats.truncnorm.ppf(r, lo, hi, loc=a[0], scale=a[1]), a[2], a[3])


@dataclass(frozen=True)
class CampaignSettings:
    """The ``campaign:`` section (docs/campaign.md); the schema's defaults when absent."""

    samples: int
    seed: int
    t_final: float | None  # None: the simulation's
    model: str  # true | nominal
    substeps: int
    chunk: int | None  # None: chosen from samples and workers
    vary: dict[str, Distribution] = field(default_factory=dict)
