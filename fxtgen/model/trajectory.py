"""A simulated closed-loop run: the arrays every report, plot and CSV is made from."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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

    @property
    def y(self) -> np.ndarray:
        return self.x[:, 0]

    @property
    def N(self) -> int:
        return self.z.shape[1]
