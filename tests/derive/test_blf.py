"""The `blf` law family (fxtgen/laws/blf.py, blf_reference.py; docs/control-law.md, "The `blf`
law"): CasADi kernels against the independent numpy reference, the barrier Lyapunov identity
V' = -sum k_i z_i^2 / (kb_i^2 - z_i^2) on both sides, spec errors, `check`, and the generated C
against the reference (`fxtgen verify`)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import yaml
from run_cache import per_run
from specs import PLANTS, write_spec
from test_law import _flow_derivatives, compare
from test_reference import f_nonlin_py, feasible_point, nonlin_chain

from fxtgen.analysis.analyze import analyze
from fxtgen.cli import main
from fxtgen.derive.law import derive
from fxtgen.derive.symbolic import to_sx
from fxtgen.errors import SpecError
from fxtgen.evaluate.verify import admissible_points
from fxtgen.model.status import STATUS_OK
from fxtgen.reference import Reference
from fxtgen.spec.load import load_spec, spec_from_text

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"


def blf_text(plant: str, **controller) -> str:
    p = PLANTS[plant]
    doc = {
        "name": "tinyblf",
        "states": p["states"],
        "input": p["input"],
        "dynamics": p["dynamics"],
        "reference": "sin(t)",
        "initial_state": p["initial_state"],
        "box": p["box"],
        "controller": {"law": "blf", **controller},
        "simulation": {"t_final": 5.0},
    }
    return yaml.safe_dump(doc, default_flow_style=None, sort_keys=False)


#: affine, Newton at step 2, extended input (Newton at 1 and 2), invert (Newton at 1 and 2)
SPECS = {
    "affine2": ("affine2", {"kb": [1.5, 4]}),
    "mixed3": ("mixed3", {"kb": [1.5, 4, 30], "blf": {"k": [2, 5, 8]}}),
    "nonaffine2-extend": ("nonaffine2", {"kb": [1.5, 4, 30]}),
    "nonaffine2-invert": ("nonaffine2", {"kb": [1.5, 4], "input": "invert"}),
}


@per_run
def spec_law(key: str):
    plant, ctl = SPECS[key]
    return derive(analyze(spec_from_text(blf_text(plant, **ctl), "tinyblf.yaml")).chain)


@per_run
def example_law(name: str, law: str = "blf"):
    spec = load_spec(EXAMPLES / f"{name}.yaml")
    return derive(analyze(replace(spec, controller=replace(spec.controller, law=law))).chain)


# ----------------------------------------------------------------- kernels vs the reference
@pytest.mark.parametrize("key", list(SPECS))
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_blf_kernels_agree_with_reference(key):
    law = spec_law(key)
    assert law.chain.law == "blf"
    assert max(compare(law, 60, seed=3).values()) <= 1e-10


@pytest.mark.parametrize(
    "name", ["paper_example_a", "robot_link", "nonaffine_benchmark", "robot_link_blf"]
)
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_blf_examples_agree_with_reference(name):
    assert max(compare(example_law(name), 60, seed=4).values()) <= 1e-10


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_blf_shapes_and_gains():
    ex = example_law("nonaffine_benchmark").chain
    assert (ex.mode, ex.N, ex.implicit_steps) == ("extend", 3, (1, 2))
    assert [st.k for st in ex.steps] == [3.0, 10.0, 10.0]  # docs/control-law.md, blf gains
    assert [st.k for st in spec_law("mixed3").chain.steps] == [2.0, 5.0, 8.0]
    assert [st.k for st in example_law("robot_link_blf").chain.steps] == [10.0, 10.0]
    # fxt keeps its own k (the spec's 1, as gains: spec leaves it; gains: auto's damping floor
    # raises it to w / sqrt(3)); blf.k is the other law's setting
    spec = load_spec(EXAMPLES / "robot_link.yaml")
    own = replace(spec.controller, law="fxt", gains="spec")
    assert [st.k for st in analyze(replace(spec, controller=own)).chain.steps] == [1.0, 1.0]
    assert all(st.k < 10.0 for st in example_law("robot_link", "fxt").chain.steps)


def test_blf_is_not_adaptive_and_differs_from_fxt():
    blf, fxt = example_law("robot_link"), example_law("robot_link", "fxt")
    for pt in admissible_points(blf, 20, seed=5):
        a = blf.evaluate(pt["t"], pt["X"], pt["theta"])
        b = blf.evaluate(pt["t"], pt["X"], pt["theta"] + 1.0)  # theta does not enter blf
        assert a["control"] == b["control"] and np.all(a["theta_dot"] == 0.0)
        f = fxt.evaluate(pt["t"], pt["X"], pt["theta"])
        if f["status"] == 0:
            assert abs(f["control"] - a["control"]) > 1e-6


# ------------------------------------------------------------ the barrier Lyapunov identity
def _blf_residual(law, count: int, seed: int, k_scale: float = 1.0) -> float:
    """max |V' - rhs| / scale, V' = sum d_i z_i' along the nominal closed loop, z_i' from the
    jacobian of the output kernel (Newton steps by the implicit function theorem), rhs =
    -sum k_i z_i d_i with d_i = z_i / (kb_i^2 - z_i^2)."""
    ch, N = law.chain, law.chain.N
    dfun = _flow_derivatives(law)
    fx, ctl = ca.SX.sym("x", N), ca.SX.sym("c")
    env = dict(zip(ch.chain_states, [fx[j] for j in range(N)], strict=True))
    rhs_flow = []
    for j, st in enumerate(ch.steps):
        env_j = {**env, st.next: fx[j + 1] if j < N - 1 else ctl}
        rhs_flow.append(ctl if st.next == "v" else to_sx(st.f, env_j))
    flow = ca.Function("flow", [fx, ctl], [ca.vertcat(*rhs_flow)])
    yd1 = Reference(ch).yd_derivatives
    worst = 0.0
    for pt in admissible_points(law, count, seed):
        ev = law.evaluate(pt["t"], pt["X"], pt["theta"], warm=pt["warm"])
        Xdot = np.asarray(flow(pt["X"], ev["control"]), float).ravel()
        sdot = np.concatenate(
            [[1.0], Xdot, ev["theta_dot"], np.zeros(law.ns - 1 - 2 * N)]
        )  # the smooth start's (t0, c)
        s = law.state_vector(pt["t"], pt["X"], pt["theta"])
        dalpha = law.split_output(np.asarray(dfun(s, ev["a"], sdot), float).ravel())["alpha"]
        Vdot = rhs = scale = 0.0
        for i, st in enumerate(ch.steps):
            z = ev["z"][i]
            d = z / (st.kb**2 - z**2)
            dz = Xdot[i] - (yd1(pt["t"])[1] if i == 0 else dalpha[i - 1])
            Vdot += d * dz
            rhs -= k_scale * st.k * z * d
            scale += abs(d * dz) + abs(st.k * z * d)
        worst = max(worst, abs(Vdot - rhs) / scale)
    return worst


@pytest.mark.parametrize("key", ["mixed3", "nonaffine2-extend", "nonaffine2-invert"])
def test_blf_lyapunov_identity_on_casadi_law(key):
    assert _blf_residual(spec_law(key), 10, seed=6) <= 1e-9


def test_blf_lyapunov_identity_on_example_and_discriminates():
    law = example_law("paper_example_a")
    assert _blf_residual(law, 8, seed=7) <= 1e-9
    assert _blf_residual(law, 8, seed=7, k_scale=1.01) > 1e-4  # the check sees a 1 % error


def test_blf_lyapunov_identity_on_reference():
    """The same identity on the numpy reference alone (alpha' from its Taylor series), on the
    hand-built N = 3 chain of test_reference (Newton at steps 1 and 3, mode invert)."""
    chain = replace(nonlin_chain(), law="blf")
    R = Reference(chain)
    rng = np.random.default_rng(8)
    worst = 0.0
    for _ in range(6):
        t = rng.uniform(0.2, 2.0)
        theta = np.zeros(3)
        X = feasible_point(R, t, theta, rng)
        ev = R.evaluate(t, X, theta)
        assert ev.status == STATUS_OK and np.all(ev.theta_dot == 0.0)
        Xdot = f_nonlin_py(X, ev.control)
        Vdot = rhs = scale = 0.0
        for i, st in enumerate(chain.steps):
            z = ev.z[i]
            d = z / (st.kb**2 - z**2)
            dz = Xdot[i] - (R.yd_derivatives(t)[1] if i == 0 else ev.alpha_derivs[i - 1][1])
            Vdot += d * dz
            rhs -= st.k * z * d
            scale += abs(d * dz) + abs(st.k * z * d)
        worst = max(worst, abs(Vdot - rhs) / scale)
    assert worst < 1e-11


# ------------------------------------------------------------------------ spec and commands
@pytest.mark.parametrize(
    ("ctl", "key", "needle"),
    [
        ({"law": "blb"}, "controller.law", "'blb' is not one of fxt, blf"),
        ({"kp": 2}, "controller.kp", "does not apply to law blf"),
        ({"nn": {"nodes": 3}}, "controller.nn", "no NN and no adaptation"),
        ({"coupling": "paper"}, "controller.coupling", "does not apply to law blf"),
        ({"k": 2}, "controller.k", "blf: {k: ..}"),
        ({"compensation": "filter"}, "controller.compensation", "not available with law blf"),
    ],
)
def test_blf_spec_errors(ctl, key, needle):
    text = blf_text("affine2", kb=[1.5, 4], **ctl)
    if ctl.get("law") == "blb":
        text = text.replace("law: blf", "law: blb")
    with pytest.raises(SpecError) as info:
        spec_from_text(text, "s.yaml")
    msg = str(info.value)
    assert f": {key}: " in msg and needle in msg, msg
    line = next(
        k
        for k, ln in enumerate(text.splitlines(), 1)
        if ln.strip().startswith(key.split(".")[1] + ":") or f" {key.split('.')[1]}:" in ln
    )
    assert f"s.yaml:{line}:" in msg, (msg, line)


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_check_reports_law(capsys):
    assert main(["check", str(EXAMPLES / "robot_link_blf.yaml")]) == 0
    out = capsys.readouterr().out
    assert "law blf: Asymptotic log-barrier" in out and "gains: k = 10, 10" in out
    assert "settling-time bounds do not apply" in out and "eq. 63" not in out
    assert main(["check", str(EXAMPLES / "robot_link.yaml")]) == 0
    out = capsys.readouterr().out
    assert "law fxt:" in out and "eq. 63" in out


@pytest.mark.parametrize("argv", [["sweep"], ["simulate", "--no-adaptation"]])
def test_fixed_time_only_commands_refuse_blf(argv, capsys):
    assert main([argv[0], str(EXAMPLES / "robot_link_blf.yaml"), *argv[1:]]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("fxtgen: error: ") and "blf" in err and "\n" not in err


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_verify_blf(tmp_path, capsys):
    """C (built from the blf spec) against the numpy reference: points, closed loops, faults."""
    spec = write_spec(tmp_path, (EXAMPLES / "robot_link_blf.yaml").read_text(), "rl.yaml")
    out = tmp_path / "v.json"
    rc = main(["verify", str(spec), "--points", "200", "--t-final", "2", "--json", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    report = json.loads(out.read_text())
    assert report["passed"] and len(report["checks"]) >= 7
    assert all(c["pass"] and c["max_error"] <= c["tolerance"] for c in report["checks"])
