"""The closed-loop simulator in C (fxtgen.targets.sim) against independent Python loops.

Nominal model, no noise: the C loop against fxtgen.sim.closed_loop (the binding driving CasADi's
RK4)
over 20 s. Noise, jitter, saturation, disturbance, substeps and parameter overrides: against a
Python re-implementation here (splitmix64/xoshiro256** and Box-Muller in Python integers and
floats, RK4 over CasADi's evaluation of the plant, the compiled controller through its binding).
The metrics computed on the fly in C against fxtgen.report.metrics.metrics of the recorded
trajectory.
"""

from __future__ import annotations

import math
import shutil
import subprocess
from dataclasses import replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from fxtgen.cli import main
from fxtgen.codegen.build import STRICT_FLAGS
from fxtgen.codegen.loader import build_temporary
from fxtgen.derive.law import derive
from fxtgen.pipeline import prepare
from fxtgen.report.metrics import metrics
from fxtgen.sim.closed_loop import simulate
from fxtgen.targets.sim import BAD_SCENARIO, Engine, SimCodegen, _plant_function

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
SPEC = EXAMPLES / "paper_example_a.yaml"
M64 = (1 << 64) - 1


@cache
def setup():
    spec, an, law = prepare(str(SPEC))
    return spec, an, law, Engine.build(law, spec, SPEC.name), build_temporary(law)


def _metrics_match(c, py: dict) -> None:
    """The C's metrics against fxtgen.report.metrics.metrics (None <-> NaN), exactly."""

    def same(a, b):
        return (b is None and math.isnan(a)) or a == b

    assert int(c["samples"]) == 0 or same(float(c["t_end"]), py["t_final"])
    assert same(float(c["settling_time"]), py["zeta_settling_time"])
    assert same(float(c["output_settling_time"]), py["output_settling_time"])
    for j, key in enumerate(py["max_abs_error_after"]):
        assert same(float(c["err_after"][j]), py["max_abs_error_after"][key]), key
    assert list(c["max_z_over_kb"]) == py["max_z_over_kb"]
    assert same(float(c["peak_u"]), py["peak_abs_u"])
    assert same(float(c["peak_u_after_1s"]), py["peak_abs_u_after_1s"])


@pytest.mark.slow
def test_nominal_loop_equals_python_closed_loop_over_20s():
    spec, an, law, eng, binding = setup()
    nominal = replace(law, chain=replace(law.chain, plant=law.chain.nominal))
    ref = simulate(nominal, t_final=20.0, controller=binding.Controller())
    sc = eng.scenarios(1, "nominal")
    sc["t_final"] = 20.0
    traj, m = eng.trajectory(sc[0])
    assert traj.message is None and ref.message is None and traj.t.size == 20001
    for key in ("t", "x", "u", "yd", "z", "zeta", "theta", "status"):
        a, b = getattr(traj, key), getattr(ref, key)
        assert np.max(np.abs(a - b) / np.maximum(1, np.abs(b))) <= 1e-9, key
    _metrics_match(m, metrics(ref))
    assert float(m["tv_u"]) == pytest.approx(np.sum(np.abs(np.diff(ref.u))), rel=1e-12)
    # the batch entry point gives the same metrics as the trajectory run
    assert eng.run(sc)[0].tobytes() == m.tobytes()


class _Xoshiro:
    """splitmix64-seeded xoshiro256** (reference implementation, Python integers)."""

    def __init__(self, seed: int):
        self.s = []
        x = seed
        for _ in range(4):
            x = (x + 0x9E3779B97F4A7C15) & M64
            z = x
            z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
            z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
            self.s.append(z ^ (z >> 31))

    @staticmethod
    def _rotl(x: int, k: int) -> int:
        return ((x << k) | (x >> (64 - k))) & M64

    def bits(self) -> int:
        s = self.s
        result = (self._rotl((s[1] * 5) & M64, 7) * 9) & M64
        t = (s[1] << 17) & M64
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = self._rotl(s[3], 45)
        return result

    def uniform(self) -> float:
        return (self.bits() >> 11) * 2.0**-53

    def normal(self) -> float:
        u1 = 1.0 - self.uniform()
        u2 = self.uniform()
        return math.sqrt(-2.0 * math.log(u1)) * math.cos(2 * math.pi * u2)


def _python_loop(spec, law, binding, sc) -> tuple[np.ndarray, np.ndarray]:
    """The scenario's closed loop in Python: (x at each sample, u), as templates/sim.h.j2
    documents it."""
    f = _plant_function(spec, spec.plant or spec.dynamics, "plant")
    h = law.chain.sample_time
    ctrl = binding.Controller()
    g = _Xoshiro(int(sc["seed"]))
    x = np.array(sc["x0"], float)
    p = np.array(sc["p"], float)
    held = 0.0

    def rhs(t, x, u):
        v = u + sc["d_bias"] + sc["d_amp"] * math.sin(sc["d_omega"] * t + sc["d_phase"])
        return np.asarray(f(t, x, v, p), float).ravel()

    def integrate(t0, span, u, x):
        count = max(1, math.ceil(int(sc["substeps"]) * span / h))
        dt = span / count
        for j in range(count):
            t = t0 + j * dt
            k1 = rhs(t, x, u)
            k2 = rhs(t + dt / 2, x + dt / 2 * k1, u)
            k3 = rhs(t + dt / 2, x + dt / 2 * k2, u)
            k4 = rhs(t + dt, x + dt * k3, u)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    xs, us = [], []
    steps = int(math.floor(sc["t_final"] / h + 0.5))
    for k in range(steps + 1):
        t = k * h
        delay = sc["jitter"] * h * g.uniform()
        if delay > 0:
            x = integrate(t, delay, held, x)
        y = x + np.array([s * g.normal() if s else 0.0 for s in sc["noise"]])
        u = ctrl.step(t, y)
        assert ctrl.status in (0, 2)  # OK, or the fallback's output (CONSTRAINT): go on
        held = min(max(u, sc["u_min"]), sc["u_max"])
        xs.append(x.copy())
        us.append(held)
        x = integrate(t + delay, h - delay, held, x)
    return np.array(xs), np.array(us)


def test_noise_jitter_saturation_disturbance_overrides_against_python_loop():
    spec, an, law, eng, binding = setup()
    sc = eng.scenarios(1)
    sc["t_final"] = 0.3
    sc["x0"] = [1.02, 0.05, -0.1]
    sc["p"] = [0.85, 1.1, 0.95]
    sc["noise"] = [1e-3, 0.0, 2e-3]
    sc["jitter"] = 0.4
    sc["u_max"] = 0.8 * float(eng.run(sc)[0]["peak_u"])  # the saturation acts
    sc["u_min"] = -sc["u_max"]
    sc["d_bias"], sc["d_amp"], sc["d_omega"], sc["d_phase"] = 0.1, 0.5, 3.0, 0.2
    sc["substeps"] = 3
    sc["seed"] = 12345678901234567
    traj, m = eng.trajectory(sc[0])
    assert int(m["status"]) == 0
    xs, us = _python_loop(spec, law, binding, sc[0])
    assert traj.x.shape == xs.shape
    assert np.max(np.abs(traj.x - xs)) <= 1e-9
    assert np.max(np.abs(traj.u - us) / np.maximum(1, np.abs(us))) <= 1e-9
    assert np.max(np.abs(traj.u)) == sc["u_max"][0]
    _metrics_match(m, metrics(traj))
    # another seed draws other noise; the same seed the same
    other = sc.copy()
    other["seed"] = 1
    assert np.max(np.abs(eng.trajectory(other[0])[0].x - traj.x)) > 1e-6
    assert eng.run(sc)[0].tobytes() == m.tobytes()


def test_early_stops_and_invalid_scenarios():
    spec, an, law, eng, binding = setup()
    sc = eng.scenarios(3)
    sc["t_final"] = 2.0
    sc["x0"][0] = [9.0, 0, 0]  # z_1(0) far beyond kb_1 = 1.5 (even with the smooth start)
    sc["x0"][1] = [1.0, 0, 0]
    sc["d_amp"][1], sc["d_omega"][1] = 400.0, 50.0  # violent disturbance: stops early
    sc["substeps"][2] = 0
    m = eng.run(sc)
    assert law.chain.fallback is not None  # the example's controller has the fallback:
    assert m["violations"][0] > 0 and m["samples"][0] > 0 and np.isfinite(m["t_violation"][0])
    assert m["status"][1] in (1, 2, 3, 4) and 0 < m["samples"][1] < 2001
    assert m["status"][2] == BAD_SCENARIO
    for k in (0, 1):
        traj, mk = eng.trajectory(sc[k])
        _metrics_match(mk, metrics(traj))
    assert traj.message.startswith(f"stopped at t = {mk['samples'] * 0.001:.4f} s")
    # without it the same loop stops at that first violation
    m2 = Engine.build(derive(replace(law.chain, fallback=None)), spec).run(sc[:1])
    assert m2["status"][0] == 2 and m2["samples"][0] == round(m["t_violation"][0] / 0.001)
    empty = sc[:1].copy()
    empty["t_final"] = -1.0
    assert math.isnan(eng.run(empty)[0]["peak_u"])  # no samples: no peak


@pytest.mark.parametrize("cc", ["gcc", "clang"])
def test_sim_c_is_strict_c99(cc, tmp_path):
    if shutil.which(cc) is None:
        pytest.skip(f"{cc} not installed")
    spec, an, law, eng, binding = setup()
    files = SimCodegen(law, spec, SPEC.name).render()
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    for src in ("paper_example_a_sim.c", "paper_example_a.c"):
        proc = subprocess.run(
            [cc, *STRICT_FLAGS, "-O2", "-c", src, "-o", src + ".o"],
            cwd=tmp_path,
            capture_output=True,
            text=True,
        )
        assert proc.returncode == 0, proc.stderr
    # the firmware controller does not depend on the simulator
    assert "_sim" not in files["paper_example_a.c"]
    assert files == SimCodegen(law, spec, SPEC.name).render()  # deterministic bytes


def test_sweep_runs_on_the_c_simulator(capsys):
    """`fxtgen sweep` (now the loop in C) prints what the binding-driven loop measures."""
    from fxtgen.analysis.analyze import analyze
    from fxtgen.report.metrics import settling_time
    from fxtgen.spec.load import load_spec

    assert main(["sweep", str(SPEC), "--x1", "0.8", "1.0", "2", "--t-final", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()[1:]
    spec = load_spec(SPEC)
    for line, x1 in zip(lines, (0.8, 1.0), strict=True):
        an = analyze(replace(spec, initial_state=(x1, *spec.initial_state[1:])))
        law = derive(replace(an.chain, plant=an.chain.nominal))
        ref = simulate(law, t_final=2.0, controller=build_temporary(law).Controller())
        cells = line.split()
        assert float(cells[0]) == x1 and float(cells[1]) == round(settling_time(ref), 3)
        assert float(cells[4]) == float(f"{np.max(np.abs(ref.u)):.3g}")


def test_build_sim_writes_a_loadable_simulator(tmp_path, capsys):
    from fxtgen.targets.sim import load_module

    assert main(["build", str(SPEC), "-o", str(tmp_path), "--sim"]) == 0
    assert "paper_example_a_sim.c/.h/.py" in capsys.readouterr().out
    d = tmp_path / "paper_example_a"
    assert (d / "libpaper_example_a.so").exists() and (d / "libpaper_example_a_sim.so").exists()
    sim = load_module(d, "paper_example_a").Simulator()  # the binding alone, as a user has it
    sc = sim.scenarios(2)
    sc["t_final"] = 0.2
    sc["x0"][1, 0] = 0.9
    spec, an, law, eng, binding = setup()
    assert sim.run(sc).tobytes() == eng.run(sc).tobytes()
    assert main(["build", str(SPEC), "-o", str(tmp_path), "--sim", "--precision", "float"]) == 1


@pytest.mark.slow
@pytest.mark.parametrize("example", ["nonaffine_benchmark", "robot_link_blf"])
def test_other_examples_equal_python_loop(example):
    """The extended-input mode (u a controller state) and the blf law through the same loop."""
    spec, an, law = prepare(str(EXAMPLES / f"{example}.yaml"))
    sc = Engine.build(law, spec).scenarios(1, "nominal")
    sc["t_final"] = 1.0
    traj, _ = Engine.build(law, spec).trajectory(sc[0])
    nominal = replace(law, chain=replace(law.chain, plant=law.chain.nominal))
    ref = simulate(nominal, t_final=1.0, controller=build_temporary(law).Controller())
    assert traj.t.size == ref.t.size == 1001
    assert np.max(np.abs(traj.x - ref.x)) <= 1e-9 and np.max(np.abs(traj.u - ref.u)) <= 1e-9
