"""Numbers, CSV and JSON made from a :class:`~fxtgen.model.trajectory.Trajectory`.

Everything here reads only the trajectory's arrays; nothing is re-simulated. Metrics are plain
Python values (float, int, bool, str, None, list, dict) so they go straight into JSON; a
non-finite number (a run that blew up) is reported as None rather than NaN/inf, which JSON
cannot hold.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from fxtgen.model import scale
from fxtgen.model.trajectory import Trajectory
from fxtgen.output import CSV, JSON, write_file
from fxtgen.version import __version__

#: the times T (s) for ``max_abs_error_after``: max |y - y_d| over t >= T
ERROR_AFTER_TIMES = (1.0, 2.0, 5.0, 10.0)
#: tolerance of the output settling time |y - y_d| < tol without a box of y (units of y); with
#: one, the default follows it (fxtgen.model.scale.output_tolerance)
OUTPUT_TOL = scale.OUTPUT_TOL_SHARE


# ---------------------------------------------------------------------------------------------
# metrics


def _float(v) -> float | None:
    """A plain float, or None for a non-finite / missing value."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _max_abs(a: np.ndarray) -> float | None:
    """max |a| as a plain float; None for no samples or if any sample is non-finite."""
    a = np.asarray(a, dtype=float)
    if a.size == 0:
        return None
    return _float(np.max(np.abs(a)))


def _2d(a) -> np.ndarray:
    """A float array with samples along axis 0 and one column per signal."""
    a = np.asarray(a, dtype=float)
    return a[:, None] if a.ndim == 1 else a


def settling_time(traj: Trajectory) -> float | None:
    """First sample time after which max_i |zeta_i| < ``traj.settle_eps`` for the rest of the run.

    Returns ``t[0]`` (0.0 for a run starting at 0) if it is below from the first sample, and
    None if the last sample is not below (never settles) or there are no samples. A non-finite
    zeta counts as not below. This is the definition of docs/control-law.md section 5 applied
    to the samples as they are: for a run that stopped early (``traj.message`` set) "the rest
    of the run" ends at the stop, see ``metrics``' ``settled_within_bound``.
    """
    t = np.asarray(traj.t, dtype=float)
    if t.size == 0:
        return None
    zeta = _2d(traj.zeta)
    if zeta.shape[1] == 0:
        return float(t[0])
    below = np.all(np.abs(zeta) < traj.settle_eps, axis=1)  # False for NaN
    if not below[-1]:
        return None
    bad = np.flatnonzero(~below)
    if bad.size == 0:
        return float(t[0])
    return float(t[bad[-1] + 1])


def output_tolerance(traj: Trajectory) -> float:
    """The default output tolerance of ``traj``: scale.output_tolerance of its box of y."""
    return scale.output_tolerance(traj.box, traj.state_names[0]) if traj.state_names else OUTPUT_TOL


def output_settling_time(traj: Trajectory, tol: float | None = None) -> float | None:
    """First sample time after which |y - y_d| < ``tol`` (default :func:`output_tolerance`)
    for the rest of the run (t[0] if from the start, None if the last sample is not below or
    there are no samples): what "settled" means for the output, unlike
    :func:`settling_time`, which is about every zeta_i."""
    tol = output_tolerance(traj) if tol is None else tol
    t = np.asarray(traj.t, dtype=float)
    if t.size == 0:
        return None
    below = np.abs(np.asarray(traj.y, float) - np.asarray(traj.yd, float)) < tol  # NaN: False
    if not below[-1]:
        return None
    bad = np.flatnonzero(~below)
    return float(t[0]) if bad.size == 0 else float(t[bad[-1] + 1])


def box_exits(traj: Trajectory) -> list[dict]:
    """The states that left the spec's box: name, box, first time outside, extreme value."""
    out = []
    x = _2d(traj.x)
    t = np.asarray(traj.t, dtype=float)
    for j, name in enumerate(traj.state_names):
        if name not in traj.box or j >= x.shape[1]:
            continue
        lo, hi = traj.box[name]
        outside = ~((x[:, j] >= lo) & (x[:, j] <= hi))
        if np.any(outside):
            k = int(np.argmax(outside))
            worst = x[outside, j]
            extreme = worst[np.argmax(np.abs(worst))] if np.all(np.isfinite(worst)) else math.nan
            out.append(
                {
                    "state": name,
                    "box": [float(lo), float(hi)],
                    "first_t": float(t[k]),
                    "extreme": _float(extreme),
                }
            )
    return out


def box_warnings(m: dict) -> list[str]:
    """One line per state of a :func:`metrics` dict that left the box."""
    return [
        f"{e['state']} left the box [{e['box'][0]:g}, {e['box'][1]:g}] at t = "
        f"{e['first_t']:.4g} s (extreme {_fmt(e['extreme'])}): the controller's feasibility "
        "and g_i checks (fxtgen check) covered the box only"
        for e in m.get("box_exits", [])
    ]


def max_abs_error_window(traj: Trajectory, t0: float, t1: float = math.inf) -> float | None:
    """max |y - y_d| over the samples with t0 <= t <= t1; None when there are none (or the
    error is non-finite there)."""
    t = np.asarray(traj.t, dtype=float)
    mask = (t >= t0) & (t <= t1)
    if not np.any(mask):
        return None
    e = np.asarray(traj.y, dtype=float)[mask] - np.asarray(traj.yd, dtype=float)[mask]
    return _max_abs(e)


#: input_activity's ``rms_u_hf``: the RMS of u's spectrum above this frequency (Hz)
HF_HZ = 2.0


def rms_above(u: np.ndarray, dt: float, hz: float) -> float:
    """RMS of the part of the uniformly sampled ``u`` above ``hz``: Parseval over the bins
    above hz of the FFT of (u - mean u) under a Hann window w (whose leakage falls as 1/f^3,
    so that a smooth u's slow motion does not count), normalised by mean(w^2):
    sqrt(sum c_k |V_k|^2 / (n^2 mean(w^2))), c_k = 2 (1 at Nyquist)."""
    n = u.size
    w = np.hanning(n)
    power = np.abs(np.fft.rfft((u - np.mean(u)) * w)) ** 2
    weight = np.full(power.size, 2.0)
    if n % 2 == 0:
        weight[-1] = 1.0
    above = np.fft.rfftfreq(n, d=dt) > hz
    return float(np.sqrt(np.sum(weight[above] * power[above]) / np.mean(w**2)) / n)


def input_activity(traj: Trajectory, t0: float) -> dict:
    """The applied input over the samples with t >= t0 (uniformly spaced): ``peak_abs_u``,
    ``tv_u_per_s`` (total variation sum |u_(k+1) - u_k| over the window's duration),
    ``freq_u_hz`` (dominant frequency: the largest non-DC bin of |FFT(u - mean u)|; 0 for a
    constant u) and ``rms_u_hf`` (RMS of u above :data:`HF_HZ`, :func:`rms_above`: chatter).
    Values are None when the window has fewer than three samples or u is non-finite there."""
    t = np.asarray(traj.t, dtype=float)
    u = np.asarray(traj.u, dtype=float).ravel()[t >= t0]
    t = t[t >= t0]
    out = {"peak_abs_u": _max_abs(u), "tv_u_per_s": None, "freq_u_hz": None, "rms_u_hf": None}
    if u.size < 3 or not np.all(np.isfinite(u)):
        return out
    dt = (t[-1] - t[0]) / (u.size - 1)
    out["tv_u_per_s"] = _float(np.sum(np.abs(np.diff(u))) / (t[-1] - t[0]))
    spectrum = np.abs(np.fft.rfft(u - np.mean(u)))
    freqs = np.fft.rfftfreq(u.size, d=dt)
    constant = np.all(u == u[0])
    out["freq_u_hz"] = 0.0 if constant else _float(freqs[1 + int(np.argmax(spectrum[1:]))])
    out["rms_u_hf"] = _float(rms_above(u, dt, HF_HZ))
    return out


def _settled_within(measured: float | None, bound, completed: bool) -> bool | None:
    """True/False whether the measured settling time is within ``bound``; None when it cannot
    be decided: the run stopped early (so "stays below" is unknown) or the bound is not a
    finite number."""
    try:
        b = _float(bound)
    except (TypeError, ValueError):
        b = None
    if b is None or not completed:
        return None
    return measured is not None and measured <= b


def metrics(traj: Trajectory, output_tol: float | None = None) -> dict:
    """The run's figures of merit as a JSON-ready dict (see module docstring).

    Keys: ``name``, ``settle_eps``, ``t_final`` (last sample time reached), ``completed``,
    ``message``, ``max_abs_error_after`` ({"1", "2", "5", "10"} -> max |y - y_d| over t >= T,
    None when the run ends before T), ``start_end`` (t0 + T of the smooth start; None
    without one) and ``max_abs_error_after_start`` (max |y - y_d| from then on; None without
    a start or when the run ends before it), ``max_z_over_kb`` (per step, max over time of
    |z_i|/kb_i), ``output_settling_time`` (|y - y_d| < ``output_tol`` from then on,
    :func:`output_settling_time`) with ``output_tol`` (default :func:`output_tolerance`),
    ``zeta_settling_time`` (every |zeta_i| < settle_eps from then on, :func:`settling_time`;
    also under its old key ``settling_time``), ``settling_bounds`` (``traj.bounds``: bounds on
    the zeta settling time), ``settled_within_bound`` (per bound: zeta settling time <= bound,
    None when the run stopped early or the bound is not finite), ``box_exits``
    (:func:`box_exits`), ``peak_abs_u``, ``peak_abs_u_after_1s``, ``u_chatter``
    (:func:`chatter_share`) and ``theta_at_cap`` (:func:`cap_shares`).
    """
    output_tol = output_tolerance(traj) if output_tol is None else output_tol
    t = np.asarray(traj.t, dtype=float)
    t_end = float(t[-1]) if t.size else None
    completed = traj.message is None
    err_after = {}
    for T in ERROR_AFTER_TIMES:
        key = f"{T:g}"
        err_after[key] = None if t_end is None or t_end < T else max_abs_error_window(traj, T)
    start_end = float(t[0]) + traj.context.transition if t.size else None
    after_start = None
    if traj.context.transition > 0.0 and start_end is not None and start_end <= (t_end or 0.0):
        after_start = max_abs_error_window(traj, start_end)
    z = _2d(traj.z)
    kb = np.asarray(traj.kb, dtype=float).ravel()
    z_over_kb = [_max_abs(z[:, i] / kb[i]) for i in range(z.shape[1])]
    ts = settling_time(traj)
    u = np.asarray(traj.u, dtype=float).ravel()
    return {
        "name": str(traj.name),
        "settle_eps": _float(traj.settle_eps),
        "t_final": _float(t_end),
        "completed": bool(completed),
        "message": None if traj.message is None else str(traj.message),
        "max_abs_error_after": err_after,
        "start_end": _float(start_end) if traj.context.transition > 0.0 else None,
        "max_abs_error_after_start": after_start,
        "max_z_over_kb": z_over_kb,
        "output_tol": float(output_tol),
        "output_settling_time": output_settling_time(traj, output_tol),
        "zeta_settling_time": ts,
        "settling_time": ts,
        "settling_bounds": {str(k): _float(v) for k, v in traj.bounds.items()},
        "settled_within_bound": {
            str(k): _settled_within(ts, v, completed) for k, v in traj.bounds.items()
        },
        "peak_abs_u": _max_abs(u),
        "peak_abs_u_after_1s": _max_abs(u[t >= 1.0]) if u.size else None,
        "box_exits": box_exits(traj),
        "u_chatter": chatter_share(traj),
        "theta_at_cap": cap_shares(traj),
    }


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def format_metrics(m: dict) -> str:
    """A short two-column table of a :func:`metrics` dict for the terminal."""
    rows: list[tuple[str, str]] = []
    if m.get("name"):
        rows.append(("run", str(m["name"])))
    rows.append(("t_final reached (s)", _fmt(m.get("t_final"))))
    rows.append(("completed", _fmt(m.get("completed"))))
    if m.get("message"):
        rows.append(("message", str(m["message"])))
    if "output_settling_time" in m:
        ts = m["output_settling_time"]
        rows.append(
            (
                f"output settled (s), |y - y_d| < {m['output_tol']:g}",
                "not settled" if ts is None else _fmt(ts),
            )
        )
    eps = m.get("settle_eps")
    label = "zeta settled (s)" if eps is None else f"zeta settled (s), all |zeta_i| < {eps:g}"
    ts = m.get("zeta_settling_time", m.get("settling_time"))
    rows.append((label, "not settled" if ts is None else _fmt(ts)))
    within = m.get("settled_within_bound", {})
    for k, b in sorted(m.get("settling_bounds", {}).items()):
        ok = within.get(k)
        flag = "" if ok is None else ("  (met)" if ok else "  (NOT met)")
        rows.append((f"  bound {k} on zeta settling (s)", _fmt(b) + flag))
    for k, v in m.get("max_abs_error_after", {}).items():
        rows.append((f"max |y - y_d|, t >= {k} s", _fmt(v)))
    end = m.get("start_end")
    if end is not None and not any(math.isclose(end, T) for T in ERROR_AFTER_TIMES):
        label = f"max |y - y_d|, t >= {end:g} s (after the smooth start)"
        rows.append((label, _fmt(m.get("max_abs_error_after_start"))))
    for i, v in enumerate(m.get("max_z_over_kb", []), start=1):
        rows.append((f"max |z_{i}|/kb_{i}", _fmt(v)))
    rows.append(("peak |u|", _fmt(m.get("peak_abs_u"))))
    rows.append(("peak |u|, t >= 1 s", _fmt(m.get("peak_abs_u_after_1s"))))
    if m.get("u_chatter") is not None:
        rows.append((f"RMS of u above {HF_HZ:g} Hz / RMS of u", _fmt(m["u_chatter"])))
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


# ---------------------------------------------------------------------------------------------
# files


def csv_columns(traj: Trajectory) -> list[str]:
    """``t, y, y_d, <state names>, u, z_1..z_N, zeta_1..zeta_N, theta_1..theta_N``."""
    N = _2d(traj.z).shape[1]
    steps = range(1, N + 1)
    return (
        ["t", "y", "y_d", *traj.state_names, "u"]
        + [f"z_{i}" for i in steps]
        + [f"zeta_{i}" for i in steps]
        + [f"theta_{i}" for i in steps]
    )


def write_csv(traj: Trajectory, path: str | os.PathLike) -> Path:
    """All samples as CSV: a header row of :func:`csv_columns`, then one row per sample with
    every value at full precision ('%.17g', round-trips exactly; 'nan'/'inf' as such)."""
    cols = [
        _2d(a) for a in (traj.t, traj.y, traj.yd, traj.x, traj.u, traj.z, traj.zeta, traj.theta)
    ]
    data = np.hstack(cols)
    names = csv_columns(traj)
    if data.shape[1] != len(names):
        raise ValueError(
            f"trajectory has {data.shape[1]} columns but {len(names)} names "
            f"(state_names {traj.state_names!r} vs x of width {traj.x.shape[1]})"
        )
    lines = [",".join(names)]
    lines.extend(",".join(f"{v:.17g}" for v in row) for row in data.tolist())
    return write_file(path, "\n".join(lines) + "\n", CSV)


def write_json(obj: dict, path: str | os.PathLike) -> Path:
    """``obj`` as JSON with ``generated_by`` (what marks the file as fxtgen's, so that a later
    run may replace it): indent 2, sorted keys, trailing newline. Strict JSON: NaN/inf (and
    any non-JSON type, e.g. numpy scalars) raise instead of being written."""
    text = json.dumps(
        {"generated_by": f"fxtgen {__version__}", **obj}, indent=2, sort_keys=True, allow_nan=False
    )
    return write_file(path, text + "\n", JSON)


#: chatter: u's RMS above HF_HZ over the window, as a share of u's RMS there, above
#: CHATTER_SHARE (measured on the paper example over [2, 20] s, after the smooth start: 0.07 %
#: nominal, 0.4 % true plant, blf 0.01-0.07 %; fxt at h = 20 ms 35 %, under noise 1e-2 99.9 %)
CHATTER_SHARE = 0.05
#: ... and above this share of actuator.max (where the spec has one): u's ripple of 1e-7 V on a
#: 12 V actuator (a DC motor held at a set point) is no chatter, whatever its share of u
CHATTER_FLOOR = 1e-4
#: theta_i "at its cap": within CAP_TOL of it; warned when so for CAP_SHARE of the samples
CAP_TOL = 0.01
CAP_SHARE = 0.5


def chatter_start(traj: Trajectory) -> float:
    """Where the chatter window starts: after the smooth start (its T), else after 2 s; at most
    half the run."""
    t = np.asarray(traj.t, dtype=float)
    end = float(t[-1]) if t.size else 0.0
    start = traj.context.transition if traj.context.transition > 0.0 else 2.0
    return min(start, end / 2)


def chatter_share(traj: Trajectory, t0: float | None = None) -> float | None:
    """u's RMS above :data:`HF_HZ` (:func:`rms_above`) over t >= ``t0`` (default
    :func:`chatter_start`) as a share of u's RMS there (in [0, 1]). None without at least one
    second of finite samples, or for u identically 0."""
    found = _chatter(traj, t0)
    return None if found is None else found[0] / found[1]


def _chatter(traj: Trajectory, t0: float | None) -> tuple[float, float] | None:
    """(u's RMS above :data:`HF_HZ`, u's RMS) over t >= ``t0`` (:func:`chatter_share`)."""
    t = np.asarray(traj.t, dtype=float)
    t0 = chatter_start(traj) if t0 is None else t0
    keep = t >= t0
    u, t = np.asarray(traj.u, dtype=float).ravel()[keep], t[keep]
    if u.size < 8 or t[-1] - t[0] < 1.0 or not np.all(np.isfinite(u)):
        return None
    dt = (t[-1] - t[0]) / (u.size - 1)
    # u's RMS by the same windowed estimate (its fluctuation, every bin, and its mean), so that
    # the share is at most 1 even for u that is all noise
    rms = math.hypot(rms_above(u, dt, -1.0), float(np.mean(u)))
    if rms == 0.0:
        return None
    return rms_above(u, dt, HF_HZ), rms


def cap_shares(traj: Trajectory) -> list[float | None]:
    """Per step, the share of the samples with theta_i within :data:`CAP_TOL` of its cap
    (None where the step has no cap)."""
    th = _2d(traj.theta)
    caps = traj.context.theta_cap
    out: list[float | None] = []
    for i in range(th.shape[1]):
        cap = caps[i] if i < len(caps) else math.inf
        if not math.isfinite(cap) or cap <= 0 or th.shape[0] == 0:
            out.append(None)
            continue
        out.append(float(np.mean(th[:, i] >= (1.0 - CAP_TOL) * cap)))
    return out


def run_warnings(traj: Trajectory, t0: float | None = None) -> list[str]:
    """The run's symptoms worth a warning line: u chatters (:func:`chatter_share` above
    :data:`CHATTER_SHARE`, its RMS above 2 Hz above :data:`CHATTER_FLOOR` of actuator.max),
    adaptive parameters sit at their caps (:func:`cap_shares` at least :data:`CAP_SHARE`)."""
    out = []
    found = _chatter(traj, t0)
    share = None if found is None else found[0] / found[1]
    floor = CHATTER_FLOOR * (traj.context.u_max or 0.0)
    if found is not None and share is not None and share > CHATTER_SHARE and found[0] > floor:
        start = chatter_start(traj) if t0 is None else t0
        out.append(
            f"u chatters: {100 * share:.3g} % of its RMS over [{start:g}, {float(traj.t[-1]):g}] s "
            f"is above {HF_HZ:g} Hz (warned above {100 * CHATTER_SHARE:g} %): a loop gain "
            "too high for the sample time, the sensor noise or the actuator"
        )
    capped = [(i, s) for i, s in enumerate(cap_shares(traj), start=1) if s and s >= CAP_SHARE]
    if capped:
        caps = traj.context.theta_cap
        out.append(
            "adaptation at its cap: "
            + ", ".join(f"theta_{i} at {caps[i - 1]:.4g} for {100 * s:.3g} %" for i, s in capped)
            + " of the run (the model error needs more than the cap allows at this h)"
        )
    return out
