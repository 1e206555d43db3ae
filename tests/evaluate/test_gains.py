"""`fxtgen check --gains` (fxtgen/evaluate/gain_search.py): the first gain scale whose nominal
loop is stable at h and 2 h; the search logic with scripted trials, and one real search in C."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from specs import spec_text

from fxtgen.evaluate import gain_search as G
from fxtgen.spec.load import spec_from_text

ROOT = Path(__file__).resolve().parents[2]


def scripted(stable: dict[tuple[float, float], bool], seen: list):
    """A trial that is stable when ``stable[(k of step 1, h)]`` says so (default unstable)."""

    def run(law, h):
        key = (law.chain.steps[0].kq, round(h, 9))
        seen.append((key, law.chain.plant == law.chain.nominal))
        ok = stable.get(key, False)
        return {"stable": ok, "why": "ok" if ok else f"diverged at h = {h:g}"}

    return run


def test_first_scale_stable_at_h_and_twice_h_is_chosen():
    spec = spec_from_text(spec_text("affine2", kb="auto", kp=[1.0, 2.0], kq=1.0), "tiny.yaml")
    h = spec.controller.sample_time
    seen: list = []
    # x 1 unstable at 2 h, x 0.5 unstable at h, x 2 stable at both
    run = scripted({(1.0, h): True, (0.5, 2 * h): True, (2.0, h): True, (2.0, 2 * h): True}, seen)
    choice = G.choose_gains(spec, "tiny.yaml", run=run)
    assert choice["met"] and choice["scale"] == 2.0
    assert choice["gains"] == {"k": 2.0, "kp": (2.0, 4.0), "kq": 2.0}
    assert [r["scale"] for r in choice["tried"]] == [1.0, 0.5, 2.0]
    assert [k for k, _ in seen] == [
        (1.0, h),
        (1.0, 2 * h),
        (0.5, h),
        (0.5, 2 * h),
        (2.0, h),
        (2.0, 2 * h),
    ]
    assert all(nominal for _, nominal in seen)  # the nominal loop is what is judged
    line = G.describe(choice, h)
    assert "x 2 of the spec's: k: 2, kp: [2, 4], kq: 2" in line
    assert "x 1: diverged at h = 0.002" in line and "x 0.5: diverged at h = 0.001" in line


def test_k_is_floored_and_none_met_keeps_the_spec():
    spec = spec_from_text(spec_text("affine2", k=1.0), "tiny.yaml")
    assert G.scaled_spec(spec, 0.25).controller.k == G.K_MIN  # 0.25 < 1/2: floored
    assert G.scaled_spec(spec, 4.0).controller.k == 4.0
    seen: list = []
    choice = G.choose_gains(spec, "tiny.yaml", run=scripted({}, seen))
    assert not choice["met"] and choice["gains"] == {"k": 1.0, "kp": 1.0, "kq": 1.0}
    assert [r["scale"] for r in choice["tried"]] == list(G.SCALES)
    assert "the spec's gains are kept" in G.describe(choice, spec.controller.sample_time)


@pytest.mark.slow  # over 6 s on a busy 2-core host
def test_check_gains_on_the_robot_link():
    """h = 1 ms: the spec's gains already give a margin >= 2 ms (measured 22.6 ms)."""
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "fxtgen.cli",
            "-q",
            "check",
            "--no-margin",
            "--gains",
            "examples/robot_link.yaml",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert (
        "gains for h = 1 ms (sample-time margin >= 2 h): x 1 of the spec's: k: 1, kp: 2, kq: 1\n"
    ) in out.stdout
