"""A simulated closed-loop run: the arrays every report, plot and CSV is made from."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class RunContext:
    """What a figure or a warning says about a run besides its samples: the law family, which
    plant was simulated, the spec's `units:`, the chain's input name (x_(n+1) under
    `extend`), the smooth start's duration T, each step's cap of theta_i (inf: none) and
    `actuator.max` (None: none)."""

    law: str = ""
    plant: str = ""  # "true plant" | "nominal model" | ""
    units: dict[str, str] = field(default_factory=dict)
    input: str = "u"
    transition: float = 0.0
    theta_cap: tuple[float, ...] = ()
    u_max: float | None = None


@dataclass
class Trajectory:
    """Samples of one closed-loop run (row k is time t[k]).

    ``x`` holds the plant states, ``u`` the applied input, ``z``/``zeta``/``theta`` the chain's
    error, homeomorphism (eq. 5) and adaptive-parameter values per step. ``message`` is None
    for a run that reached t_final, otherwise why and when it stopped early. ``status`` is the
    controller's return code per sample (nonzero only in a run that holds through faults).
    """

    name: str
    state_names: tuple[str, ...]
    t: np.ndarray  # (K,)
    x: np.ndarray  # (K, n)
    u: np.ndarray  # (K,)
    yd: np.ndarray  # (K,)
    z: np.ndarray  # (K, N)
    zeta: np.ndarray  # (K, N)
    theta: np.ndarray  # (K, N)
    kb: np.ndarray  # (N,)
    settle_eps: float  # threshold on max_i |zeta_i| for the measured settling time
    bounds: dict[str, float] = field(default_factory=dict)  # {"paper": T, "exact": T} (s)
    message: str | None = None
    status: np.ndarray | None = None  # (K,) controller status per sample (0 = OK), if recorded
    box: dict[str, tuple[float, float]] = field(default_factory=dict)  # spec box per state
    context: RunContext = field(default_factory=RunContext)

    @property
    def y(self) -> np.ndarray:
        return self.x[:, 0]

    @property
    def tracked(self) -> np.ndarray:
        """The reference the chain tracks, y - z_1: y_d blended from the plant's output over
        the smooth start (docs/control-law.md section 2), y_d itself after it (exact without
        sensor noise; with noise it is off by the noise on x_1)."""
        return self.x[:, 0] - self.z[:, 0]

    @property
    def N(self) -> int:
        return self.z.shape[1]
