"""fxtgen.report.metrics / fxtgen.report.plots on hand-built trajectories with closed-form
signals."""

from __future__ import annotations

import json
import math
import os
import stat

import numpy as np
import pytest

import fxtgen
from fxtgen.model.trajectory import Trajectory
from fxtgen.report.metrics import (
    format_metrics,
    max_abs_error_window,
    metrics,
    settling_time,
    write_csv,
    write_json,
)
from fxtgen.report.plots import FIGURE_NAMES, SweepPoint, plot_sweep, plot_trajectory

H = 1.0 / 64  # exact in binary: every sample time k*H is exact, so t >= T masks are exact
EPS = 0.05
KB = np.array([0.6, 1.8, 2.0])


def make_traj(t_end: float = 12.0, message: str | None = None, bounds=None) -> Trajectory:
    """y = sin t + e^-t, y_d = sin t (so e = e^-t); zeta_1 = 2 e^-t, zeta_2 = -e^-2t,
    zeta_3 = 0.01 cos t: max_i |zeta_i| < EPS exactly for t > ln(2/EPS) = ln 40."""
    K = int(round(t_end / H)) + 1
    t = np.arange(K) * H
    x = np.column_stack([np.sin(t) + np.exp(-t), np.cos(t), t / 10])
    u = -5 * np.exp(-3 * t) + t / 120
    z = np.column_stack([0.3 * np.exp(-t), -0.9 * np.exp(-((t - 2) ** 2)), 1.5 * t / 12])
    zeta = np.column_stack([2 * np.exp(-t), -np.exp(-2 * t), 0.01 * np.cos(t)])
    theta = np.column_stack([1 - np.exp(-t), 0.5 * t, np.full(K, 0.25)])
    return Trajectory(
        name="synthetic",
        state_names=("x1", "x2", "x3"),
        t=t,
        x=x,
        u=u,
        yd=np.sin(t),
        z=z,
        zeta=zeta,
        theta=theta,
        kb=KB.copy(),
        settle_eps=EPS,
        bounds=dict(bounds if bounds is not None else {"paper": 5.0, "exact": 3.0}),
        message=message,
    )


# --------------------------------------------------------------------------- settling time


def test_settling_time_matches_closed_form_to_one_sample():
    ts = settling_time(make_traj())
    t_star = math.log(2 / EPS)  # 3.6889
    assert ts is not None
    assert t_star < ts <= t_star + H
    assert ts == pytest.approx(math.ceil(t_star / H) * H, abs=1e-12)


def test_settling_time_uses_last_excursion_not_first_entry():
    tr = make_traj()
    bump = (tr.t >= 7.0) & (tr.t <= 7.5)
    tr.zeta[bump, 2] = 0.2  # back above eps for 7 <= t <= 7.5
    assert settling_time(tr) == pytest.approx(7.5 + H, abs=1e-12)


def test_settling_time_zero_never_and_nonfinite():
    tr = make_traj()
    tr.zeta[:] = 0.001
    assert settling_time(tr) == 0.0
    tr.zeta[-1, 1] = 0.05  # equal to eps is not below: never settles
    assert settling_time(tr) is None
    tr.zeta[-1, 1] = np.nan
    assert settling_time(tr) is None
    tr.zeta[-1, 1] = 0.0
    tr.zeta[10, 0] = np.inf
    assert settling_time(tr) == pytest.approx(11 * H)


# --------------------------------------------------------------------------- metrics


def test_metrics_values():
    m = metrics(make_traj())
    assert m["t_final"] == 12.0
    assert m["completed"] is True and m["message"] is None
    assert set(m["max_abs_error_after"]) == {"1", "2", "5", "10"}
    for key, T in (("1", 1.0), ("2", 2.0), ("5", 5.0), ("10", 10.0)):
        assert m["max_abs_error_after"][key] == pytest.approx(math.exp(-T), rel=1e-9)
    assert m["max_z_over_kb"] == pytest.approx([0.5, 0.5, 0.75], rel=1e-12)
    assert m["settling_time"] == pytest.approx(math.ceil(math.log(40) / H) * H)
    assert m["settling_bounds"] == {"paper": 5.0, "exact": 3.0}
    assert m["settled_within_bound"] == {"paper": True, "exact": False}
    assert m["peak_abs_u"] == pytest.approx(5.0)
    assert m["peak_abs_u_after_1s"] == pytest.approx(5 * math.exp(-3) - 1 / 120, rel=1e-12)


def test_max_abs_error_window():
    tr = make_traj()
    assert max_abs_error_window(tr, 2.0, 3.0) == pytest.approx(math.exp(-2), rel=1e-12)
    assert max_abs_error_window(tr, 0.0, 0.0) == pytest.approx(1.0)
    assert max_abs_error_window(tr, 20.0, 30.0) is None


def test_metrics_short_and_stopped_run():
    m = metrics(make_traj(t_end=4.0, message="stopped at t = 4.0000 s: test"))
    assert m["t_final"] == 4.0
    assert m["max_abs_error_after"]["2"] == pytest.approx(math.exp(-2), rel=1e-9)
    assert m["max_abs_error_after"]["5"] is None and m["max_abs_error_after"]["10"] is None
    assert m["completed"] is False and m["message"].startswith("stopped")
    # the run stopped: whether zeta stays below is unknown, so no verdict on the bounds
    assert m["settled_within_bound"] == {"paper": None, "exact": None}
    m = metrics(make_traj(t_end=5.0))  # a run ending exactly at T has one sample at t >= T
    assert m["max_abs_error_after"]["5"] == pytest.approx(math.exp(-5), rel=1e-9)
    assert m["max_abs_error_after"]["10"] is None
    m = metrics(make_traj(t_end=0.5))
    assert m["peak_abs_u_after_1s"] is None
    assert m["settling_time"] is None


def test_metrics_nonfinite_become_none_and_unsettled_is_false():
    tr = make_traj()
    tr.x[-1, 0] = np.nan
    tr.zeta[-1, 0] = 1.0
    m = metrics(tr)
    assert m["max_abs_error_after"]["10"] is None
    assert m["settling_time"] is None
    assert m["settled_within_bound"] == {"paper": False, "exact": False}
    json.dumps(m, allow_nan=False)


def _plain(obj) -> bool:
    if isinstance(obj, dict):
        return all(type(k) is str and _plain(v) for k, v in obj.items())
    if isinstance(obj, list):
        return all(_plain(v) for v in obj)
    return obj is None or type(obj) in (bool, int, float, str)


def test_metrics_json_ready_and_write_json(tmp_path):
    m = metrics(make_traj())
    assert _plain(m)
    p = write_json(m, tmp_path / "sub" / "metrics.json")
    text = p.read_text()
    assert text.endswith("}\n")
    marked = {"generated_by": f"fxtgen {fxtgen.__version__}", **m}  # what makes it fxtgen's
    assert text == json.dumps(marked, indent=2, sort_keys=True) + "\n"
    assert json.loads(text) == marked
    assert sorted(x.name for x in p.parent.iterdir()) == ["metrics.json"]  # no temp left
    with pytest.raises((TypeError, ValueError)):
        write_json({"a": np.float32(1.0)}, tmp_path / "bad.json")
    assert not (tmp_path / "bad.json").exists()
    assert list(tmp_path.iterdir()) == [tmp_path / "sub"]


def test_format_metrics():
    s = format_metrics(metrics(make_traj()))
    assert "zeta settled" in s and "output settled" in s and "3.703" in s and "NOT met" in s
    assert len(s.splitlines()) < 30


@pytest.mark.parametrize("T", [0.0, 2.0, 3.5, 11.0, 24.0])
def test_error_after_the_smooth_start(T):
    """A smooth start of T s: the error from its end (t0 + T) on, e = e^-t (decreasing: its
    value at the first sample at or after T), and a row of its own unless one of the fixed
    rows (1, 2, 5, 10 s) already starts there; none without a start or past the run's end."""
    from dataclasses import replace

    from fxtgen.model.trajectory import RunContext

    tr = make_traj()
    tr.context = replace(RunContext(), transition=T)
    m = metrics(tr)
    rows = [ln for ln in format_metrics(m).splitlines() if "after the smooth start" in ln]
    if T == 0.0:
        assert m["start_end"] is None and m["max_abs_error_after_start"] is None and not rows
        return
    assert m["start_end"] == T
    if T > 12.0:  # the run ends at 12 s
        assert m["max_abs_error_after_start"] is None
        assert rows == [f"max |y - y_d|, t >= {T:g} s (after the smooth start)  -"]
        return
    e = math.exp(-math.ceil(T / H) * H)
    assert m["max_abs_error_after_start"] == pytest.approx(e, rel=1e-12)
    assert len(rows) == (0 if T == 2.0 else 1)
    if rows:
        assert rows[0].split()[-1] == f"{e:.4g}"


# --------------------------------------------------------------------------- CSV


def test_csv_header_and_round_trip(tmp_path):
    tr = make_traj()
    tr.theta[3, 1] = 1 / 3  # needs all 17 digits
    p = write_csv(tr, tmp_path / "a" / "run.csv")
    header = p.read_text().splitlines()[0]
    assert header == ("t,y,y_d,x1,x2,x3,u,z_1,z_2,z_3,zeta_1,zeta_2,zeta_3,theta_1,theta_2,theta_3")
    data = np.loadtxt(p, delimiter=",", skiprows=1)
    assert data.shape == (len(tr.t), 16)
    expect = np.column_stack([tr.t, tr.y, tr.yd, tr.x, tr.u, tr.z, tr.zeta, tr.theta])
    assert np.array_equal(data, expect)  # bit-exact
    assert data[3, 14] == 1 / 3


# --------------------------------------------------------------------------- plots


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_plot_trajectory_writes_deterministic_pngs(tmp_path):
    tr = make_traj(message="stopped at t = 12.0000 s: synthetic stop")
    a = plot_trajectory(tr, tmp_path / "a")
    b = plot_trajectory(tr, tmp_path / "b")
    assert [p.name for p in a] == list(FIGURE_NAMES) and len(a) == 5
    for pa, pb in zip(a, b, strict=True):
        data = pa.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
        assert data == pb.read_bytes(), pa.name
        assert b"matplotlib" not in data  # no version: the bytes depend on the data only
        assert data.count(b"tEXt") == 1 and b"tEXtSoftware\x00fxtgen" in data
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == sorted(FIGURE_NAMES)


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_plot_trajectory_content_changes_with_data(tmp_path):
    tr = make_traj()
    a = plot_trajectory(tr, tmp_path / "a")
    tr.u = tr.u * 2
    b = plot_trajectory(tr, tmp_path / "b")
    same = {p.name for p, q in zip(a, b, strict=True) if p.read_bytes() == q.read_bytes()}
    assert same == {"output.png", "homeomorphism.png", "states.png", "theta.png"}


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_plot_trajectory_survives_nonfinite_and_short_runs(tmp_path):
    tr = make_traj(t_end=0.5)
    tr.x[-1, :] = np.nan
    tr.zeta[-2, 0] = np.inf
    for p in plot_trajectory(tr, tmp_path):
        assert p.stat().st_size > 0


def test_plot_sweep(tmp_path):
    rows = [
        SweepPoint(0.5, 1.2, 3.0, 5.0),
        SweepPoint(1.0, 1.4, 3.0, 5.0),
        SweepPoint(2.0, None, 3.0, 5.0, "unsettled"),
        SweepPoint(2.5, None, 3.0, 5.0, "fault", "stopped at t = 0.1 s"),
        SweepPoint(3.0, outcome="infeasible", why="kb_1 < |z_1(0)|"),
    ]
    p = plot_sweep(rows, tmp_path / "sweep" / "sweep.png")
    q = plot_sweep(rows, tmp_path / "sweep2.png")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert p.read_bytes() == q.read_bytes()


# --------------------------------------------------------------------------------------------
# output vs zeta settling, the box, constraint stops, file modes
# --------------------------------------------------------------------------------------------


def test_output_settling_time_and_box_exits():
    from fxtgen.report.metrics import box_exits, box_warnings, output_settling_time

    tr = make_traj()  # |y - y_d| = e^-t
    t = tr.t
    expect = t[np.argmax(np.exp(-t) < 1e-3)]  # first sample with e^-t < 1e-3, t > ln 1000
    assert 6.9 < expect < 6.9 + 2 * H
    assert output_settling_time(tr, 1e-3) == expect
    assert output_settling_time(tr, 2.0) == t[0] and output_settling_time(tr, 1e-9) is None
    m = metrics(tr, output_tol=1e-3)
    assert m["output_settling_time"] == expect and m["output_tol"] == 1e-3
    assert m["zeta_settling_time"] == m["settling_time"] == settling_time(tr)
    assert m["box_exits"] == [] and box_exits(tr) == []
    tr.box = {"x2": (-0.5, 0.5), "x3": (0.0, 2.0)}  # x2 = cos t leaves at once, x3 = t/10 never
    exits = box_exits(tr)
    assert exits == [{"state": "x2", "box": [-0.5, 0.5], "first_t": 0.0, "extreme": 1.0}]
    assert "x2 left the box [-0.5, 0.5] at t = 0 s" in box_warnings(metrics(tr))[0]
    text = format_metrics(m)
    assert "output settled (s), |y - y_d| < 0.001" in text and "zeta settled (s)" in text


def test_constraint_stop_names_the_step():
    from fxtgen.sim.closed_loop import _violation

    class Ch:
        steps = [
            type("S", (), {"kb": 1.0, "state": "x1"})(),
            type("S", (), {"kb": 2.0, "state": "x2"})(),
        ]

    assert _violation(Ch, [0.5, -2.5]) == "step 2 (x2): |z_2| = 2.5 >= kb_2 = 2"
    assert _violation(Ch, [1.0, 0.0]).startswith("step 1 (x1): |z_1| = 1 >= kb_1 = 1")
    assert _violation(Ch, []) == "z_i not reported by the controller"


def test_written_files_honour_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        p = write_json({"a": 1}, tmp_path / "m.json")
        q = write_csv(make_traj(), tmp_path / "t.csv")
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == 0o640 == stat.S_IMODE(q.stat().st_mode)


# --------------------------------------------------------------------------------------------
# what the figures say: context, faults, readable scales; chatter and cap warnings
# --------------------------------------------------------------------------------------------


def test_chatter_share_matches_the_closed_form():
    """u = sin(2 pi 0.5 t) + a sin(2 pi 10 t): the share of u's RMS above 2 Hz is
    a / sqrt(1 + a^2) (the two tones are orthogonal over whole periods)."""
    from dataclasses import replace

    from fxtgen.report.metrics import CHATTER_SHARE, chatter_share, run_warnings

    tr = make_traj(t_end=20.0)
    for a in (0.0, 0.02, 0.1, 1.0):
        tr = replace(tr, u=np.sin(np.pi * tr.t) + a * np.sin(20 * np.pi * tr.t))
        share = chatter_share(tr, 2.0)
        assert share == pytest.approx(a / np.hypot(1.0, a), abs=2e-3), a
        warned = any("u chatters" in w for w in run_warnings(tr, 2.0))
        assert warned == (a / np.hypot(1.0, a) > CHATTER_SHARE), a
    assert chatter_share(replace(tr, u=np.zeros_like(tr.u))) is None


def test_a_ripple_negligible_against_the_actuator_is_no_chatter():
    """A DC motor held at a set point: u ~ 1e-7 V, all of it above 2 Hz, on a 12 V actuator
    was warned as chatter (100 % of its RMS); below CHATTER_FLOOR x actuator.max it is not,
    and the same shape at 1e-2 V still is."""
    from dataclasses import replace

    from fxtgen.model.trajectory import RunContext
    from fxtgen.report.metrics import CHATTER_FLOOR, run_warnings

    tr = make_traj(t_end=20.0)
    tr = replace(tr, context=RunContext(u_max=12.0), theta=np.zeros_like(tr.theta))
    for level, warned in ((1e-7, False), (0.5 * CHATTER_FLOOR * 12.0, False), (1e-2, True)):
        ripple = replace(tr, u=level * np.sin(20 * np.pi * tr.t))
        assert any("u chatters: 100 %" in w for w in run_warnings(ripple, 2.0)) == warned, level
    tiny = replace(tr, u=1e-7 * np.sin(20 * np.pi * tr.t), context=RunContext())
    assert any("u chatters" in w for w in run_warnings(tiny, 2.0))  # no actuator.max: no floor


def test_cap_shares_and_the_cap_warning():
    from dataclasses import replace

    from fxtgen.model.trajectory import RunContext
    from fxtgen.report.metrics import cap_shares, run_warnings

    tr = make_traj()  # theta_1 = 1 - e^-t, theta_2 = t/2, theta_3 = 0.25
    tr = replace(tr, context=RunContext(theta_cap=(0.9, np.inf, 0.25)))
    shares = cap_shares(tr)
    t = tr.t  # theta_1 >= 0.99 * 0.9 once e^-t <= 0.109, theta_3 at its cap throughout
    assert shares[0] == pytest.approx(np.mean(t >= -np.log(1 - 0.891)), abs=1e-3)
    assert shares[1] is None and shares[2] == 1.0
    (line,) = run_warnings(tr)
    assert line.startswith("adaptation at its cap: theta_1 at 0.9 for 81.") and "theta_3" in line


def test_view_keeps_the_data_readable():
    """A kb far outside the data is left out of the view (and reported), one near it is kept;
    a diverging tail after a fault widens the view by at most VIEW_SPANS spans."""
    from fxtgen.report.plots import VIEW_SPANS, _figure, _view

    fig, axes = _figure(1)
    ax = axes[0, 0]
    z = 0.01 * np.sin(np.linspace(0, 6, 200))
    assert _view(ax, [z], [50.0, -50.0]) == [50.0, -50.0]
    lo, hi = ax.get_ylim()
    assert -0.0115 < lo < -0.0099 and 0.0099 < hi < 0.0115
    assert _view(ax, [z], [0.03, -0.03]) == [] and ax.get_ylim()[1] > 0.03
    tail = np.concatenate([z, [1e187]])
    focus = np.arange(tail.size) < z.size
    _view(ax, [tail], focus=focus)
    assert ax.get_ylim()[1] < 0.01 + 1.1 * VIEW_SPANS * 0.02
    # a fault at the 2nd of 200 samples, the run going on inside its box [5, 40]: the view is
    # the whole run [14, 22] (it was the first two samples' 0.12 wide range); the edge 40,
    # more than VIEW_SPANS data spans away, is left out as any far line is
    level = 18.0 + 4.0 * np.sin(np.linspace(0, 6, 200))
    early = np.arange(level.size) < 2
    assert _view(ax, [level], [5.0, 40.0], focus=early) == [40.0]
    lo, hi = ax.get_ylim()
    assert lo < 5.0 and level.max() < hi < 40.0
    _view(ax, [np.concatenate([level, [1e187]])], [5.0, 40.0], focus=np.arange(201) < 200)
    assert ax.get_ylim()[1] < 40.0 + 1.1 * VIEW_SPANS * 35.0  # still no diverging tail


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_figures_mark_faults_and_say_which_run(tmp_path):
    """Titles name the law and the plant; a fault changes every figure (marked); the same
    trajectory with its context still gives byte-identical files."""
    from dataclasses import replace

    from fxtgen.model.trajectory import RunContext
    from fxtgen.report.plots import Faults, _title

    ctx = RunContext(
        law="fxt",
        plant="true plant",
        units={"x1": "m"},
        transition=2.0,
        theta_cap=(2.0, 2.0, 2.0),
        u_max=4.0,
    )
    clean = replace(make_traj(), context=ctx, status=np.zeros(make_traj().t.size, int))
    assert _title(clean, "output tracking") == "synthetic: output tracking (law fxt, true plant)"
    status = clean.status.copy()
    status[300:320] = 2
    faulty = replace(clean, status=status)
    f = Faults.of(faulty)
    assert f.first == (pytest.approx(clean.t[300]), "CONSTRAINT") and f.bad.sum() == 20
    assert Faults.of(clean).first is None and not Faults.of(clean).any
    a = plot_trajectory(clean, tmp_path / "a")
    b = plot_trajectory(faulty, tmp_path / "b")
    c = plot_trajectory(faulty, tmp_path / "c")
    for pa, pb, pc in zip(a, b, c, strict=True):
        assert pa.read_bytes() != pb.read_bytes(), pa.name
        assert pb.read_bytes() == pc.read_bytes(), pb.name


def test_plot_inputs_and_campaign_scatter_show_every_run(tmp_path):
    """Two laws get a u panel each; campaign scatters draw faulted and violating scenarios
    (also those without a value) instead of dropping them."""
    from dataclasses import replace

    from fxtgen.report.campaign_plots import plot_campaign
    from fxtgen.report.plots import plot_inputs

    tr = make_traj()
    p = plot_inputs({"fxt": tr, "blf": replace(tr, u=tr.u * 3)}, "case", tmp_path / "i.png")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    n = 40
    x0 = np.linspace(-1, 1, n)
    settle = np.where(x0 > 0.5, np.nan, 1 + x0**2)
    base = {
        "x0_x1": x0,
        "settling_time": settle,
        "peak_u": 2 + x0,
        "tv_u": x0**2,
        "output_settling_time": settle,
        "fault": x0 > 0.5,
        "violation": x0 > 0.3,
    }
    ok = {
        **base,
        "fault": np.zeros(n, bool),
        "violation": np.zeros(n, bool),
        "settling_time": 1 + x0**2,
    }
    one = plot_campaign(base, tmp_path / "a", "x1", None, "demo", "m")
    two = plot_campaign(ok, tmp_path / "b", "x1", None, "demo", "m")
    scatter = [p.name for p in one if p.name.startswith("scatter_")]
    assert scatter == ["scatter_settling_time.png", "scatter_peak_u.png"]
    for pa, pb in zip(one, two, strict=True):
        if pa.name == "scatter_peak_u.png":  # same values: only the outcome markers differ
            assert pa.read_bytes() != pb.read_bytes()
