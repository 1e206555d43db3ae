"""`gains: auto` for a spec (fxtgen/analysis/gains.py): the chatter the law leaves at rest, as
the numpy reference controller computes it, and the budget's growth it sets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fxtgen.analysis.gains import ROOM_POINTS, default_quantum, rest_chatter
from fxtgen.analysis.path import steady_state_path
from fxtgen.laws.fxt import gains as S
from fxtgen.pipeline import prepare
from fxtgen.reference import Reference

ROOT = Path(__file__).resolve().parents[2]


def _example(name: str):
    pipe = prepare(str(ROOT / "examples" / f"{name}.yaml"))
    return pipe.spec, pipe


def test_rest_chatter_is_the_quantum_swing_of_the_reference_controller():
    """sqrt(sum_j (du/dx_j q_j)^2 / 12) over the reference's |u|, du/dx_j over +-q_j, at theta =
    0 along the reference path: the CasADi law's figure against the same sum over the numpy
    reference controller's u (written independently); the robot link at 16 bit."""
    spec, pipe = _example("robot_link")
    law, q = pipe.law, default_quantum(spec)
    ch = law.chain
    ref = Reference(ch)
    times = np.linspace(min(ch.transition, ch.t_final / 2), ch.t_final, ROOM_POINTS)
    path = steady_state_path(law, times)
    assert path is not None
    theta, worst = np.zeros(ch.N), 0.0
    for t, (X, _) in zip(times, path, strict=True):
        swing = []
        for j, qj in enumerate(q):
            dx = np.eye(ch.N)[j] * qj
            up, down = ref.evaluate(t, X + dx, theta), ref.evaluate(t, X - dx, theta)
            assert up.status == down.status == 0
            swing.append((float(up.control) - float(down.control)) / 2.0)
        worst = max(worst, float(np.sqrt(np.sum(np.square(swing)) / 12.0)))
    need = max(abs(u) for _, u in path)
    assert rest_chatter(law, q) == pytest.approx(worst / need, rel=1e-7)
    assert 1e-3 < worst / need < 3e-3  # 0.19 %: far under the 5 % target


@pytest.mark.parametrize(
    ("chatter", "room"), [(0.0019, S.ROOM_MAX), (0.046, 0.05 / 0.046), (2.7, 1.0), (0.0, 3.0)]
)
def test_chatter_room_is_the_target_over_the_chatter_within_its_bounds(chatter, room):
    assert S.chatter_room(chatter) == pytest.approx(room, rel=1e-12)


def test_the_growth_follows_the_room_the_law_leaves_at_rest():
    """The robot link at rest leaves 0.19 % of |u| as 16-bit chatter: its adapted theta may raise
    the gain of u in x_1 ROOM_MAX x ADAPT_GAIN times, each step's robust slope at the cap
    (theta_cap P / eps) being (A^(1/N) - 1) x its slope at rest; the paper example (4.6 %) keeps
    about ADAPT_GAIN."""
    _, pipe = _example("robot_link")
    ch = pipe.law.chain
    growth = S.ADAPT_GAIN * S.ROOM_MAX
    shape = (ch.p, ch.q, 0.05)
    for st in ch.steps:
        slope = st.theta_cap * S.feature_peak(st) / st.eps
        share = growth ** (1.0 / ch.N) - 1.0
        assert slope == pytest.approx(share * S.slope_at_rest(st, ch.N, shape), rel=1e-4)
    assert any("growth A x 3" in n for n in ch.gains_auto)
    paper = _example("paper_example_a")[1].law.chain
    assert any("A = 10.9;" in n for n in paper.gains_auto), paper.gains_auto
