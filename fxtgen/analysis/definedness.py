"""Where a spec's expressions are defined (contract A2, A3).

`fxtgen check` used to look at the model only through CasADi, which simplifies what it parses
(``0*sqrt(x2 - 2)`` becomes 0) and only at x(0). Here the parsed trees themselves are evaluated
with the numpy evaluator of the reference (:func:`fxtgen.reference.compile_expr`) on points of
the whole operating box: every f_i, every Jacobian entry d f_i / d x_j (symbolic, by
:func:`fxtgen.reference.diff`), the true plant over [0, t_final]; the reference y_d and its
derivatives up to the order the chain differentiates it, and the kinks of abs, sign, min and max
in y_d. What is not finite is refused, naming the equation and a point.
"""

from __future__ import annotations

import math

import numpy as np

from fxtgen import progress
from fxtgen.errors import SpecError
from fxtgen.model.expr import NONSMOOTH, Binary, Call, Expr, Neg, Num, Var, names, to_text
from fxtgen.model.problem import Where
from fxtgen.numeric.expressions import VALUE_FUNCTIONS, Numbers, compile_expr, diff, eval_expr
from fxtgen.numeric.series import Series

#: Random points of the box per check, besides the special ones (corners, 0, +-1, x(0)).
SAMPLES = 2048
#: Times in [0, t_final] at which the reference is checked.
TIMES = 257

#: The numpy evaluator on arrays of points (min and max elementwise).
ARRAYS = Numbers(
    {**VALUE_FUNCTIONS, "min": np.minimum, "max": np.maximum},
    lambda u, a: np.power(u, a),
    lambda v, like: v,
)


def evaluate(e: Expr, env: dict[str, np.ndarray]) -> np.ndarray:
    """Values of ``e`` at the points ``env`` (name -> array, all of one length)."""
    size = len(next(iter(env.values()))) if env else 1
    with np.errstate(all="ignore"):
        value = compile_expr(e, ARRAYS)(env)
    return np.broadcast_to(np.asarray(value, dtype=float), (size,))


def box_points(
    ranges: dict[str, tuple[float, float]], x0: dict[str, float], seed: int = 0
) -> dict[str, np.ndarray]:
    """Points of the box: x(0), the corners, and random points whose coordinates are, each with
    probability 1/2, one of the special values lo, hi, midpoint, 0, +-1, +-1/2 (where inside)."""
    rng = np.random.default_rng(seed)
    names = list(ranges)
    lo = np.array([ranges[n][0] for n in names])
    hi = np.array([ranges[n][1] for n in names])
    pts = lo + (hi - lo) * rng.random((SAMPLES, len(names)))
    for j in range(len(names)):
        special = np.array(
            [
                v
                for v in (lo[j], hi[j], (lo[j] + hi[j]) / 2, 0.0, 1.0, -1.0, 0.5, -0.5)
                if lo[j] <= v <= hi[j]
            ]
        )
        pick = rng.random(SAMPLES) < 0.5
        pts[pick, j] = special[rng.integers(0, special.size, int(pick.sum()))]
    k = min(len(names), 10)
    corners = np.array(np.meshgrid(*[[lo[j], hi[j]] for j in range(k)])).reshape(k, -1).T
    corners = np.hstack([corners, np.tile((lo[k:] + hi[k:]) / 2, (corners.shape[0], 1))])
    start = np.array([[x0.get(n, (ranges[n][0] + ranges[n][1]) / 2) for n in names]])
    pts = np.vstack([start, corners, pts])
    return {n: pts[:, j] for j, n in enumerate(names)}


def point_text(env: dict[str, np.ndarray], k: int, names: list[str]) -> str:
    return "(" + ", ".join(f"{n}={env[n][k]:.6g}" for n in names) + ")"


def _first_bad(values: np.ndarray) -> int | None:
    bad = np.flatnonzero(~np.isfinite(values))
    return int(bad[0]) if bad.size else None


def check_model(
    equations: list[tuple[Where, str, Expr]], env: dict[str, np.ndarray], start: str = "x(0)"
) -> None:
    """Every (place, label, f) finite with finite first derivatives at every point of ``env``
    (point 0 is named ``start``); SpecError at the place otherwise."""
    for where, label, f in equations:
        used = [n for n in env if n in names(f)]
        checks = [(f"{label} = {_short(f)}", f)]
        checks += [(f"d{label}/d{n}", diff(f, n)) for n in used]
        for what, e in checks:
            k = _first_bad(evaluate(e, env))
            if k is None:
                continue
            at = f"at {start} = " if k == 0 else "on the box, at "
            value = evaluate(e, {n: env[n][k : k + 1] for n in env})[0]
            raise SpecError(
                where,
                f"{what} is {value:g} {at}{point_text(env, k, used)}: the "
                "model must be finite, with finite derivatives, on the whole "
                "box",
            )


def check_reference(reference: Expr, t_final: float, order: int, where: Where) -> None:
    """y_d smooth on [0, t_final]: no kink of abs/sign/min/max, and y_d .. y_d^(order) (Taylor
    series of the reference's evaluator) finite there."""
    times = np.linspace(0.0, t_final, TIMES)
    for call in _nonsmooth(reference):
        arg = (
            call.args[0] if call.fn in ("abs", "sign") else Binary("-", call.args[0], call.args[1])
        )
        s = evaluate(arg, {"t": times})
        flips = np.flatnonzero((np.sign(s[:-1]) != np.sign(s[1:])) | (s[:-1] == 0))
        if flips.size:
            t_kink = times[flips[0] + (0 if s[flips[0]] == 0 else 1)]
            raise SpecError(
                where,
                f"y_d is not smooth: {call.fn}({_short(arg)}) has a kink "
                f"near t = {t_kink:.4g} s, and the chain needs y_d and its "
                f"first {order} derivatives continuous (contract A3)",
            )
    for t in times:
        with np.errstate(all="ignore"):
            d = eval_expr(reference, {"t": Series.variable(float(t), order + 1)}).derivatives()
        bad = np.flatnonzero(~np.isfinite(d[: order + 1]))
        if bad.size:
            j = int(bad[0])
            what = "y_d" if j == 0 else f"y_d^({j})" if j > 2 else "y_d" + "'" * j
            raise SpecError(
                where,
                f"{what}(t) is {d[j]:g} at t = {t:.4g} s: the chain needs "
                f"y_d and its first {order} derivatives finite on "
                f"[0, {t_final:g}] s",
            )


def _short(e: Expr, limit: int = 60) -> str:
    text = to_text(e)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _nonsmooth(e: Expr) -> list[Call]:
    """Every call of abs, sign, min or max in ``e`` (outermost first)."""
    if isinstance(e, (Var, Num)):
        return []
    if isinstance(e, Neg):
        return _nonsmooth(e.operand)
    if isinstance(e, Binary):
        return _nonsmooth(e.left) + _nonsmooth(e.right)
    own = [e] if e.fn in NONSMOOTH else []
    return own + [c for a in e.args for c in _nonsmooth(a)]


#: Points of the chain check (`check_chain`).
CHAIN_POINTS = 96


def check_chain(law, ranges: dict[str, tuple[float, float]], where) -> None:
    """The chain's quantities z_i, alpha_i (built from f_1..f_i and their derivatives) and the
    control finite wherever the earlier errors are admissible, on points of the box (t in
    [0, t_final], theta_i in [0, 1]); SpecError at ``where(step)`` naming the point."""
    ch = law.chain
    rng = np.random.default_rng(1)
    x0 = dict(zip(ch.chain_states, [*ch.initial_state, ch.u0], strict=False))
    env = box_points({s: ranges[s] for s in ch.chain_states}, x0, seed=1)
    kb = np.array([s.kb for s in ch.steps])
    count = min(CHAIN_POINTS, env[ch.chain_states[0]].size)
    for k in progress.bar(range(count), "check: the chain on the box", unit="point"):
        t = 0.0 if k == 0 else float(rng.uniform(0.0, ch.t_final))
        X = np.array([env[s][k] for s in ch.chain_states])
        theta = np.zeros(ch.N) if k == 0 else rng.uniform(0.0, 1.0, ch.N)
        yd = rng.uniform(-1.0, 1.0, ch.N + 1) if ch.reference is None else None
        filt = np.zeros(2 * (ch.N - 1)) if ch.compensation == "filter" else None
        with np.errstate(all="ignore"):
            ev = law.evaluate(t, X, theta, yd=yd, filt=filt)
        if "z" not in ev:
            continue
        z, alpha = np.asarray(ev["z"], float), np.asarray(ev["alpha"], float)
        for i in range(ch.N):
            if not (math.isfinite(z[i]) and math.isfinite(alpha[i])):
                at = ", ".join(f"{s}={v:.6g}" for s, v in zip(ch.chain_states, X, strict=True))
                raise SpecError(
                    where(i + 1),
                    f"the chain is not finite at t = {t:.4g} s, "
                    f"({at}): z_{i + 1} = {z[i]:g}, alpha_{i + 1} = "
                    f"{alpha[i]:g} (alpha_{i + 1} differentiates "
                    f"f_1..f_{min(i + 1, ch.n)}; one of them is not "
                    "smooth enough there)",
                )
            if not abs(z[i]) < kb[i]:
                break
