"""Long chains written as users write them (`kb: auto`), through the generated C:
the 5-state flexible joint and the 6-state three-mass rig (examples/, one non-affine step each).

The former `kb: auto` rule, kb_i = max(0.1, 2 |z_i(0)|), made z_i(0) and kb_i grow together
along the chain (flexible joint: kb_5 = 1658 on a current box of +-5 A) and the loop faulted
within milliseconds; the rule of docs/control-law.md section 6 (at least one box width, and
4 |z_i(0)|) keeps them: nominal and true plant complete with every |z_i| < kb_i.
"""

from __future__ import annotations

from dataclasses import replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from fxtgen.analysis.analyze import analyze
from fxtgen.codegen.loader import build_temporary
from fxtgen.derive.law import derive
from fxtgen.report.metrics import max_abs_error_window
from fxtgen.sim.closed_loop import simulate
from fxtgen.spec.load import load_spec, spec_from_text

pytestmark = pytest.mark.slow  # N = 5 and 6 chains, derived and run

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
T_FINAL = 4.0


@cache
def analysis(name: str, old_rule: bool = False):
    path = EXAMPLES / f"{name}.yaml"
    if not old_rule:
        return analyze(load_spec(path))
    text = path.read_text().replace(  # the start and the gains of that time too
        "  kb: auto\n",
        "  kb: auto\n  kb_floor: 0.1\n  kb_box: 0\n  kb_ratio: 2\n  transition: 0\n  k_rate: 0\n"
        "  gains: spec\n",
    )
    return analyze(spec_from_text(text, source=str(path)))


def loop(name: str, plant: str, t_final: float = T_FINAL, old_rule: bool = False):
    an = analysis(name, old_rule)
    ch = an.chain
    law = an.law if plant == "true" else replace(an.law, chain=replace(ch, plant=ch.nominal))
    # named after its spec as `fxtgen simulate` names it: the same C, compiled once per run
    # for both plants here and tests/release/test_doc_claims.py's rows (tests/conftest.py)
    binding = build_temporary(law, "double", f"{name}.yaml")
    return simulate(law, t_final=t_final, controller=binding.Controller())


@pytest.mark.slow
@pytest.mark.parametrize("name, n, goal", [("flexible_joint", 5, 0.03), ("three_mass", 6, 0.03)])
def test_long_chain_completes_within_its_constraints(name, n, goal):
    an = analysis(name)
    assert an.chain.N == n and len(an.chain.implicit_steps) == 1  # one non-affine step
    settled = an.chain.transition + 0.5  # the smooth start reaches y_d at T (auto: 2 / 3 s)
    t_final = settled + 1.5
    for plant, tol in (("nominal", 1e-3), ("true", goal)):
        traj = loop(name, plant, t_final)
        assert traj.message is None, (plant, traj.message)
        assert traj.t[-1] == pytest.approx(t_final)
        assert np.max(np.abs(traj.z) / traj.kb) < 0.9, plant
        assert max_abs_error_window(traj, settled, t_final) < tol, plant


def test_former_kb_auto_rule_faults_on_the_flexible_joint():
    """The cause, measured: tight bounds for the higher steps (kb_5 = 1658 A against a box
    of +-5 A) and a constraint fault within the first 10 ms."""
    an = analysis("flexible_joint", old_rule=True)
    kb = [s.kb for s in an.chain.steps]
    assert kb[:2] == pytest.approx([0.1, 1.0])
    assert kb[4] > 1000
    traj = loop("flexible_joint", "nominal", t_final=0.05, old_rule=True)
    assert traj.message is not None and "t = 0.00" in traj.message


def test_steady_state_need_through_an_implicit_step():
    """`check`'s steady-state need of the flexible joint (alpha_1 is read before step 2's
    Newton solve: it must come from that stage's memo, not from zeros) against the flat-output
    inverse: x1 = y_d, spring deflection d from K d + K3 d^3 = I y_d'' + m g l sin y_d,
    x3 = y_d + d, x5 = (J x3'' + K d + K3 d^3 + B x3') / Kt, u = L x5' + R x5 + Ke x3'
    (derivatives by central differences on a 1e-3 s grid)."""
    from fxtgen.analysis.path import steady_state_need

    an = analysis("flexible_joint")
    p = load_spec(EXAMPLES / "flexible_joint.yaml").parameters
    dt = 1e-3
    t = np.arange(-0.01, an.chain.t_final + 0.01, dt)
    yd, ydd = 0.5 * np.sin(t), -0.5 * np.sin(t)
    torque = p["I"] * ydd + p["mgl"] * np.sin(yd)
    d = np.array(
        [
            np.real(r[np.abs(r.imag) < 1e-9][0])
            for r in (np.roots([p["K3"], 0.0, p["K"], -q]) for q in torque)
        ]
    )
    x3 = yd + d
    x4 = np.gradient(x3, dt)
    x5 = (p["J"] * np.gradient(x4, dt) + p["K"] * d + p["K3"] * d**3 + p["B"] * x4) / p["Kt"]
    u = p["L"] * np.gradient(x5, dt) + p["R"] * x5 + p["Ke"] * x4
    at = np.interp(np.linspace(0.0, an.chain.t_final, 401), t, u)
    flat = replace(an.chain, transition=0.0, transition_offset=())  # y_r = y_d
    assert steady_state_need(derive(flat)) == pytest.approx(float(np.max(np.abs(at))), rel=1e-4)


@pytest.mark.slow
def test_a_five_state_chain_with_model_error_on_every_step_completes_where_blf_does():
    """examples/chain5_model_error.yaml: every coefficient of the true plant 10-25 % off its
    model's. Both laws through the generated C, 20 s of the true plant: blf completes, and so
    must fxt, with every |z_i| < kb_i and an error after 10 s no larger than blf's."""
    from fxtgen.evaluate.robustness import law_spec

    spec = load_spec(EXAMPLES / "chain5_model_error.yaml")
    runs = {}
    for name in ("blf", "fxt"):
        law = analyze(law_spec(spec, name)).law
        runs[name] = simulate(law, t_final=20.0, controller=build_temporary(law).Controller())
    for name, traj in runs.items():
        assert traj.message is None, (name, traj.message)
        assert traj.t[-1] == pytest.approx(20.0)
        assert np.max(np.abs(traj.z) / traj.kb) < 1.0, name
    late = {name: max_abs_error_window(traj, 10.0, 20.0) for name, traj in runs.items()}
    assert late["fxt"] <= late["blf"], late
