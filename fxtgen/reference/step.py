"""The numpy side of a law family's hook (docs/control-law.md section 2, :mod:`fxtgen.laws`):
what the reference's chain hands a family at step i, and what the family answers."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fxtgen.model.problem import Step
from fxtgen.numeric.series import Series


@dataclass
class StepInput:
    """What the chain hands a law family at step i (docs section 2, fxtgen.laws)."""

    step: Step
    z: Series  # z_i = x_i - alpha_{i-1}
    features: dict[str, Series]  # x_1..x_N and yd, by name
    theta: float  # theta_i at the sample
    gbar: Callable[[], Series | float] | None  # secant slope of f_{i-1} in x_i; None at i = 1
    prev: Any  # the family's carry from step i-1, of the family's own type (None at i = 1)


@dataclass
class StepTerms:
    """A family's answer at step i: v_i with w_i = alpha_{i-1}' + v_i (alpha_i = v_i under
    compensation `none`), the reported zeta_i, theta_i' (0 when the family does not adapt), the
    values of r_i, c_i, nu_i for Evaluation, and what step i+1 gets as ``prev``."""

    v: Series
    zeta: Series
    theta_dot: float
    r: float
    c: float
    nu: float
    carry: Any  # of the family's own type
    #: the family's estimate of the model's error in x_i' (`flow: compensated`, docs section
    #: 3), added to x_i' = f_i in the Taylor method; None: the nominal flow
    estimate: Series | None = None
