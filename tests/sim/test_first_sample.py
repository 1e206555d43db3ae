"""The first sample after a reset anchors the smooth start (and primes the command filter): a
glitch there, a state outside the box or far beyond it, is refused (CONSTRAINT, no output,
nothing anchored) by the generated C, the numpy reference and the CasADi-side driver alike,
and the next good sample anchors instead (docs/control-law.md section 4)."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

from fxtgen.codegen.loader import build_temporary
from fxtgen.model.status import STATUS_CONSTRAINT, STATUS_NONFINITE, STATUS_OK
from fxtgen.pipeline import prepare
from fxtgen.reference import ReferenceController
from fxtgen.sim.closed_loop import LawController, simulate

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "robot_link.yaml"
GOOD = 3000  # samples of a clean run fed after the glitch (3 s at h = 1 ms)


@functools.cache
def law():
    return prepare(str(EXAMPLE)).law


@functools.cache
def clean_states() -> np.ndarray:
    """x(t_k) of the example's closed loop (C controller), the good samples fed below."""
    lw = law()
    ctrl = build_temporary(lw, "double", EXAMPLE.name).Controller()
    traj = simulate(lw, t_final=(GOOD - 1) * lw.chain.sample_time, controller=ctrl)
    assert traj.x.shape[0] == GOOD
    return traj.x


def feed(ctrl, first) -> tuple[list[int], np.ndarray]:
    """Statuses and outputs of a fresh controller given ``first``, then the clean samples."""
    h = law().chain.sample_time
    xs = [np.asarray(first, dtype=float), *clean_states()[1:]]
    statuses, us = [], []
    for k, x in enumerate(xs):
        us.append(ctrl.step(k * h, x))
        statuses.append(int(ctrl.status))
    return statuses, np.array(us)


def controllers():
    lw = law()
    return {
        "C": build_temporary(lw, "double", EXAMPLE.name).Controller(),
        "reference": ReferenceController(lw.chain),
        "casadi": LawController(lw),
    }


GLITCHES = [(1e308, -1e308), (5.0, 0.0), (0.0, float("nan"))]


def check_refused(name: str, first, statuses: list[int], us: np.ndarray) -> None:
    """The glitch refused (CONSTRAINT, or NONFINITE for a non-finite one) with the safe output,
    and the smooth start anchored on the first good sample: every later sample OK."""
    expected = STATUS_NONFINITE if not np.all(np.isfinite(first)) else STATUS_CONSTRAINT
    assert statuses[0] == expected, name
    assert us[0] == 0.0, name  # the safe output, nothing anchored
    # (was 2354 CONSTRAINT of the next 2999 with the glitch as the anchor)
    assert statuses[1:].count(STATUS_OK) == GOOD - 1, (name, statuses[1:].count(2))


@pytest.mark.parametrize("first", GLITCHES)
def test_the_c_refuses_a_glitch_at_the_first_sample(first):
    """The generated C alone (3000 samples in ~0.1 s): the make test-fast check."""
    ctrl = build_temporary(law(), "double", EXAMPLE.name).Controller()
    check_refused("C", first, *feed(ctrl, first))


#: 3000 samples through the numpy reference and the CasADi driver each (~5 s CPU a glitch)
@pytest.mark.slow
@pytest.mark.parametrize("first", GLITCHES)
def test_glitch_at_the_first_sample_anchors_nothing(first):
    """The C, the numpy reference and the CasADi driver alike; the same outputs after it."""
    box = law().chain.box["x1"]
    assert box == (-0.5, 0.5) and law().chain.start_order > 0
    runs = {name: feed(ctrl, first) for name, ctrl in controllers().items()}
    for name, (statuses, us) in runs.items():
        check_refused(name, first, statuses, us)
    c, casadi, ref = (runs[n][1] for n in ("C", "casadi", "reference"))
    assert np.max(np.abs(c - casadi)) <= 1e-9
    assert np.max(np.abs(c - ref)) <= 1e-6 * max(1.0, np.max(np.abs(ref)))


def test_inside_the_box_anchors_as_before():
    """A first sample inside the box is the first sample of the clean run: same outputs."""
    ctrl = build_temporary(law(), "double", EXAMPLE.name).Controller()
    statuses, us = feed(ctrl, clean_states()[0])
    again = build_temporary(law(), "double", EXAMPLE.name).Controller()
    h = law().chain.sample_time
    assert statuses.count(STATUS_OK) == GOOD
    assert np.array_equal(us, [again.step(k * h, x) for k, x in enumerate(clean_states())])
