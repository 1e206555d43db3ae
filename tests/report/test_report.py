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
from fxtgen.report.plots import FIGURE_NAMES, plot_sweep, plot_trajectory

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


def test_plot_trajectory_content_changes_with_data(tmp_path):
    tr = make_traj()
    a = plot_trajectory(tr, tmp_path / "a")
    tr.u = tr.u * 2
    b = plot_trajectory(tr, tmp_path / "b")
    same = {p.name for p, q in zip(a, b, strict=True) if p.read_bytes() == q.read_bytes()}
    assert same == {"output.png", "homeomorphism.png", "states.png", "theta.png"}


def test_plot_trajectory_survives_nonfinite_and_short_runs(tmp_path):
    tr = make_traj(t_end=0.5)
    tr.x[-1, :] = np.nan
    tr.zeta[-2, 0] = np.inf
    for p in plot_trajectory(tr, tmp_path):
        assert p.stat().st_size > 0


def test_plot_sweep(tmp_path):
    rows = [(0.5, 1.2, 3.0, 5.0), (1.0, 1.4, 3.0, 5.0), (2.0, None, 3.0, 5.0)]
    p = plot_sweep(rows, tmp_path / "sweep" / "sweep.png")
    q = plot_sweep(rows, tmp_path / "sweep2.png")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert p.read_bytes() == q.read_bytes()


# --------------------------------------------------------------------------------------------
# output vs zeta settling, the box, constraint stops, file modes (issue 11)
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
