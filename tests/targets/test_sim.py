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
from fxtgen.model.status import BAD_SCENARIO
from fxtgen.pipeline import prepare
from fxtgen.report.metrics import metrics
from fxtgen.sim.closed_loop import simulate
from fxtgen.targets.sim import SIM_OPT, Engine, code_of, compile_object
from fxtgen.targets.sim_codegen import SimCodegen, _plant_function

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


def _python_loop(spec, law, binding, sc) -> tuple[np.ndarray, ...]:
    """The scenario's closed loop in Python, as templates/sim.h.j2 documents it: (x at each
    sample, u, the measurement y, the plant's input u_plant from each sample on)."""
    f = _plant_function(spec, spec.plant or spec.dynamics, "plant")
    h = law.chain.sample_time
    ctrl = binding.Controller()
    g = _Xoshiro(int(sc["seed"]))
    x = np.array(sc["x0"], float)
    p = np.array(sc["p"], float)
    u0 = min(max(0.0, sc["u_min"]), sc["u_max"])
    act = {"cmd": u0, "a0": u0, "t0": 0.0}  # command since t0, the lag's output at t0
    pending = [u0] * int(sc["delay"])
    lag, c = float(sc["lag"]), math.exp(-2 * math.pi * sc["noise_hz"] * h)
    n = np.zeros(x.size)

    def lagged(t):
        if lag == 0:
            return act["cmd"]
        return act["cmd"] + (act["a0"] - act["cmd"]) * math.exp(-(t - act["t0"]) / lag)

    def plant_input(t):
        gain = (1 + sc["gain_rate"] * t) * (1 + sc["gain_step"] if t >= sc["gain_step_t"] else 1)
        return gain * lagged(t)

    def rhs(t, x):
        v = (
            plant_input(t)
            + sc["d_bias"]
            + sc["d_amp"] * math.sin(sc["d_omega"] * t + sc["d_phase"])
        )
        return np.asarray(f(t, x, v, p), float).ravel()

    def integrate(t0, span, x):
        count = max(1, math.ceil(int(sc["substeps"]) * span / h))
        dt = span / count
        for j in range(count):
            t = t0 + j * dt
            k1 = rhs(t, x)
            k2 = rhs(t + dt / 2, x + dt / 2 * k1)
            k3 = rhs(t + dt / 2, x + dt / 2 * k2)
            k4 = rhs(t + dt, x + dt * k3)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    xs, us, ys, ups = [], [], [], []
    steps = int(math.floor(sc["t_final"] / h + 0.5))
    for k in range(steps + 1):
        t = k * h
        late = sc["jitter"] * h * g.uniform()
        if late > 0:
            x = integrate(t, late, x)
        y = x.copy()
        for j, sigma in enumerate(sc["noise"]):
            if sigma:
                w = sigma * g.normal()
                n[j] = c * n[j] + math.sqrt(1 - c * c) * w if sc["noise_hz"] > 0 and k else w
                y[j] += n[j]
        y = y + sc["bias"]
        q = np.asarray(sc["quant"], float)
        y = np.where(q > 0, q * np.floor(y / np.where(q > 0, q, 1) + 0.5), y)
        u = ctrl.step(t, y)
        assert sc["hold"] or ctrl.status in (0, 2)  # OK, or the fallback's output: go on
        u = min(max(u, sc["u_min"]), sc["u_max"])
        if pending:
            pending.append(u)
            u_new = pending.pop(0)
        else:
            u_new = u
        act.update(a0=lagged(t + late), t0=t + late, cmd=u_new)
        xs.append(x.copy())
        us.append(u)
        ys.append(y)
        ups.append(plant_input(t + late))
        x = integrate(t + late, h - late, x)
    return np.array(xs), np.array(us), np.array(ys), np.array(ups)


def _columns(eng, sc) -> dict[str, np.ndarray]:
    """The C's trajectory rows of one scenario by column name (templates/sim.h.j2)."""
    m, rows = eng.sim.trajectory(sc)
    names = eng.module.COLUMNS
    out = {name: rows[:, j] for j, name in enumerate(names)}
    out["y"] = rows[:, [names.index(f"y_{s}") for s in eng.module.STATES]]
    out["x"] = rows[:, [names.index(f"x_{s}") for s in eng.module.STATES]]
    return {**out, "metrics": m}


@pytest.mark.slow  # over 6 s on a busy 2-core host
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
    xs, us, _, _ = _python_loop(spec, law, binding, sc[0])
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


def _quiet(eng, t_final: float = 0.3) -> np.ndarray:
    """One scenario of the paper example over t_final, every departure off."""
    sc = eng.scenarios(1)
    sc["t_final"] = t_final
    return sc


def test_delay_lag_gain_bias_adc_colour_hold_against_python_loop():
    """Every fault of a real loop at once against the Python loop of the header's words."""
    spec, an, law, eng, binding = setup()
    sc = _quiet(eng)
    sc["x0"] = [1.02, 0.05, -0.1]
    sc["noise"] = [1e-3, 0.0, 2e-3]
    sc["noise_hz"] = 5.0
    sc["jitter"] = 0.3
    sc["delay"] = 3
    sc["lag"] = 0.004
    sc["gain_rate"], sc["gain_step"], sc["gain_step_t"] = 0.5, -0.4, 0.15
    sc["bias"] = [0.01, -0.02, 0.03]
    sc["quant"] = [4 / 2**12, 4 / 2**12, 12 / 2**12]
    sc["substeps"] = 2
    sc["hold"] = 1
    sc["seed"] = 7
    c = _columns(eng, sc[0])
    assert int(c["metrics"]["status"]) == 0 and c["t"].size == 301
    xs, us, ys, ups = _python_loop(spec, law, binding, sc[0])
    assert np.max(np.abs(c["x"] - xs)) <= 1e-9
    assert np.max(np.abs(c["u"] - us) / np.maximum(1, np.abs(us))) <= 1e-9
    assert np.max(np.abs(c["y"] - ys)) <= 1e-9
    assert np.max(np.abs(c["u_plant"] - ups) / np.maximum(1, np.abs(ups))) <= 1e-9
    # the faults act: without them the loop is another one
    assert np.max(np.abs(c["x"] - _columns(eng, _quiet(eng)[0])["x"])) > 1e-3


def test_delay_of_d_samples_shifts_the_plant_input_by_d():
    spec, an, law, eng, binding = setup()
    sc = _quiet(eng)
    sc["delay"] = 5
    c = _columns(eng, sc[0])
    assert np.array_equal(c["u_plant"][5:], c["u"][:-5])
    assert np.array_equal(c["u_plant"][:5], np.zeros(5))  # the output of the initial state
    sc["delay"] = 0
    c0 = _columns(eng, sc[0])
    assert np.array_equal(c0["u_plant"], c0["u"])


def test_lag_follows_each_held_command_by_exp_of_t_over_T():
    """First-order lag: from a_k, a command held over one sample h gives
    a_(k+1) = u_k + (a_k - u_k) exp(-h / T) (the exact step response)."""
    spec, an, law, eng, binding = setup()
    sc = _quiet(eng)
    sc["lag"] = 0.01
    c = _columns(eng, sc[0])
    a, u = c["u_plant"], c["u"]
    want = u[:-1] + (a[:-1] - u[:-1]) * math.exp(-0.001 / 0.01)
    assert np.max(np.abs(a[1:] - want) / np.maximum(1, np.abs(want))) <= 1e-13
    assert a[0] == 0.0 and np.max(np.abs(a - u)) > 0.1  # it lags


def test_gain_drift_and_step_scale_the_plant_input():
    spec, an, law, eng, binding = setup()
    sc = _quiet(eng)
    sc["gain_rate"], sc["gain_step"], sc["gain_step_t"] = 0.5 / 0.3, -0.4, 0.1
    c = _columns(eng, sc[0])
    t = c["t"]
    gain = (1 + 0.5 / 0.3 * t) * np.where(t >= 0.1, 0.6, 1.0)
    np.testing.assert_allclose(c["u_plant"], gain * c["u"], rtol=1e-15, atol=0)


def test_adc_rounds_to_its_step_and_bias_offsets():
    spec, an, law, eng, binding = setup()
    sc = _quiet(eng)
    q = np.array([4, 4, 12]) / 2.0**12  # the paper example's box widths over 12 bits
    sc["quant"] = q
    c = _columns(eng, sc[0])
    codes = c["y"] / q
    assert np.max(np.abs(codes - np.round(codes))) <= 1e-9
    assert np.all(np.abs(c["y"] - c["x"]) <= q / 2 * (1 + 1e-12))
    assert np.max(np.abs(c["y"] - c["x"]) / q) > 0.4  # the resolution shows
    sc["quant"] = 0.0
    sc["bias"] = [0.04, 0.0, -0.12]
    c = _columns(eng, sc[0])
    np.testing.assert_allclose(
        c["y"] - c["x"], np.tile([0.04, 0.0, -0.12], (301, 1)), rtol=0, atol=1e-15
    )


def test_coloured_noise_is_the_white_draws_low_passed():
    """noise_hz: n_k = c n_(k-1) + sqrt(1 - c^2) w_k over the very draws w_k of white noise
    (same seed), c = exp(-2 pi f h); the same standard deviation."""
    spec, an, law, eng, binding = setup()
    sc = _quiet(eng, 20.0)
    sc["noise"] = [1e-3, 1e-3, 3e-3]
    white = _columns(eng, sc[0])
    sc["noise_hz"] = 5.0
    coloured = _columns(eng, sc[0])
    w = white["y"] - white["x"]
    n = coloured["y"] - coloured["x"]
    c = math.exp(-2 * math.pi * 5.0 * 0.001)
    want = np.empty_like(w)
    want[0] = w[0]
    for k in range(1, w.shape[0]):
        want[k] = c * want[k - 1] + math.sqrt(1 - c * c) * w[k]
    assert np.max(np.abs(n - want)) <= 1e-15
    assert np.std(n, axis=0) == pytest.approx([1e-3, 1e-3, 3e-3], rel=0.15)
    lag1 = [np.corrcoef(n[1:, j], n[:-1, j])[0, 1] for j in range(3)]
    assert lag1 == pytest.approx([c] * 3, abs=0.01)


def test_hold_goes_on_through_faults_and_escape_stops():
    """hold = 1: a fault no longer stops the run; the plant gets the controller's output (its
    last good one on a CONSTRAINT without the fallback). escape: status 6 once |x_j| > it."""
    spec, an, law, eng, binding = setup()
    strict = Engine.build(derive(replace(law.chain, fallback=None)), spec)
    sc = _quiet(strict, 2.0)
    sc["x0"] = [1.0, 0.0, 0.0]
    # pushes z_i past kb_i: CONSTRAINT (100 no longer does since gains: auto damps the coupling;
    # 1000 drives the plant out at the fault's own sample since the last step is patched)
    sc["d_amp"], sc["d_omega"] = 400.0, 3.0
    stopped = strict.run(sc)[0]
    k = int(stopped["samples"])
    assert stopped["status"] == 2 and 0 < k < 2000
    sc["hold"] = 1
    c = _columns(strict, sc[0])
    status = c["status"].astype(int)
    assert (
        status[k] == 2
        and c["t"].size > k + 1
        and np.all(c["x"][:k] == _columns(strict, replace_field(sc, "hold", 0)[0])["x"][:k])
    )
    good = np.flatnonzero(status == 0)
    for j in np.flatnonzero(status != 0):
        assert c["u"][j] == c["u"][good[good < j][-1]]  # the last good output, held
    sc["escape"] = [2.5, 2.5, 7.0]
    c = _columns(strict, sc[0])
    assert int(c["metrics"]["status"]) == 6 and c["t"].size < 2001
    assert np.all(np.abs(c["x"]) <= [2.5, 2.5, 7.0])  # every sample before it left


def replace_field(sc: np.ndarray, key: str, value) -> np.ndarray:
    out = sc.copy()
    out[key] = value
    return out


@pytest.mark.parametrize("cc", ["gcc", "clang"])
@pytest.mark.slow  # over 6 s on a busy 2-core host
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


@pytest.mark.slow  # over 6 s on a busy 2-core host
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


@pytest.mark.slow  # over 6 s on a busy 2-core host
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


def test_code_of_blanks_comments_only():
    """The object key's text: comments become one space, literals stay; a comment gcc warns
    about, an open comment or __LINE__ keep the text whole (it must reach the compiler)."""
    assert code_of("a /* x\ny */ b // c\nd \"/*\" '/'") == "a /* x\ny */ b // c\nd \"/*\" '/'"
    assert code_of("a /* x\ny */ b // c\nd '\"'") == "a   b  \nd '\"'"
    for whole in ("/* a /* b */ x", "x // y \\\nz", "x /* open", "int n = __LINE__; /* c */"):
        assert code_of(whole) == whole


def test_objects_shared_by_headers_that_differ_in_comments(tmp_path):
    """Two loops whose headers differ only in comments (the battery's law variants' gain notes)
    compile once: the object is what gcc gives the second one's files; a header that differs in
    code compiles its own."""
    source = '#include "k.h"\ndouble f(double x) { return K_GAIN * x; }\n'
    headers = {
        "a": "/* gains: k 1.5\n   (from the budget) */\n#define K_GAIN 1.5\n",
        "b": "/* gains: k 1.5 (the spec's) */\n#define K_GAIN 1.5\n",
        "c": "/* gains: k 1.5 */\n#define K_GAIN 2.5\n",
    }
    objects = {}
    for name, header in headers.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "k.c").write_text(source)
        (tmp_path / name / "k.h").write_text(header)
        objects[name] = compile_object(tmp_path / name, "k.c", ("k.h",))
    assert objects["a"] == objects["b"] != objects["c"]
    fresh = [*STRICT_FLAGS, SIM_OPT, "-fPIC", "-c", "k.c"]
    subprocess.run(["cc", *fresh], cwd=tmp_path / "b", check=True)
    assert (tmp_path / "b" / "k.o").read_bytes() == objects["a"].read_bytes()
