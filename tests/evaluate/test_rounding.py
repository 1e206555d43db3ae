"""The long-double evaluation of the C's kernels (fxtgen.evaluate.rounding) against CasADi's
double evaluation and against a cancellation double cannot resolve; the pointwise row's derived
tolerance on a long chain: passes the true C, fails a C off by 1e-9."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from fxtgen.codegen.loader import build_temporary
from fxtgen.evaluate import rounding
from fxtgen.evaluate import verify as V
from fxtgen.pipeline import prepare
from fxtgen.reference import Reference

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def test_long_double_kernel_agrees_with_casadi_and_resolves_cancellation():
    x = ca.SX.sym("x", 4)
    expr = ca.vertcat(
        ca.sin(x[0]) * x[1] ** 2.5 / (1 + ca.exp(x[2])),
        ca.atanh(x[2] / 2) + ca.fmax(x[0], x[1]) * ca.sqrt(x[1]),
        ca.if_else(x[0] < x[1], ca.cos(x[2]), ca.tanh(x[0])),
        (x[3] + x[0]) * (x[3] - x[0]) - x[3] * x[3],
    )
    f = ca.Function("f", [x], [expr], {"cse": True})
    pts = np.array([[0.3, 1.7, -0.4, 1e8], [1.0, 0.2, 1.1, 0.0]])
    ld = rounding.run(f, [pts.T.astype(np.longdouble)])[0]
    dbl = np.array([np.asarray(f(p)).ravel() for p in pts]).T
    assert np.allclose(ld[:3].astype(float), dbl[:3], rtol=1e-15, atol=0)
    # -x_1^2 = -0.09 is lost in double beside 1e16 (its ulp 2); long double keeps it to 1e-3
    assert dbl[3, 1] == -1.0 and float(ld[3, 1]) == -1.0
    assert abs(dbl[3, 0] + 0.09) > 0.08 and abs(float(ld[3, 0]) + 0.09) < 1e-2


@pytest.mark.slow
def test_derived_pointwise_tolerance_on_a_long_chain(skewed):
    """three-mass (N = 6), its first 80 points against a fixed tolerance of 1e-15, below what
    double rounding delivers on this chain (17 points above it, up to 1.5e-15; with today's
    gains every point is below the real 1e-12): the fixed tolerance fails the true C, the
    measured floor passes it (each error at most 0.6x its floor), and a C whose control is
    off by 1e-9 relative still fails by more than 10x its tolerance."""
    spec = EXAMPLES / "three_mass.yaml"
    law = prepare(str(spec)).law
    binding = build_temporary(law, "double", spec.name)  # `fxtgen simulate`'s C (one compile)
    ref = Reference(law.chain)
    tol = 1e-15
    fixed = V._pointwise(law, binding, ref, 80, tol)
    assert not fixed["pass"], fixed
    good = V._pointwise(law, binding, ref, 80, tol, floors=True)
    assert good["pass"], good
    assert "judged against 10x their measured rounding floor" in good["detail"], good

    bad = V._pointwise(law, skewed(binding), ref, 80, tol, floors=True)
    assert not bad["pass"] and bad["max_error"] > 10 * bad["tolerance"], bad
