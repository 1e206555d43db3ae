"""Accurate when told (docs/control-law.md section 4, "Loop-gain budget"): a spec that declares
a fast, clean loop (no delay, no lag, sensors finer than 16 bit) lets `gains: auto` give the
adaptation more loop gain, and the paper example's true-plant error drops below a third of the
classical law's; the undeclared spec keeps the default budget's gains."""

from __future__ import annotations

from pathlib import Path

import pytest

from fxtgen.analysis.analyze import analyze
from fxtgen.codegen.loader import build_temporary
from fxtgen.laws.fxt import gains as S
from fxtgen.report.metrics import max_abs_error_window
from fxtgen.sim.closed_loop import simulate
from fxtgen.spec.load import load_spec, spec_from_text

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "paper_example_a.yaml"
BITS = 24  # the declared sensors: each state's box at 24 bit


def declared(bits: int = BITS):
    """The paper example with its loop declared: no delay, no lag, each box at ``bits``."""
    spec = load_spec(EXAMPLE)
    q = [f"{(hi - lo) / 2**bits:.17g}" for lo, hi in (spec.box[x] for x in spec.states)]
    text = EXAMPLE.read_text() + (
        "actuator: {delay: 0, lag: 0}\n" + f"sensors: {{delay: 0, resolution: [{', '.join(q)}]}}\n"
    )
    return spec_from_text(text, "declared.yaml")


def test_a_finer_sensor_buys_adaptation_gain_and_the_default_keeps_its_own():
    """The robust terms' slope at the cap: the share (10 x fineness x headroom)^(1/N) - 1 of the
    step's own slope at rest, fineness = (box / 2^16) / resolution (2^8 at 24 bit), within the
    delay budget 1 / (2 tau), tau = h / 2; without the declaration the share of 10x the
    headroom and tau = 2.5 h."""
    default, tight = analyze(load_spec(EXAMPLE)).chain, analyze(declared()).chain
    h, N = default.sample_time, default.N
    assert default.budget.fineness == 1.0 and tight.budget.fineness == pytest.approx(2.0**8)
    assert tight.budget.tau(h) == pytest.approx(h / 2) and default.budget.tau(h) == 2.5 * h
    shape = (default.p, default.q, default.nonsingular_eps)
    for chain, fineness in ((default, 1.0), (tight, 2.0**8)):
        room = chain.budget.headroom  # of each law at rest (the tight loop's k_i are its own)
        assert 1.0 <= room <= S.ROOM_MAX
        growth = 10.0 * fineness * room
        tau = chain.budget.tau(h)
        for st in chain.steps:
            rest = S.slope_at_rest(st, N, shape)
            twice = S.ESTIMATE_CAP if chain.flow == "compensated" and st.index < N else 1.0
            room = 1 / (twice * S.AUTO_TARGET * tau) - rest
            share = max(min((growth ** (1 / N) - 1) * rest, room), 0.05 * rest)
            slope = st.theta_cap * S.feature_peak(st) / st.eps
            assert slope == pytest.approx(share, rel=1e-5), (chain.budget, st.index)
    # the declared loop's adaptation may raise the gain at least 5x more than the default's
    ratio = [
        (t.theta_cap / t.eps) / (d.theta_cap / d.eps)
        for t, d in zip(tight.steps, default.steps, strict=True)
    ]
    assert min(ratio) > 5.0, ratio


@pytest.mark.slow
def test_the_declared_tight_loop_is_within_a_third_of_blf_on_the_true_plant():
    """Paper example, true plant (0.8, 1.2, 0.9 x the model), 20 s through the generated C:
    max |y - y_d| over [10, 20] s of the declared-tight fxt law at most 1/3 of blf's (measured
    0.0106 against 0.042), and the undeclared law's error within 5 % of its measured 0.026
    (the default budget unchanged: robust, not this accurate)."""
    from fxtgen.evaluate.robustness import law_spec

    late = {}
    for name, spec in (
        ("blf", law_spec(load_spec(EXAMPLE), "blf")),
        ("default", load_spec(EXAMPLE)),
        ("declared", declared()),
    ):
        law = analyze(spec).law
        traj = simulate(law, t_final=20.0, controller=build_temporary(law).Controller())
        assert traj.message is None and traj.t[-1] == pytest.approx(20.0), name
        late[name] = max_abs_error_window(traj, 10.0, 20.0)
    assert late["declared"] <= late["blf"] / 3.0, late
    assert late["default"] == pytest.approx(0.0259, rel=0.05), late
    assert late["declared"] < 0.5 * late["default"], late
