"""The benchmark scripts run on tiny sizes and print their tables (no timing is checked)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "benchmarks"

pytestmark = [
    pytest.mark.slow,  # the benchmark scripts, each a subprocess
    pytest.mark.skipif(
        subprocess.run(["which", "gcc"], capture_output=True).returncode, reason="needs gcc"
    ),
]


def run(script: str, *args: str) -> str:
    """The script's output; no time limit (a busy host only makes it slower)."""
    proc = subprocess.run(
        [sys.executable, str(BENCH / script), *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_naive_baseline_is_the_same_law():
    sys.path.insert(0, str(BENCH))
    try:
        from naive import derive_naive
    finally:
        sys.path.remove(str(BENCH))
    import numpy as np

    from fxtgen.pipeline import prepare
    from fxtgen.sim.closed_loop import LawController

    _, an, law = prepare(str(ROOT / "examples" / "nonaffine_benchmark.yaml"))
    naive = derive_naive(an.chain)
    a, b = LawController(law), LawController(naive)
    x = np.array(an.chain.initial_state, float) + 0.01
    for k in range(5):
        ua, ub = a.step(k * 1e-3, x), b.step(k * 1e-3, x)
        assert a.status == b.status == 0
        assert abs(ua - ub) <= 1e-9 * (1 + abs(ua))
    count = sum(f.n_instructions() for f in [*naive.stages, *naive.residuals, naive.output])
    assert count > 0


def test_scaling_tiny(tmp_path):
    out = run(
        "scaling.py",
        "--max-order",
        "3",
        "--reps",
        "100",
        "--limit",
        "900",  # the per-N kill of the sweep: generous, a loaded host builds slowly
        "--out",
        str(tmp_path / "s.md"),
        "--plot",
        str(tmp_path / "s.png"),
    )
    assert "Machine:" in out
    for n in (2, 3):
        assert f"\n| {n} | " in out
    assert out.count("| held 20 s |") == 2  # the built library tracked over t_final at each N
    assert "holds its closed loop over 20 s (N = 2..3): -> met" in out
    assert "power law" in out and "exponential" in out
    assert (tmp_path / "s.png").stat().st_size > 0


@pytest.mark.skipif(
    subprocess.run(["which", "valgrind"], capture_output=True).returncode, reason="needs valgrind"
)
def test_step_cost_tiny():
    out = run(
        "step_cost.py",
        "--examples",
        "robot_link.yaml",
        "--rows",
        "40",
        "--reps",
        "1",
        "--passes",
        "1",
        "--throughput-n",
        "100000",
    )
    assert "Machine:" in out
    assert "| robot_link | 2 |" in out
    assert "instructions/step (callgrind)" in out and "| muladd |" in out
    assert "| instr ratio vs baseline peer |" in out and "| instr ratio vs strong peer |" in out


def test_param_cost_tiny():
    out = run("param_cost.py", "--examples", "robot_link.yaml", "--rows", "40")
    rows = [ln.split("|") for ln in out.splitlines() if ln.startswith("| ") and "---" not in ln]
    by = {r[1].strip(): r for r in rows[1:]}
    assert by["(none)"][2].strip() == "0" and by["kb"][2].strip() == "2"
    assert by["k, kp, kq, mu, rho_p, kb, actuator.max"][2].strip() == "13"
    # every variant at its defaults computes the folded build's u (to rounding)
    assert all(float(r[5]) <= 1e-12 for r in rows[1:])


def test_sim_throughput_tiny():
    out = run("sim_throughput.py", "--t-final", "0.02", "--reps", "1")
    for row in ("| C binding |", "| numpy reference |", "| CasADi LawController |"):
        assert row in out


def test_robustness_bench_tiny():
    out = run(
        "robustness_bench.py",
        "--spec",
        str(ROOT / "examples" / "robot_link.yaml"),
        "--cases",
        "true,delay2",
        "--law",
        "fxt",
        "--no-margin",
    )
    assert "| cold cache |" in out and "| warm cache |" in out


def test_instruction_mix_tiny():
    """Both sides' instruction classes add up to callgrind's inclusive count of the step."""
    out = run("instruction_mix.py", "--examples", "robot_link.yaml")
    rows = [ln.split("|") for ln in out.splitlines() if ln.startswith("| robot_link (double)")]
    assert [r[2].strip() for r in rows] == ["fxtgen", "strong peer"]
    for r in rows:
        step, classed = float(r[3]), float(r[4])
        assert abs(classed - step) <= 0.01 * step, r
    assert "libm calls per step: exp" in out
