"""(A2) controllability on the operating box (contract section 1): each g_i = d f_i / d x_(i+1)
finite, of one sign and away from zero on the box, sampled at random points and the corners."""

from __future__ import annotations

import casadi as ca
import numpy as np

from fxtgen.analysis.structure import Structure
from fxtgen.errors import SpecError
from fxtgen.model.problem import Spec

G_MIN = 1e-6  # |g_i| below this share of its largest |g_i| on the box: controllability lost
BOX_SAMPLES = 4096


def sample_box(lo: np.ndarray, hi: np.ndarray, count: int) -> np.ndarray:
    """``count`` uniform points of the box [lo, hi] (seeded) and its corners, one per row."""
    rng = np.random.default_rng(0)
    pts = lo + (hi - lo) * rng.random((count, lo.size))
    corners = np.array(np.meshgrid(*[[a, b] for a, b in zip(lo, hi, strict=True)]))
    return np.vstack([pts, corners.reshape(lo.size, -1).T])


def slopes(spec: Spec, st: Structure) -> list[tuple[float, float]]:
    """(min, max) of g_i over the box for i = 1..n; a spec error where (A2) fails."""
    return [_slope_range(spec, st, i) for i in range(1, len(st.states) + 1)]


def _slope_range(spec: Spec, st: Structure, i: int) -> tuple[float, float]:
    """(min, max) of g_i on the box of its arguments x_1..x_i, x_(i+1)."""
    f_sx, nx, state = st.sx[i - 1], st.nexts[i - 1], st.states[i - 1]
    g = ca.jacobian(f_sx, st.syms[nx])
    where = spec.place(f"dynamics.{state}")
    name = f"g_{i} = d f_{i}/d {nx}"
    if g.is_zero():
        raise SpecError(
            where,
            f"{name} is identically zero: {nx} does not enter d{state}/dt, so the chain breaks",
        )
    args = list(st.states[:i]) + [nx]
    arg_box = np.array([st.operating[a] for a in args])
    pts = sample_box(arg_box[:, 0], arg_box[:, 1], BOX_SAMPLES)
    gf = ca.Function("g", [ca.vertcat(*[st.syms[a] for a in args])], [g])
    vals = np.asarray(gf.map(pts.shape[0])(pts.T)).ravel()
    lo_k, hi_k = int(np.argmin(vals)), int(np.argmax(vals))

    def at(k: int) -> str:
        return "(" + ", ".join(f"{a}={v:.3g}" for a, v in zip(args, pts[k], strict=True)) + ")"

    if not np.all(np.isfinite(vals)):
        raise SpecError(where, f"{name} is not finite at {at(int(np.argmax(~np.isfinite(vals))))}")
    if vals[lo_k] < 0 < vals[hi_k]:
        raise SpecError(
            where,
            f"{name} changes sign on the box: {vals[lo_k]:.3g} "
            f"at {at(lo_k)} and {vals[hi_k]:.3g} at {at(hi_k)}; the contract "
            "needs one sign (shrink the box or change the model)",
        )
    k_min = int(np.argmin(np.abs(vals)))
    g_scale = float(np.max(np.abs(vals)))  # g_i has units: f_i's over x_(i+1)'s
    if abs(vals[k_min]) < G_MIN * g_scale:
        raise SpecError(
            where,
            f"|g_{i}| = |d f_{i}/d {nx}| = {abs(vals[k_min]):.3g} < {G_MIN:g} x its "
            f"largest {g_scale:.3g} on the box, at {at(k_min)}: controllability is lost there",
        )
    return float(vals[lo_k]), float(vals[hi_k])
