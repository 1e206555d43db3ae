"""`fxtgen verify`: the generated C against the independent numpy reference.

Three families of checks: pointwise (random admissible augmented states inside the box),
closed loop over the first WINDOW seconds by default (the C simulator's loop replayed sample by
sample against the reference, :func:`_replayed`; where that does not apply, the same plant
integrator driven once by the C and once by the reference), and faults (NaN input, constraint
violation, Newton failure: the right code, a defined output, untouched internal states). The
reference evaluates the points and the replayed samples in batches
(:meth:`~fxtgen.reference.Reference.evaluate_batch`). Tolerances and their measurements:
docs/verification.md.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import replace
from typing import Any

import numpy as np

from fxtgen import progress
from fxtgen.codegen.loader import build_temporary
from fxtgen.derive.law import Law
from fxtgen.evaluate import rounding
from fxtgen.laws.fxt.gains import capped_update
from fxtgen.model import actuator
from fxtgen.model.problem import START_MAX_RATE, Spec
from fxtgen.reference import Reference, ReferenceController
from fxtgen.sim.closed_loop import buffered, plant_rk4, sample_count
from fxtgen.targets.sim import Engine

#: Tolerances per precision: (pointwise, closed-loop du relative, closed-loop dy); measurements
#: in docs/verification.md. Pointwise errors are mixed absolute/relative, |c - r| / (|r| + S_q)
#: with S_q the largest |r| of that quantity over the points (:func:`_pointwise`); 1000 points
#: in the box, worst of the three examples: double 4.8e-15 (1e-12 leaves 200x for plants with
#: more cancellation), float 5.3e-5 (robot_link's control). Closed-loop du is |du| / max(1, |u|).
#: Float closed loop, full t_final: dy 1e-2 against a worst 1.9e-3 (paper_example_a); du 1e3
#: against a worst 340 (paper_example_a after t = 16 s, where the true-plant loop chatters in
#: double too and a rounding-level state difference moves a |u| ~ 340 spike by one sample; it
#: is below 1e-2 over the first 5 s and 4e-2 elsewhere), so for float the du row only catches
#: a gross failure and dy and pointwise carry the accuracy claim.
TOLERANCES = {"double": (1e-12, 1e-8, 1e-8), "float": (1e-3, 1e3, 1e-2)}
#: (du, dy) of the closed loop on the nominal model, where nothing chatters, so that float gets
#: a real du check: float worst over 20 s 0.037 (paper_example_a, transient |u| ~ 460), dy
#: 1.8e-6. Double du 1e-5: once the nominal loop has converged, zeta_N is ~1e-12 and the
#: unpatched S_p(zeta_N) = |zeta_N|^p of the last step (nothing differentiates it, so it is not
#: patched) amplifies rounding-level differences by p |zeta_N|^(p-1) ~ 1e5: paper_example_a
#: 2.9e-6 from t = 1.61 s on while dy stays 8.7e-14; the other examples 3e-14.
NOMINAL_TOLERANCES = {"double": (1e-5, 1e-8), "float": (0.1, 1e-4)}
#: the C's floating type per precision: the ulp of the closed loops' conditioning probes
REAL = {"double": np.float64, "float": np.float32}
#: Pointwise (double) at a point above the fixed tolerance: the tolerance of each component is
#: FLOOR_K x its measured rounding floor (:func:`_floors`), never below the fixed tolerance and
#: never above FLOOR_CEILING; the floor's probes move every input by up to FLOOR_ULPS ulp,
#: FLOOR_RUNS times, at the FLOOR_POINTS worst points. Measured on three-mass (N = 6, the gains
#: before the loop-gain budget, 1000 points): 12 points above 1e-12, each error at most 2.1x its
#: floor (flexible joint, 300 points: 2, at most 3.7x); docs/verification.md.
FLOOR_K = 10.0
FLOOR_CEILING = 1e-9
FLOOR_ULPS = 2
FLOOR_RUNS = 3
#: at most this many points (the worst) are probed, so that a wrong C, above the fixed
#: tolerance everywhere, costs at most FLOOR_POINTS x (FLOOR_RUNS + 1) more evaluations
FLOOR_POINTS = 100
#: A controller with run-time parameters (`tunable:`) is verified again with every parameter at
#: PARAMETER_SHIFT x its default (1 / PARAMETER_SHIFT where that leaves its range): the C's
#: parameter block set by <name>_set_parameters, the reference's chain holding the same values.
PARAMETER_SHIFT = 1.25
#: Replayed closed loop (double): a sample above the fixed tolerance is judged against FLOOR_K x
#: how far the reference moves there when every input moves by up to LOOP_ULPS ulp (the ~16 ulp
#: by which C and reference differ in one evaluation: where zeta_N crosses zero, S_p turns a
#: difference delta into delta^p, so a smaller probe under-estimates it; paper example's nominal
#: loop over 20 s: 8 samples above 1e-8, the worst 1.4e-8 against a 2-ulp floor of 1.0e-9), at
#: most LOOP_CEILING
LOOP_ULPS = 16
LOOP_CEILING = 1e-6
#: Random draws per admissible point before the pointwise check gives up (and fails).
ATTEMPTS = 100
KEYS = ("control", "theta_dot", "filter_dot", "z", "zeta", "alpha")
#: default closed-loop seconds (or the spec's t_final if shorter): the transient, where every
#: example's worst C-vs-reference difference at the fixed tolerances lies (docs/verification.md);
#: verify(full=True) / --full: the spec's whole t_final
WINDOW = 1.0


def admissible_points(law: Law, count: int, seed: int = 0, starts: bool = False) -> list[dict]:
    """Random augmented states inside the box with |z_i| <= 0.85 kb_i (eq. 4; inside the fallback
    margin), built step by step: x_i uniform on the box's [lo_i, hi_i] intersected with alpha_{i-1}
    +- 0.85 kb_i (alpha_0 = y_d; a start whose intersection is empty is drawn again). States without
    a box entry (an extended input u) are bounded by the constraint alone. With ``starts`` and a
    smooth start, its (t0, c_0..c_(K-1), r) is drawn too (else the spec's): t0 up to 1.2 T before
    t (inside the blend and after it), each c_k uniform on +-kb_1, the rate r on
    [1, START_MAX_RATE] / T. Fewer than ``count`` when
    :data:`ATTEMPTS` draws per point do not find them."""
    ch = law.chain
    rng = np.random.default_rng(seed)
    box = [ch.box.get(name, (-math.inf, math.inf)) for name in ch.chain_states]
    ref = Reference(ch)
    t_final = ch.t_final
    pts: list[dict] = []
    for _ in range(ATTEMPTS * count):
        if len(pts) == count:
            break
        t = float(rng.uniform(0, t_final))
        theta = rng.uniform(0, 1, ch.N)
        yd = rng.uniform(-1, 1, ch.N + 1) if ch.reference is None else None
        filt = rng.uniform(-1, 1, 2 * (ch.N - 1)) if ch.compensation == "filter" else None
        start = (
            None
            if law.start is None or not starts
            else np.array(
                [
                    t - rng.uniform(0, 1.2 * ch.transition),
                    *rng.uniform(-1, 1, ch.start_order) * ch.steps[0].kb,
                    *rng.uniform(1, START_MAX_RATE, ch.start_size - ch.start_order - 1)
                    / ch.transition,
                ]
            )
        )  # the rate r (K > 1)
        X = np.zeros(ch.N)
        ok = True
        for i in range(1, ch.N + 1):
            alpha = (
                law.alpha_before(t, X, theta, yd, filt, i, start)
                if i > 1
                else float(yd[0])
                if yd is not None
                else ref.yd_derivatives(t, start)[0]
            )
            if alpha is None:
                ok = False
                break
            half = 0.85 * ch.steps[i - 1].kb
            lo, hi = max(box[i - 1][0], alpha - half), min(box[i - 1][1], alpha + half)
            if not lo < hi:
                ok = False
                break
            X[i - 1] = rng.uniform(lo, hi)
        if not ok:
            continue
        ev = law.evaluate(t, X, theta, yd=yd, filt=filt, start=start)
        if ev["status"] == 0 and np.all(np.abs(ev["z"]) <= 0.85 * law.kb):
            pts.append(
                {
                    "t": t,
                    "X": X.copy(),
                    "theta": theta,
                    "yd": yd,
                    "filt": filt,
                    "start": start,
                    "warm": ev["a"] * (1 + 0.01 * rng.standard_normal(ev["a"].size)),
                }
            )
    return pts


def _pointwise(law, binding, ref: Reference, points: int, tol: float, floors: bool = False) -> dict:
    """The C's output kernel (after its Newton solves) against the reference at every point.

    Error of component j of quantity q at a point: |c - r| / (|r| + S_q), S_q = max over all
    points of |r| of that quantity (its scale on the box): relative where |r| is large, and
    absolute (relative to the quantity's own scale) where it crosses zero, since a rounding
    error is relative to the magnitudes the value is computed from, not to the value itself.
    With ``floors`` (double), a component above ``tol`` is judged against its measured rounding
    floor instead (:func:`_floors`). The row names the worst component, its point and the
    magnitudes."""
    ctrl = binding.Controller()
    pts = admissible_points(law, points, starts=True)
    short = (
        ""
        if len(pts) == points
        else f"; FAILED to find {points} admissible points in {ATTEMPTS * points} draws (found "
        f"{len(pts)}, {100 * len(pts) / (ATTEMPTS * points):.2g} % of the draws: some alpha_i "
        "leaves the box of x_(i+1) over most of |z| <= 0.85 kb; a smaller kb_i or a wider box "
        "makes the constraint set one the controller can hold)"
    )
    if not pts:
        return _point_row(points, 0, 0.0, tol, short[2:])
    pairs = []
    for pt, c, r in zip(pts, *_both(law, ctrl, ref, pts), strict=True):
        if c["status"] != r.status:
            return _point_row(
                points,
                len(pts),
                math.inf,
                tol,
                f"status C {c['status']} vs reference {r.status} at {_where(pt)}{short}",
            )
        pairs.append(_quantities(c, r))
    scale = {key: _scale([p[key][1] for p in pairs]) for key in KEYS}
    errors = [{key: mixed_errors(cv, rv, scale[key]) for key, (cv, rv) in p.items()} for p in pairs]
    worst_at = [max(float(np.max(v, initial=0.0)) for v in e.values()) for e in errors]
    over = sorted((k for k, w in enumerate(worst_at) if w > tol), key=lambda k: -worst_at[k])
    over = over[:FLOOR_POINTS]
    limits = [dict.fromkeys(KEYS, tol) for _ in pts]
    note = ""
    if floors and over:
        for k, lim in zip(
            over, _floors(law, ctrl, ref, [pts[k] for k in over], scale), strict=True
        ):
            limits[k] = {key: np.clip(FLOOR_K * f, tol, FLOOR_CEILING) for key, f in lim.items()}
        note = (
            f"; {sum(w > tol for w in worst_at)} of {len(pts)} points above {tol:g}, the worst "
            f"{len(over)} judged against {FLOOR_K:g}x "
            f"their measured rounding floor (at most {FLOOR_CEILING:g})"
        )
    worst, limit, detail = 0.0, tol, "every quantity equal"
    for pt, p, e, lim in zip(pts, pairs, errors, limits, strict=True):
        for key, (cv, rv) in p.items():
            if not rv.size:
                continue
            ratio = e[key] / lim[key]
            j = int(np.argmax(ratio))
            if ratio[j] > worst / limit:
                name = key if rv.size == 1 else f"{key}[{j + 1}]"
                worst, limit = float(e[key][j]), float(np.broadcast_to(lim[key], rv.shape)[j])
                detail = (
                    f"{name} (output kernel) at {_where(pt)}: C {cv[j]:.17g}, reference "
                    f"{rv[j]:.17g}, |diff| {abs(cv[j] - rv[j]):.3g}, scale of {key} on the "
                    f"box {scale[key]:.3g}"
                )
    return _point_row(points, len(pts), worst, limit, detail + note + short)


def _both(law, ctrl, ref: Reference, pts: list[dict]) -> tuple[list[dict], list]:
    """The C's and the reference's evaluations at the points (the same warm starts): the C one
    point at a time, the reference on all of them in one batch
    (:meth:`~fxtgen.reference.Reference.evaluate_batch`, the same as one at a time)."""
    cs = [
        ctrl.evaluate(_state(law, pt), pt["warm"])
        for pt in progress.bar(pts, "verify: pointwise", unit="point")
    ]

    def rows(key: str):
        return None if pts[0][key] is None else np.array([pt[key] for pt in pts])

    rs = ref.evaluate_batch(
        rows("t"),
        rows("X"),
        rows("theta"),
        yd=rows("yd"),
        filt=rows("filt"),
        warm=rows("warm"),
        start=rows("start"),
    )
    return cs, rs


def _quantities(c: dict, r) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {
        key: (
            np.atleast_1d(np.asarray(c[key], float)),
            np.atleast_1d(np.asarray(getattr(r, key), float)),
        )
        for key in KEYS
    }


def _floors(law, ctrl, ref: Reference, pts: list[dict], scale: dict) -> list[dict]:
    """The rounding floor of every output component at each point, in the mixed error's units:
    the largest of (1) the formula's own rounding in double, the kernels the C is printed from
    evaluated in double by CasADi (not the compiled C: a C that is off its formula is not
    measured against itself) against the same kernels in long double
    (:mod:`fxtgen.evaluate.rounding`), and how far the reference (2) and the C (3) move when
    every input (t, X, theta, y_d, the filter, the smooth start and Newton's warm starts) is
    moved by up to :data:`FLOOR_ULPS` ulp, :data:`FLOOR_RUNS` times: the conditioning both
    implementations share. docs/verification.md."""
    rng = np.random.default_rng(0)
    evs = [
        law.evaluate(
            pt["t"],
            pt["X"],
            pt["theta"],
            yd=pt["yd"],
            filt=pt["filt"],
            warm=pt["warm"],
            start=pt["start"],
        )
        for pt in pts
    ]
    states = np.array([_state(law, pt) for pt in pts])
    exact = rounding.exact(law, states, np.array([ev["a"] for ev in evs]))
    floors = [
        {
            key: np.abs(
                np.atleast_1d(np.asarray(ev[key], float))
                - np.atleast_1d(np.asarray(ld[key], float))
            )
            for key in KEYS
        }
        for ev, ld in zip(evs, exact, strict=True)
    ]
    bases = [_quantities(c, r) for c, r in zip(*_both(law, ctrl, ref, pts), strict=True)]
    for _ in range(FLOOR_RUNS):
        moved = [{k: None if v is None else _moved(rng, v) for k, v in pt.items()} for pt in pts]
        for floor, base, c, r in zip(floors, bases, *_both(law, ctrl, ref, moved), strict=True):
            if c["status"] != 0 or r.status != 0:
                continue
            for key, (cv, rv) in _quantities(c, r).items():
                floor[key] = np.maximum.reduce(
                    [floor[key], np.abs(cv - base[key][0]), np.abs(rv - base[key][1])]
                )
    return [
        {key: f / (np.abs(base[key][1]) + scale[key]) for key, f in floor.items()}
        for floor, base in zip(floors, bases, strict=True)
    ]


def _state(law, pt: dict) -> np.ndarray:
    return law.state_vector(pt["t"], pt["X"], pt["theta"], pt["yd"], pt["filt"], pt["start"])


def _moved(rng, v, ulps: int = FLOOR_ULPS):
    """``v`` with every entry moved by a random whole number of ulp in +-ulps."""
    a = np.asarray(v, float)
    moved = a * (1 + rng.integers(-ulps, ulps + 1, a.shape) * np.finfo(float).eps)
    return float(moved) if np.ndim(v) == 0 else moved


def _scale(values: list[np.ndarray]) -> float:
    """S_q: the largest finite |r| of one quantity over the points (0 if there is none; a
    non-finite r is then an error of its own, see :func:`mixed_errors`)."""
    flat = np.abs(np.concatenate([np.ravel(v) for v in values])) if values else np.zeros(0)
    flat = flat[np.isfinite(flat)]
    return float(np.max(flat)) if flat.size else 0.0


def mixed_errors(c: np.ndarray, r: np.ndarray, scale: float) -> np.ndarray:
    """|c - r| / (|r| + scale) per component; 0 where equal, inf where not finite or where a
    quantity that is zero at every point (scale 0) is not zero in the C."""
    diff = np.abs(c - r)
    with np.errstate(all="ignore"):
        e = np.where(diff == 0, 0.0, diff / (np.abs(r) + scale))
    return np.where(np.isnan(e), math.inf, e)


def horizon(chain, t_final: float | None = None, full: bool = False) -> float:
    """Closed-loop seconds: ``t_final`` if given, the spec's t_final if ``full``, else the
    first min(WINDOW, t_final) seconds."""
    if t_final is not None:
        return float(t_final)
    return chain.t_final if full else min(WINDOW, chain.t_final)


def _where(pt: dict) -> str:
    def vec(v) -> str:
        return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"

    start = "" if pt.get("start") is None else f", start={vec(pt['start'])}"
    return f"t={pt['t']:.6g}, X={vec(pt['X'])}, theta={vec(pt['theta'])}{start}"


def _point_row(points: int, found: int, worst: float, tol: float, detail: str) -> dict:
    return {
        "check": f"pointwise ({found} of {points} admissible points)",
        "max_error": worst,
        "tolerance": tol,
        "pass": bool(worst <= tol and found == points),
        "detail": detail,
    }


def _closed_loop(
    chain, first, second, t_final: float, x0_second=None
) -> tuple[float, float, int, str]:
    """Max |du| / max(1, |u|) and max |dy| between two controllers, each driving its own copy of
    the same plant integrator from the spec's x(0) (``x0_second`` for the second one), the
    number of samples compared and, where a loop stopped early, why."""
    h = chain.sample_time
    rk4 = buffered(plant_rk4(chain, h))
    xa = np.array(chain.initial_state, float)
    xb = np.array(x0_second if x0_second is not None else xa, float)
    du = dy = 0.0
    total = sample_count(chain, t_final) + 1
    for k in progress.bar(range(total), "verify: closed loop", unit="sample"):
        t = k * h
        yd = (
            np.array([math.sin(t + j * math.pi / 2) for j in range(chain.N + 1)])
            if chain.reference is None
            else None
        )
        ua, ub = first.step(t, xa, yd), second.step(t, xb, yd)
        if first.status != 0 or second.status != 0:
            if first.status != second.status:
                return (
                    math.inf,
                    math.inf,
                    k,
                    f"status {first.status} vs {second.status} at t = {t:.4g} s",
                )
            return du, dy, k, f"both stopped at t = {t:.4g} s with status {first.status}"
        du = max(du, abs(ua - ub) / max(1.0, abs(ub)))
        dy = max(dy, abs(xa[0] - xb[0]))
        xa, xb = rk4(t, xa, ua), rk4(t, xb, ub)
    return du, dy, total, ""


class _Replay:
    """The C's side of a closed loop run beforehand in the C closed-loop simulator, replayed
    sample by sample: its outputs and statuses (its plant is the same RK4 as
    :func:`_closed_loop`'s, to rounding: tests/evaluate/test_verify.py)."""

    def __init__(self, engine: Engine, model: str, seconds: float) -> None:
        sc = engine.scenarios(1, model)
        sc["t_final"] = seconds
        traj, m = engine.trajectory(sc[0])
        assert traj.status is not None  # the simulator records every sample's status
        self.u, self.codes, self.final = traj.u, traj.status, int(m["status"])
        self.k, self.status = 0, 0
        self.traj = traj

    def step(self, t, x, yd=None) -> float:
        k, self.k = self.k, self.k + 1
        if k < self.u.size:
            self.status = int(self.codes[k])
            return float(self.u[k])
        self.status = self.final  # the fault that stopped the C's run at this sample
        return math.nan


class _Jittered:
    """A controller that reads its measurement moved by one ulp of ``real`` (the C's floating
    type) every sample, alternately up and down: the rounding-level difference two correct
    implementations make in the errors z_i at every step (not only in x(0)), for the
    conditioning estimate of :func:`_loop_rows`."""

    def __init__(self, ctrl, real: type = np.float64) -> None:
        self.ctrl, self.k, self.real = ctrl, 0, real

    @property
    def status(self) -> int:
        return self.ctrl.status

    def step(self, t, x, yd=None) -> float:
        self.k += 1
        x = np.asarray(x, dtype=self.real)
        moved = np.nextafter(x, self.real(math.inf if self.k % 2 else -math.inf))
        return self.ctrl.step(t, moved.astype(float), yd)


def _replayed(ch, replay: _Replay, label: str, horizon: float) -> list[dict] | None:
    """The reference at every sample the C's closed loop recorded (t_k, x_k and the C's
    theta_k; the smooth start captured by the reference itself from (t_0, x_0); the warm starts
    the reference's own solutions at the sample before), three rows: |du| / max(1, |u|) of the
    C's output against the reference's (after the actuator limits from the C's previous
    output), |dtheta| / max(1, |theta|) of the C's theta_(k+1) against the reference's update
    of theta_k (forward Euler, caps, anti-windup), and |dy| of the C's x_1(t_(k+1)) against the
    plant's RK4 step from x_k under the reference's u. The reference runs on all samples in
    batches (:meth:`~fxtgen.reference.Reference.evaluate_batch`): its C side does not depend on
    it. A sample above the fixed tolerance is judged by :func:`_replay_floor`. None where the
    replay does not apply (an internal state the simulator does not record: extend's u, the
    command filter; or a C loop that did not run the whole horizon with status OK): the
    reference then runs its own loop."""
    total = sample_count(ch, horizon) + 1
    traj = replay.traj
    assert traj.status is not None  # the simulator records every sample's status
    if ch.extended or ch.compensation == "filter" or traj.u.size < total:
        return None
    if np.any(traj.status[:total] != 0):
        return None
    pts: dict[str, Any] = {
        "t": traj.t[:total],
        "X": traj.x[:total],
        "theta": traj.theta[:total],
    }
    uc = traj.u[:total]
    ref = Reference(ch)
    start = ref.start_at(float(pts["t"][0]), pts["X"][0])
    pts["start"] = None if start is None else np.tile(start, (total, 1))
    pts["warm"] = np.tile(np.asarray(ch.newton_start, float), (total, 1))
    evs = _batched(ref, pts)
    if ref.implicit:  # again from the solutions at the sample before, as the C starts Newton
        prev = pts["warm"][0]
        for k, ev in enumerate(evs):
            pts["warm"][k], prev = prev, ev.a if ev.complete else prev
        evs = _batched(ref, pts)
    if any(ev.status != 0 for ev in evs):
        return None  # the reference's own loop says where and why
    last = np.r_[0.0, uc[:-1]]  # the C's output before each sample
    u, theta = _outputs(ch, evs, pts["theta"], last)
    rk4 = buffered(plant_rk4(ch, ch.sample_time))
    x = pts["X"]
    errors = {
        "du": np.abs(uc - u) / np.maximum(1.0, np.abs(u)),
        "dtheta": np.r_[_relative(pts["theta"][1:], theta[:-1]), 0.0],
        "dy": np.r_[
            [abs(x[k + 1, 0] - rk4(pts["t"][k], x[k], u[k])[0]) for k in range(total - 1)], 0.0
        ],
    }
    # theta_(k+1) = theta_k + h theta_k' amplifies nothing: the pointwise tolerance
    tol_th, tol_du, tol_dy = TOLERANCES["double"]
    tols = {"du": tol_du, "dtheta": tol_th, "dy": tol_dy}
    limits = {key: np.full(total, tol) for key, tol in tols.items()}
    over = np.flatnonzero((errors["du"] > tol_du) | (errors["dtheta"] > tol_th))
    note = _replay_floor(ch, ref, pts, last[over], (u, theta), over, limits) if over.size else ""
    rows = []
    names = {
        "du": "max |du| / max(1, |u|)",
        "dtheta": "max |dtheta| / max(1, |theta|)",
        "dy": "max |dy|",
    }
    for key, e in errors.items():
        j = int(np.argmax(e / limits[key]))
        detail = (
            f"{total} of {total} samples compared over {horizon:g} s, the reference at the "
            f"C's recorded state and theta; worst at t = {pts['t'][j]:.4g} s{note}"
        )
        rows.append(_loop_row(label, names[key], float(e[j]), float(limits[key][j]), True, detail))
    return rows


def _replay_floor(
    ch,
    ref: Reference,
    pts: dict[str, Any],
    last: np.ndarray,
    outputs: tuple[np.ndarray, np.ndarray],
    over: np.ndarray,
    limits: dict[str, np.ndarray],
) -> str:
    """Raise the du and dtheta ``limits`` of the replayed samples ``over`` the fixed tolerance
    (du near a zero crossing of zeta_N, where S_p turns a rounding-level delta into delta^p) to
    FLOOR_K x how far the reference's ``outputs`` (u, theta) move there when its inputs
    ``pts`` move by up to LOOP_ULPS ulp (FLOOR_RUNS times), at most LOOP_CEILING; ``last``:
    the C's output before each of those samples. Returns the rows' note."""
    u, theta = outputs
    rng = np.random.default_rng(0)
    floor = {"du": np.zeros(over.size), "dtheta": np.zeros(over.size)}
    for _ in range(FLOOR_RUNS):
        moved: dict[str, Any] = {
            k: None if v is None else _moved(rng, v[over], LOOP_ULPS) for k, v in pts.items()
        }
        mu, mtheta = _outputs(ch, _batched(ref, moved), moved["theta"], last)
        floor["du"] = np.maximum(floor["du"], _relative(mu, u[over]))
        floor["dtheta"] = np.maximum(floor["dtheta"], _relative(mtheta, theta[over]))
    for key, f in floor.items():
        limits[key][over] = np.clip(FLOOR_K * f, limits[key][over], LOOP_CEILING)
    return (
        f"; {over.size} samples above the fixed tolerance judged against {FLOOR_K:g}x "
        f"how far the reference moves there when its inputs move by {LOOP_ULPS} ulp "
        f"(at most {LOOP_CEILING:g})"
    )


def _outputs(ch, evs: list, theta: np.ndarray, last: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reference controller's applied output and next theta at each evaluation (docs
    section 4, items 4 and 5), from theta and the previous output ``last`` given per sample."""
    h = ch.sample_time
    u, nxt = np.zeros(len(evs)), np.array(theta, dtype=float)
    for k, ev in enumerate(evs):
        u[k], saturated = actuator.sampled_output(ch, ev.control, float(last[k]))
        if ev.status == 0 and not saturated:
            nxt[k] = capped_update(ch.steps, theta[k], h * ev.theta_dot)
    return u, nxt


def _relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| / max(1, |b|), the largest over the last axis if there is one."""
    e = np.abs(a - b) / np.maximum(1.0, np.abs(b))
    return e.max(axis=-1) if e.ndim > 1 else e


#: samples of a replayed closed loop per batch of the reference (a progress step)
REPLAY_BATCH = 250


def _batched(ref: Reference, pts: dict) -> list:
    """The reference at the rows of ``pts`` (t, X, theta, warm, start), REPLAY_BATCH at a time."""
    out: list = []
    for lo in progress.bar(range(0, len(pts["t"]), REPLAY_BATCH), "verify: closed loop"):
        part: dict[str, Any] = {
            k: None if v is None else v[lo : lo + REPLAY_BATCH] for k, v in pts.items()
        }
        t, X, theta = part.pop("t"), part.pop("X"), part.pop("theta")
        out += ref.evaluate_batch(t, X, theta, **part)
    return out


def _loop_rows(
    law,
    c_side,
    probe,
    label: str,
    horizon: float,
    tdu: float,
    tdy: float,
    real: type = np.float64,
) -> list[dict]:
    """The C (``c_side``: a controller, or a :class:`_Replay` of the C simulator) against the
    reference in closed loop. Where that misses the fixed tolerance, the loop's own
    conditioning is measured (``probe()``, a new C controller of the precision under test,
    whose floating type is ``real``, against itself from x(0) moved by one ulp of ``real``, and
    with its measurement moved by one such ulp at every sample, a
    stronger perturbation than two implementations' rounding: the loop's amplification, which
    any correct implementation shares, measured where it is cheap, docs/verification.md); 10x
    the larger of the two is the floor of what any two
    correct implementations can agree to (each probe is one pattern of one-ulp differences,
    while C and reference differ by up to ~16 ulp per evaluation: paper example's nominal
    loop, where the smooth start leaves zeta_N ~ 1e-9 from t = 0 and the unpatched S_p(zeta_N)
    amplifies: C vs reference 1.4e-4 at zeta_N's zero crossings, 1 ulp per sample 7.7e-5;
    pointwise they agree to 3.5e-15). A
    loop that stops before ``horizon`` fails: what was not compared was not verified.

    A replay of the C simulator is judged sample by sample where it can be
    (:func:`_replayed`): no loop's conditioning enters, so the fixed double tolerances hold
    on both plants, and theta's update is a row of its own."""
    ch = law.chain
    total = sample_count(ch, horizon) + 1
    replayed = _replayed(ch, c_side, label, horizon) if isinstance(c_side, _Replay) else None
    if replayed is not None:
        return replayed
    du, dy, compared, stop = _closed_loop(ch, c_side, ReferenceController(ch), horizon)
    detail = f"{compared} of {total} samples compared over {horizon:g} s"
    if stop:
        detail += f"; FAILED to compare the rest: {stop}"
    if (du > tdu or dy > tdy) and math.isfinite(du):
        x0 = np.array(ch.initial_state, float)
        moved = x0.copy()
        moved[0] = float(np.nextafter(real(x0[0]), real(math.inf)))
        su, sy, _, _ = _closed_loop(ch, probe(), probe(), horizon, moved)
        ju, jy, _, _ = _closed_loop(ch, probe(), _Jittered(probe(), real), horizon)
        tdu, tdy = max(tdu, 10 * su, 10 * ju), max(tdy, 10 * sy, 10 * jy)
        detail += (
            f"; the loop is ill-conditioned here: the C ({np.dtype(real).name}) against itself "
            f"from x1(0) + 1 ulp differs by du {su:.3g}, dy {sy:.3g}, with its measurement "
            f"moved by 1 ulp every sample by du {ju:.3g}, dy {jy:.3g} (tolerance: 10x "
            "the larger)"
        )
    whole = compared == total
    return [
        _loop_row(label, "max |du| / max(1, |u|)", du, tdu, whole, detail),
        _loop_row(label, "max |dy|", dy, tdy, whole, detail),
    ]


def _loop_row(label: str, what: str, error: float, tol: float, whole: bool, detail: str) -> dict:
    return {
        "check": f"closed loop ({label}): {what}",
        "max_error": error,
        "tolerance": tol,
        "pass": bool(error <= tol and whole),
        "detail": detail,
    }


def _faults(law, binding, tol: float) -> list[dict]:
    """NaN input, constraint violation and Newton failure on a controller that has run."""
    ch = law.chain
    rows = []
    x0 = np.array(ch.initial_state, float)
    yd = np.zeros(ch.N + 1) if ch.reference is None else None

    def fresh():
        c = binding.Controller()
        for k in range(5):
            c.step(k * ch.sample_time, x0, yd) if yd is not None else c.step(k * ch.sample_time, x0)
        return c

    def attempt(name: str, expect: int, x, corrupt=None):
        c = fresh()
        if corrupt:
            corrupt(c)
        before = bytes(memoryview(c.state))
        last = c.last_u
        t = 5 * ch.sample_time
        u = c.step(t, x, yd) if yd is not None else c.step(t, x)
        after = bytes(memoryview(c.state))
        same = before[: -ctypes.sizeof(ctypes.c_int)] == after[: -ctypes.sizeof(ctypes.c_int)]
        ok = c.status == expect and u == last and math.isfinite(u) and same
        states = "untouched" if same else "CHANGED"
        rows.append(
            {
                "check": f"fault: {name}",
                "max_error": 0.0 if ok else 1.0,
                "tolerance": 0.0,
                "pass": bool(ok),
                "detail": f"status {binding.STATUS_NAMES.get(c.status)}, u = {u:.6g} "
                f"(last good {last:.6g}), states {states}",
            }
        )

    bad = x0.copy()
    bad[0] = math.nan
    attempt("NaN input", binding.NONFINITE, bad)
    out = x0.copy()
    ydv = 0.0 if yd is not None else float(_reference_value(ch, 5 * ch.sample_time))
    out[0] = ydv + 1.5 * ch.steps[0].kb
    if ch.fallback is None:
        attempt("state outside the constraint", binding.CONSTRAINT, out)
    else:
        rows.append(_fallback_row(ch, fresh(), out, yd, tol))
    if law.na:

        def corrupt(c):
            for j in range(law.na):
                c.state.a[j] = 1e300

        attempt("Newton cannot converge (warm start 1e300)", binding.NEWTON, x0, corrupt)
    return rows


def _fallback_row(ch, c, x, yd, tol: float) -> dict:
    """Outside the constraint: the C's fallback output (z_i/kb_i clipped, theta held) against
    the reference controller's after the same five samples from x(0)."""
    ref = ReferenceController(ch)
    x0 = np.array(ch.initial_state, float)
    for k in range(5):
        ref.step(k * ch.sample_time, x0, yd)
    t = 5 * ch.sample_time
    theta = c.theta
    u = c.step(t, x, yd) if yd is not None else c.step(t, x)
    ur = ref.step(t, x, yd)
    err = abs(u - ur) / max(1.0, abs(ur))
    ok = (
        c.status == ref.status == 2
        and math.isfinite(u)
        and err <= tol
        and np.array_equal(theta, c.theta)
    )
    return {
        "check": "fault: state outside the constraint (fallback output)",
        "max_error": err if c.status == ref.status == 2 and math.isfinite(u) else math.inf,
        "tolerance": tol,
        "pass": bool(ok),
        "detail": f"status {c.status} vs reference {ref.status}, u = {u:.6g} vs {ur:.6g}, "
        f"theta {'held' if np.array_equal(theta, c.theta) else 'CHANGED'}",
    }


def _reference_value(chain, t: float) -> float:
    return Reference(chain).yd_derivatives(t)[0]


def verify(
    law: Law,
    spec_file: str,
    precision: str = "double",
    points: int = 1000,
    t_final: float | None = None,
    full: bool = False,
    spec: Spec | None = None,
) -> list[dict]:
    """Build into a temporary directory, load the binding, run every check (closed loops over
    :func:`horizon` seconds). With ``spec``, a double build and a reference expression, the
    C's closed loops run in the C closed-loop simulator (:mod:`fxtgen.targets.sim`)."""
    tol_point, tol_du, tol_dy = TOLERANCES[precision]
    ch = law.chain
    binding = build_temporary(law, precision, spec_file)
    probe, real = binding.Controller, REAL[precision]
    engine = (
        Engine.build(law, spec, spec_file)
        if spec is not None and precision == "double" and ch.reference is not None
        else None
    )
    ref = Reference(ch)
    if points < 1:
        raise ValueError(f"points must be >= 1, not {points}")
    rows = [_pointwise(law, binding, ref, points, tol_point, floors=precision == "double")]
    seconds = horizon(ch, t_final, full)
    nominal = replace(ch, plant=ch.nominal)
    for label, chain, (tdu, tdy) in (
        ("true plant", ch, (tol_du, tol_dy)),
        ("nominal model", nominal, NOMINAL_TOLERANCES[precision]),
    ):
        if label == "nominal model" and ch.plant == ch.nominal:
            continue
        model = "nominal" if chain is nominal else "true"
        c_side = binding.Controller() if engine is None else _Replay(engine, model, seconds)
        rows += _loop_rows(replace(law, chain=chain), c_side, probe, label, seconds, tdu, tdy, real)
    if ch.tunables:
        rows += _moved_rows(law, binding, probe, points, seconds, precision)
    rows += _faults(law, binding, tol_point)
    return rows


def moved_parameters(chain) -> dict[str, float]:
    """Every run-time parameter moved by :data:`PARAMETER_SHIFT` (within its range)."""
    out = {}
    for t in chain.tunables:
        v = chain.parameter_value(t)
        out[t.name] = (
            v * PARAMETER_SHIFT if t.range.holds(v * PARAMETER_SHIFT) else v / PARAMETER_SHIFT
        )
    return out


class _Tuned:
    """A C controller whose run-time parameters are set after every reset."""

    def __init__(self, ctrl, values: dict[str, float]) -> None:
        self.ctrl = ctrl
        ctrl.set_parameters(values)

    @property
    def status(self) -> int:
        return self.ctrl.status

    def step(self, t, x, yd=None) -> float:
        return self.ctrl.step(t, x, yd)


def _moved_rows(law, binding, probe, points: int, seconds: float, precision: str) -> list[dict]:
    """Pointwise and the true plant's closed loop again, every run-time parameter moved
    (:func:`moved_parameters`): the reference evaluates the chain holding the moved values."""
    tol_point, tol_du, tol_dy = TOLERANCES[precision]
    values = moved_parameters(law.chain)
    moved = replace(law, chain=law.chain.with_parameters(values))
    label = f"run-time parameters at {PARAMETER_SHIFT:g} x their defaults"
    row = _pointwise(
        moved, binding, Reference(moved.chain), points, tol_point, precision == "double"
    )
    row["check"] = f"{row['check']}, {label}"
    return [row] + _loop_rows(
        moved,
        _Tuned(binding.Controller(), values),
        lambda: _Tuned(probe(), values),
        f"true plant, {label}",
        seconds,
        tol_du,
        tol_dy,
        REAL[precision],
    )


def json_rows(rows: list[dict]) -> list[dict]:
    """Rows with plain floats (an infinite error, from a status mismatch, becomes None)."""
    return [
        {
            **r,
            "max_error": float(r["max_error"]) if math.isfinite(r["max_error"]) else None,
            "tolerance": float(r["tolerance"]),
        }
        for r in rows
    ]


def format_table(rows: list[dict]) -> str:
    lines = [f"{'check':<52} {'max error':>11} {'tolerance':>10}  result"]
    for r in rows:
        lines.append(
            f"{r['check']:<52} {r['max_error']:>11.3g} {r['tolerance']:>10.3g}  "
            f"{'pass' if r['pass'] else 'FAIL'}  {r['detail']}"
        )
    return "\n".join(lines)
