"""Declared sensor noise (`sensors: {noise}`, docs/control-law.md section 4): the spec section,
the noise bands against an independent computation on the numpy reference, the dead zone and
the patch in the CasADi law against the reference, and a battery noise row that declares its
noise."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import yaml
from specs import line_of

from fxtgen.analysis.analyze import analyze
from fxtgen.errors import SpecError
from fxtgen.model.cases import Case, Settings
from fxtgen.reference import Reference
from fxtgen.spec.load import spec_from_text

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
PAPER = (EXAMPLES / "paper_example_a.yaml").read_text(encoding="utf-8")
SIGMA = (0.01, 0.005, 0.02)


def with_sensors(text: str, noise) -> str:
    doc = yaml.safe_load(text)
    doc["sensors"] = {"noise": noise}
    return yaml.safe_dump(doc, default_flow_style=None, sort_keys=False)


@cache
def noisy_paper():
    return analyze(spec_from_text(with_sensors(PAPER, list(SIGMA)), "paper_noise.yaml"))


def test_sensors_section_values_and_errors():
    spec = spec_from_text(with_sensors(PAPER, 0.01), "p.yaml")
    assert spec.sensors.noise == (0.01, 0.01, 0.01)
    assert spec_from_text(with_sensors(PAPER, [0.0, 0.0, 0.0]), "p.yaml").sensors.noise is None
    assert spec_from_text(PAPER, "p.yaml").sensors.noise is None
    for bad, message in (
        (-1, "is not >= 0"),
        ([0.1, 0.2], "expected one sigma per state"),
        ({"sigma": 1}, "expected a number >= 0"),
    ):
        text = with_sensors(PAPER, bad)
        with pytest.raises(SpecError) as exc:
            spec_from_text(text, "p.yaml")
        assert f"p.yaml:{line_of(text, 'noise:')}:" in str(exc.value)
        assert "sensors.noise: " in str(exc.value) and message in str(exc.value)
    text = PAPER + "sensors: {nois: 0.1}\n"
    with pytest.raises(
        SpecError,
        match=r"p.yaml:\d+:\d+: sensors.nois: unknown key 'nois' "
        r"\(did you mean 'noise'\?\)",
    ):
        spec_from_text(text, "p.yaml")


def test_python_door_declares_noise():
    import casadi as ca

    from fxtgen import Controller, Plant

    x1, x2, u = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u")
    plant = Plant(
        "robot",
        states=[x1, x2],
        input=u,
        dynamics=[x2, 2 * u - 9.8 * ca.sin(x1)],
        box={"x1": (-0.5, 0.5), "x2": (-1, 1)},
        initial_state=[0, 0],
    )
    ctrl = Controller(plant, reference=lambda t: 0.1 * ca.sin(t), sensors={"noise": [1e-3, 0]})
    assert ctrl.spec.sensors.noise == (1e-3, 0.0)
    with pytest.raises(SpecError, match="sensors.noise: expected one sigma per state"):
        _ = Controller(plant, reference=lambda t: 0.1 * ca.sin(t), sensors={"noise": [1]}).spec


def _manifold_gradients(ref: Reference, theta: np.ndarray | None = None) -> np.ndarray:
    """max |d alpha_{i-1}/d x_j| over z = 0 at 41 times (theta = theta0 unless given), central
    differences on the numpy reference (written here, independently of fxtgen.analysis.noise)."""
    ch = ref.chain
    N = ch.N
    theta = np.array([st.theta0 for st in ch.steps]) if theta is None else theta
    G = np.zeros((N, N))

    def alpha(t, X, i):
        return ref.evaluate(t, X, theta).alpha[i - 2]

    for t in np.linspace(0.0, ch.t_final, 41):
        X = np.zeros(N)
        X[0] = ref.yd_derivatives(t)[0]
        for i in range(2, N + 1):
            X[i - 1] = alpha(t, X, i)
        for i in range(2, N + 1):
            for j in range(i - 1):
                h = 1e-6 * max(1.0, abs(X[j]))
                e = np.eye(N)[j] * h
                G[i - 1, j] = max(
                    G[i - 1, j], abs(alpha(t, X + e, i) - alpha(t, X - e, i)) / (2 * h)
                )
    return G


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_noise_bands_closed_form():
    """s_1 = sigma_1, s_i = sqrt(sigma_i^2 + sum_j (G_ij sigma_j)^2); delta_i = 2.5 s_i, the
    patch max(nonsingular.eps, 3 s_i / kb_i), the tanh width max(eps, 3 s_i / kb_i), the
    leakage max(rho, 0.005)."""
    plain = analyze(spec_from_text(PAPER, "paper.yaml")).chain
    G = _manifold_gradients(Reference(plain))
    assert G[1, 0] > 1.0 and G[2, 0] > 10.0  # the gradients count
    chain = noisy_paper().chain
    assert chain.noise == SIGMA
    for i, st in enumerate(chain.steps):
        s = math.sqrt(SIGMA[i] ** 2 + sum((G[i, j] * SIGMA[j]) ** 2 for j in range(i)))
        assert st.noise == pytest.approx(s, rel=1e-5)
        assert st.dead_zone == pytest.approx(2.5 * s, rel=1e-5)
        assert st.patch_eps == pytest.approx(max(0.05, 3 * s / st.kb), rel=1e-5)
        # the width and leakage of gains: auto (the loop-gain budget) without noise, raised
        assert st.eps == pytest.approx(max(plain.steps[i].eps, 3 * s / st.kb), rel=1e-5)
        assert st.rho_p == st.rho_q == max(plain.steps[i].rho_p, 0.005)
    assert chain.steps[2].eps > 0.01  # the noise of z_3 widens its tanh


def with_theta_max(text: str, theta_max) -> str:
    doc = yaml.safe_load(text)
    doc["controller"]["adaptation"]["theta_max"] = theta_max
    return yaml.safe_dump(doc, default_flow_style=None, sort_keys=False)


@pytest.mark.slow  # closed loops or the CLI on the paper example
def test_noise_bands_at_theta_max(capsys):
    """With `adaptation.theta_max` the gradients are taken at theta = theta_max (the largest
    theta the projection lets the loop reach, where alpha's gains are the largest): s_i against
    the independent computation at that theta, wider than at theta0 where they grow with it."""
    theta_max = [1.0, 0.5, 2.0]
    text = with_theta_max(PAPER, theta_max)
    plain = analyze(spec_from_text(text, "paper.yaml")).chain
    G = _manifold_gradients(Reference(plain), np.array(theta_max))
    chain = analyze(spec_from_text(with_sensors(text, list(SIGMA)), "paper.yaml")).chain
    at_theta0 = noisy_paper().chain
    for i, st in enumerate(chain.steps):
        s = math.sqrt(SIGMA[i] ** 2 + sum((G[i, j] * SIGMA[j]) ** 2 for j in range(i)))
        assert st.noise == pytest.approx(s, rel=1e-5)
        assert st.dead_zone == pytest.approx(2.5 * s, rel=1e-5)
        assert st.patch_eps == pytest.approx(max(0.05, min(1.0, 3 * s / st.kb)), rel=1e-5)
        # the width gains: auto gives for theta_max without noise, raised by the noise
        assert st.eps == pytest.approx(max(plain.steps[i].eps, 3 * s / st.kb), rel=1e-5)
        assert st.theta_max == theta_max[i]
    # (the patch's cap at 1 is not reached here: gains: auto's widths keep alpha's gains at
    # theta_max small, s_3 = 0.35 kb_3 / 3)
    from fxtgen.cli.main import _print_noise

    _print_noise(SIGMA, chain)
    assert "sized at theta = (1, 0.5, 2):" in capsys.readouterr().out
    assert chain.steps[0].noise == at_theta0.steps[0].noise == SIGMA[0]
    assert chain.steps[1].noise > at_theta0.steps[1].noise  # alpha's gains grow with theta
    assert chain.steps[2].noise > at_theta0.steps[2].noise


@pytest.mark.slow  # closed loops or the CLI on the paper example
def test_paper_noise_row_with_theta_max_chatters_less():
    """The paper's example under noise 1e-3 (declared), 8 s: bands at theta_max = 1 stop the
    noise driving theta_2, theta_3 (docs/robustness.md, "Declared sensor noise": at theta0 the
    bands see a tenth of z_3's noise). Under the loop-gain budget (docs/control-law.md section
    4) both already keep the input calm (measured over [4, 8] s: |u| 10.6, TV 3.1e3 /s with
    theta_max against 10.9, 3.2e3 /s; before the budget 36, 1.0e4 /s against 53, 1.7e4 /s),
    the error 0.026 (before 9e-3)."""
    from fxtgen.evaluate.robustness import battery

    rows = {}
    for name, text in (("theta0", PAPER), ("theta_max", with_theta_max(PAPER, 1.0))):
        spec = replace(
            spec_from_text(text, "paper.yaml"),
            robustness=Settings(t_final=8.0, window=4.0, cases=(Case("noise1e-3", noise=1e-3),)),
        )
        rows[name] = battery(spec, ["fxt"], "paper.yaml", margin=False)["laws"]["fxt"]["rows"][0]
    row = rows["theta_max"]
    assert row["constraint_held"] and row["max_error_late"] < 3e-2, row
    assert row["peak_u_late"] < 15 and row["tv_u_late"] < 4e3, row
    assert row["tv_u_late"] <= rows["theta0"]["tv_u_late"], rows


def _ramp(x: float) -> float:
    if x <= 0:
        return 0.0
    if x >= 1:
        return 1.0
    return math.exp(-1 / x) / (math.exp(-1 / x) + math.exp(-1 / (1 - x)))


def _points(law, rng, count: int, adapted: bool = True) -> list[dict]:
    """Points with z_i = c_i delta_i, c_i over the dead zone, its blend and beyond (theta
    drawn on [0, 2], or 0)."""
    ch = law.chain
    out = []
    while len(out) < count:
        t = float(rng.uniform(2.5, 15.0))
        theta = rng.uniform(0.0, 2.0, ch.N) * adapted
        X = np.zeros(ch.N)
        c = rng.uniform(0.3, 2.6, ch.N) * rng.choice([-1.0, 1.0], ch.N)
        ok = True
        for i in range(1, ch.N + 1):
            base = (
                Reference(ch).yd_derivatives(t)[0]
                if i == 1
                else law.alpha_before(t, X, theta, None, None, i)
            )
            if base is None:
                ok = False
                break
            X[i - 1] = base + c[i - 1] * ch.steps[i - 1].dead_zone
        if ok:
            out.append({"t": t, "X": X, "theta": theta, "c": c})
    return out


def test_casadi_law_matches_reference_with_noise_declared():
    an = noisy_paper()
    law, ref = an.law, Reference(an.chain)
    rng = np.random.default_rng(3)
    blended = 0
    for pt in _points(law, rng, 40):
        c = law.evaluate(pt["t"], pt["X"], pt["theta"])
        r = ref.evaluate(pt["t"], pt["X"], pt["theta"])
        assert c["status"] == r.status == 0
        for key in ("control", "theta_dot", "z", "zeta", "alpha"):
            a, b = np.atleast_1d(c[key]), np.atleast_1d(getattr(r, key))
            assert np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))) <= 1e-10, key
        blended += sum(0.0 < _ramp((ci * ci - 1) / 3) < 1.0 for ci in pt["c"])
    assert blended >= 20  # the blend of the dead zone is exercised


def test_dead_zone_weighs_phi():
    """theta_i' = mu R (D(z_i) phi_i - leakage): at theta = 0 (no leakage) and |z_i| <= delta_i
    it is 0; beyond 2 delta_i it is the law without the dead zone; in between D times it.
    Steps 1, 2 only: alpha_2 holds theta_1' (through alpha_1'), so z_3 differs between the
    two laws."""
    an = noisy_paper()
    law = an.law
    from fxtgen.derive.law import derive

    free = derive(
        replace(an.chain, steps=tuple(replace(st, dead_zone=None) for st in an.chain.steps))
    )
    rng = np.random.default_rng(5)
    seen = set()
    for pt in _points(law, rng, 30, adapted=False):
        a = law.evaluate(pt["t"], pt["X"], pt["theta"])["theta_dot"]
        b = free.evaluate(pt["t"], pt["X"], pt["theta"])["theta_dot"]
        for i, ci in enumerate(pt["c"][:2]):
            D = _ramp((ci * ci - 1) / 3)
            seen.add(0 if D == 0 else 2 if D == 1 else 1)
            assert a[i] == pytest.approx(D * b[i], rel=1e-9, abs=1e-15)
            if D == 0:
                assert a[i] == 0.0 and b[i] > 0.0
    assert seen == {0, 1, 2}


def test_without_noise_the_law_is_unchanged():
    plain = analyze(spec_from_text(PAPER, "paper.yaml")).chain
    zero = analyze(spec_from_text(with_sensors(PAPER, 0), "paper.yaml")).chain
    assert zero.steps == plain.steps and zero.noise is None
    assert all(st.dead_zone is None for st in plain.steps)
    # no noise bands: the only patch is the last step's from the sensor quantum (gains: auto)
    assert all(st.patch_eps is None for st in plain.steps[:-1])
    assert plain.steps[-1].patch_eps in (None, plain.nonsingular_eps)


@pytest.mark.slow  # closed loops or the CLI on the paper example
def test_noise_row_declares_its_noise_and_holds():
    """The robot link under sensor noise 1e-3: without the bands its theta_2 drifts and z_2
    leaves kb_2 at 3.4 s (docs/robustness.md); the row rebuilds the law with sensors.noise =
    its sigma and holds over 5 s."""
    from fxtgen.evaluate.robustness import battery
    from fxtgen.spec.load import load_spec

    path = EXAMPLES / "robot_link.yaml"
    spec = replace(
        load_spec(path),
        robustness=Settings(t_final=5.0, window=2.5, cases=(Case("noise1e-3", noise=1e-3),)),
    )
    row = battery(spec, ["fxt"], str(path), margin=False)["laws"]["fxt"]["rows"][0]
    assert row["sensors_noise"] == [1e-3, 1e-3]
    assert row["completed"] and row["constraint_held"], row
    assert row["max_error_late"] < 2e-3


@pytest.mark.slow  # closed loops or the CLI on the paper example
def test_check_prints_the_bands(tmp_path, capsys):
    from fxtgen.cli import main

    path = tmp_path / "paper_noise.yaml"
    path.write_text(with_sensors(PAPER, list(SIGMA)), encoding="utf-8")
    assert main(["check", "--no-margin", str(path)]) == 0
    out = capsys.readouterr().out
    st = noisy_paper().chain.steps[2]
    assert "sensors: noise (0.01, 0.005, 0.02); noise bands per step" in out
    assert "tanh width, leakage rho_p = rho_q), sized at theta = (0, 0, 0):" in out
    assert (
        f"step 3: std {st.noise:.3g}, dead zone {st.dead_zone:.3g}, patch "
        f"{st.patch_eps:.3g}, tanh {st.eps:.3g}, leakage {st.rho_p:.3g}"
    ) in out
    blf = tmp_path / "blf_noise.yaml"
    blf.write_text(with_sensors((EXAMPLES / "robot_link_blf.yaml").read_text(), 1e-3))
    assert main(["check", "--no-margin", str(blf)]) == 0
    assert "law blf has no noise bands (ignored)" in capsys.readouterr().out


@pytest.mark.parametrize(
    "plant,opts",
    [
        ("affine2", {}),
        ("nonaffine2", {}),  # extend: u not measured
        ("nonaffine2", {"input": "invert"}),
        ("mixed3", {"compensation": "filter", "filter": {"omega": 200}}),
        ("mixed3", {"robust": "young", "coupling": "paper"}),
        ("affine2", {"reference_input": True}),
    ],
)
@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_options_with_noise_match_reference(plant, opts):
    """The CasADi law against the reference with wide bands (sigma 0.2: the dead zone's blend
    covers much of |z_i| <= 0.85 kb_i) over every option the bands touch."""
    from specs import analyze_text, spec_text

    from fxtgen.evaluate.verify import KEYS, admissible_points

    opts = dict(opts)
    reference = "input" if opts.pop("reference_input", False) else "sin(t)"
    doc = yaml.safe_load(spec_text(plant, reference=reference, **opts))
    doc["sensors"] = {"noise": 0.2}
    an = analyze_text(yaml.safe_dump(doc, sort_keys=False))
    law, ref = an.law, Reference(an.chain)
    assert all(st.dead_zone is not None and st.patch_eps is not None for st in an.chain.steps)
    blended = 0
    for pt in admissible_points(law, 25, seed=2):
        c = law.evaluate(pt["t"], pt["X"], pt["theta"], yd=pt["yd"], filt=pt["filt"])
        r = ref.evaluate(pt["t"], pt["X"], pt["theta"], yd=pt["yd"], filt=pt["filt"])
        assert c["status"] == r.status == 0
        for key in KEYS:
            a, b = np.atleast_1d(c[key]), np.atleast_1d(getattr(r, key))
            assert np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b)), initial=0.0) <= 1e-10, key
        blended += sum(
            0.0 < _ramp(((z / st.dead_zone) ** 2 - 1) / 3) < 1.0
            for z, st in zip(r.z, an.chain.steps, strict=True)
        )
    assert blended >= 5
