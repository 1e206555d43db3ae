"""Costs that input controls are bounded up front, and a result that covers less than asked
is an error (docs/spec.md, Limits; docs/campaign.md): campaigns that would run nothing or for
ever, robustness plant steps and sweeps, Dask workers and schedulers that never answer, the
simulator's own refusal of a scenario it cannot run (no C conversion out of range), and spec
values that passed check and then failed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fxtgen.cli.main import main
from fxtgen.errors import FxtError, SpecError
from fxtgen.evaluate import campaign as C
from fxtgen.model.status import BAD_SCENARIO
from fxtgen.pipeline import prepare
from fxtgen.spec.load import load_spec, spec_from_text
from fxtgen.targets.sim import Engine

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "robot_link.yaml"
TEXT = EXAMPLE.read_text()


def spec_error(extra: str, replace: tuple[str, str] = ("", "")) -> str:
    """The one-line message of the spec ``TEXT`` (+ ``extra``) is refused with."""
    with pytest.raises(SpecError) as err:
        spec_from_text(TEXT.replace(*replace) + extra, "s.yaml")
    return str(err.value)


@pytest.fixture(scope="module")
def engine() -> Engine:
    spec, _, law = prepare(str(EXAMPLE))
    return Engine.build(law, spec, EXAMPLE.name)


# -- family: a run that ran nothing reports success --------------------------------------------


def test_t_final_beyond_a_c_long_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "c"
    code = main(["-q", "campaign", str(EXAMPLE), "--samples", "2", "--workers", "0",
                 "--t-final", "1e300", "--out", str(out)])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err and not out.exists()
    assert "1e+303 samples per run, beyond the limit of 1e+07" in err


def test_simulator_refuses_what_it_cannot_run_and_campaign_says_so(engine):
    """Scenarios past the limits reach the C only through the Python API: the C refuses them
    (status 5, nothing run, no conversion of t_final / h to an integer), the trajectory has no
    row (no allocation of 1e303 rows), and a campaign over them is an error, not P = 0."""
    sc = engine.scenarios(4)
    sc["t_final"] = [1e300, 1e5 * 1e3, np.nan, 2.0]
    sc["substeps"][3] = 2_000_000
    m = engine.run(sc)
    assert m["status"].tolist() == [BAD_SCENARIO] * 4 and m["samples"].tolist() == [0] * 4
    traj, m0 = engine.trajectory(sc[0])
    assert int(m0["status"]) == BAD_SCENARIO and traj.t.size == 0
    with pytest.raises(FxtError, match="refused by the simulator"):
        C.run(engine, C.Campaign(samples=3, t_final=1e300), workers=0)


def test_a_run_with_fewer_samples_than_asked_is_an_error(engine):
    sc = engine.scenarios(3)
    sc["t_final"] = 0.05
    m = engine.run(sc)
    assert m["samples"].tolist() == [51] * 3 and m["status"].tolist() == [0] * 3
    C.check_complete(engine, sc, m, np.ones(3, bool))  # complete: no error
    short = m.copy()
    short["samples"][1] = 50
    with pytest.raises(FxtError, match="scenario 1 ended with 50 of 51 samples"):
        C.check_complete(engine, sc, short, np.ones(3, bool))
    with pytest.raises(FxtError, match="never came back"):
        C.check_complete(engine, sc, m, np.array([True, False, True]))


# -- family: every cost that input controls is bounded up front -------------------------------


@pytest.mark.parametrize(
    "flags, words",
    [
        ({"t_final": 1e5}, "1e+08 samples per run, beyond the limit of 1e+07"),
        ({"substeps": 1_000_000}, "2e+10 RK4 steps per run, beyond the limit of 1e+08"),
        ({"samples": 1_000_000, "t_final": 20.0}, "2e+10 RK4 steps, beyond the limit of 1e+10"),
    ],
)
def test_campaign_flags_beyond_the_limits(flags, words):
    with pytest.raises(FxtError, match="Limits") as err:
        C.Campaign.from_spec(load_spec(str(EXAMPLE)), **flags)
    assert words in str(err.value)


@pytest.mark.parametrize(
    "extra, words",
    [
        ("campaign: {substeps: 2e9}\n", ":22: campaign.substeps: 2e9 is beyond the limit"),
        ("campaign: {samples: 1e12}\n", ":21: campaign.samples: 1e12 is beyond the limit"),
        ("campaign: {substeps: 100000}\n", ":11: campaign: (t_final / sample_time) x substeps"),
        ("robustness: {plant_step: 1e-12}\n", "robustness.plant_step: plant_step = 1e-12: 2e+13"),
        ("robustness:\n  plant_step: 2e-7\n  cases:\n    - {name: f, sample_time: 1}\n",
         "robustness.cases[1].sample_time: sample_time = 1: 5e+06 plant steps per sample"),
        ("robustness:\n  cases:\n    - {name: f, sample_time: 1e-6}\n",
         "robustness.cases[1].sample_time: sample_time = 1e-06: 2e+07 samples per run"),
        ("robustness:\n  cases:\n    - {name: s, x0_sweep: {count: 1000000}}\n",
         "x0_sweep.count: 1000000 is beyond the limit count <= 1000"),
    ],
)  # fmt: skip
def test_spec_costs_beyond_the_limits_are_located(extra, words):
    message = spec_error(extra)
    assert message.startswith("s.yaml:") and words in message


def test_workers_bounded_before_a_cluster_starts(capsys):
    cap = C.limits.WORKERS_PER_CPU * (__import__("os").cpu_count() or 1)
    C.check_workers(cap)
    with pytest.raises(FxtError, match=f"at most {cap} local worker processes"):
        C.check_workers(1_000_000)
    code = main(["-q", "campaign", str(EXAMPLE), "--workers", "1000000", "--samples", "2"])
    assert code == 1 and "at most" in capsys.readouterr().err


PROBE = """
import socket, sys, threading
from fxtgen.errors import FxtError
from fxtgen.evaluate.campaign import probe_scheduler

mode = sys.argv[1]
server = socket.create_server(("127.0.0.1", 0))
held = []

def serve():
    while True:
        conn, _ = server.accept()
        held.append(conn)                   # accepted, and then silent ...
        if mode == "garbage":               # ... or answering bytes that are no Dask message
            conn.sendall(bytes(range(256)) * 16)

threading.Thread(target=serve, daemon=True).start()
address = sys.argv[2] if len(sys.argv) > 2 else f"tcp://127.0.0.1:{server.getsockname()[1]}"
try:
    probe_scheduler(address, timeout=1.0)
except FxtError as exc:
    print(exc)
"""


@pytest.mark.parametrize(
    "mode, words",
    [
        ("silent", "no answer within 1 s (connection and handshake)"),
        ("garbage", "not a Dask scheduler"),
        ("silent", "not a Dask address"),
    ],
)
def test_scheduler_that_never_answers_or_is_not_one(mode, words):
    """A local server that accepts TCP and stays silent (distributed's connect timeout does not
    cover its handshake: the client used to wait for ever), one that sends garbage, and an
    address that is no URL: each a one-line error after at most the 1 s given."""
    args = [sys.executable, "-c", PROBE, mode] + (["no such : address"] if "address" in words
                                                  else [])  # fmt: skip
    proc = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert words in proc.stdout


# -- family: values that crashed, or passed check and then failed ------------------------------


@pytest.mark.parametrize(
    "extra, replace, words",
    [
        ("sensors: {noise: 1e300}\n", None, "sensors.noise: 1e300 is beyond the limit"),
        ("sensors: {noise: [2, 0]}\n", None, "noise 2 on x1 is as wide as its box"),
        ("", ("  blf: {k: 10}", "  blf: {k: 10}\n  transition: 1e300"),
         "controller.transition: 1e300 is beyond the limit transition <= 1e+06"),
        ("", ("  blf: {k: 10}", "  blf: {k: 10}\n  transition: 30"),
         "transition = 30 s is longer than simulation.t_final = 20 s"),
        ("", ("actuator: {max: 2}", "actuator: {max: 2, rate: 1e-300}"),
         "actuator.rate: 1e-300 is below the limit rate >= 1e-06"),
        ("", ("  blf: {k: 10}", "  blf: {k: 10}\n  fallback: 1e-300"),
         "controller.fallback: 1e-300 is below the limit fallback >= 1e-06"),
    ],
)  # fmt: skip
def test_values_that_used_to_crash_or_fail_later(extra, replace, words):
    message = spec_error(extra, replace or ("", ""))
    assert message.startswith("s.yaml:") and words in message and message.count("\n") == 0


def test_api_saturation_and_noise_checked():
    import casadi as ca

    from fxtgen.api import Controller, Plant

    x1, x2, u = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u")
    plant = Plant("robot", states=[x1, x2], input=u, dynamics=[x2, 2 * u - 9.8 * ca.sin(x1)],
                  box={"x1": (-0.5, 0.5), "x2": (-1, 1)}, initial_state=[0, 0])  # fmt: skip
    ctrl = Controller(plant, reference=lambda t: 0.1 * ca.sin(t), kb="auto")
    for kwargs in ({"saturation": -1.0}, {"saturation": float("nan")}, {"noise": -1e-3},
                   {"noise": float("inf")}):  # fmt: skip
        with pytest.raises(FxtError, match="saturation|noise"):
            ctrl.simulate(0.01, **kwargs)


# -- minor: the sim binding, --vary, --cases -------------------------------------------------


def test_sim_binding_refuses_u_min_above_u_max(engine):
    sc = engine.scenarios(3)
    sc["t_final"] = 0.01
    sc["u_min"], sc["u_max"] = [1.0, np.nan, -1.0], [-1.0, 1.0, 1.0]
    assert engine.run(sc)["status"].tolist() == [BAD_SCENARIO, BAD_SCENARIO, 0]


@pytest.mark.parametrize("law", ["uniform(-1e308, 1e308)", "normal(0, 1e300)", "1e300"])
def test_vary_cannot_draw_non_finite_starts(law):
    with pytest.raises(FxtError, match=r"\|value\| <= 1e\+12"):
        C.Campaign.from_spec(load_spec(str(EXAMPLE)), vary=[f"x1={law}"])


def test_empty_case_list_is_an_error_not_every_case(capsys):
    assert main(["-q", "robustness", str(EXAMPLE), "--cases", ",,,"]) == 1
    err = capsys.readouterr().err
    assert "an empty case name" in err and "Traceback" not in err


def test_sweep_t_final_beyond_the_limit(capsys):
    """The sweep's C runs would each be refused (and an empty trajectory crashed the table)."""
    code = main(["-q", "sweep", str(EXAMPLE), "--x1", "0", "0.1", "1", "--t-final", "1e300"])
    err = capsys.readouterr().err
    assert code == 1 and "1e+303 samples per run" in err and "internal error" not in err


def test_fifo_without_a_reader_is_an_error_not_a_hang(tmp_path):
    """An output named like a FIFO nobody reads: opening it to write would wait for ever."""
    import os

    fifo = tmp_path / "out.csv"
    os.mkfifo(fifo)
    args = [sys.executable, "-m", "fxtgen.cli", "-q", "simulate", str(EXAMPLE), "--t-final",
            "0.01", "--csv", str(fifo)]  # fmt: skip
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1 and "a FIFO that nobody reads" in proc.stderr
    assert "Traceback" not in proc.stderr and fifo.exists()  # still the FIFO, not replaced


@pytest.fixture(scope="module")
def private_campaign(tmp_path_factory) -> Path:
    """A 2-scenario campaign folder written under umask 077."""
    import os

    out = tmp_path_factory.mktemp("campaign") / "c"
    old = os.umask(0o077)
    try:
        code = main(["-q", "campaign", str(EXAMPLE), "--samples", "2", "--workers", "0",
                     "--t-final", "0.05", "--out", str(out)])  # fmt: skip
    finally:
        os.umask(old)
    assert code == 0
    return out


def test_campaign_folder_honours_umask_077(private_campaign):
    modes = {
        p.name: p.stat().st_mode & 0o777 for p in [private_campaign, *private_campaign.iterdir()]
    }
    assert modes.pop("c") == 0o700 and set(modes.values()) == {0o600}, modes


def test_replay_of_a_tampered_or_truncated_campaign_is_refused(private_campaign, tmp_path, capsys):
    import hashlib
    import json
    import shutil

    def replay(folder: Path) -> str:
        code = main(["-q", "simulate", str(EXAMPLE), "--scenario", f"{folder}:1"])
        err = capsys.readouterr().err
        assert code == 1 and "Traceback" not in err and "internal error" not in err, err
        return err

    assert main(["-q", "simulate", str(EXAMPLE), "--scenario", f"{private_campaign}:1"]) == 0
    capsys.readouterr()
    (results,) = [p.name for p in private_campaign.iterdir() if p.name.startswith("results.")]
    cut = tmp_path / "cut"
    shutil.copytree(private_campaign, cut)
    data = (cut / results).read_bytes()
    (cut / results).write_bytes(data[: len(data) // 2])
    assert "changed or truncated since fxtgen wrote it" in replay(cut)
    broken = tmp_path / "broken"
    shutil.copytree(private_campaign, broken)
    (broken / "campaign.json").write_text('{"files": ')
    assert "not a campaign folder of fxtgen" in replay(broken)
    # a consistent forgery (sha256 updated) whose results miss a column: unreadable, not a crash
    forged = tmp_path / "forged"
    shutil.copytree(private_campaign, forged)
    (forged / results).write_bytes(b"index,seed\n0,1\n1,2\n")
    meta = json.loads((forged / "campaign.json").read_text())
    meta["files"][results] = hashlib.sha256((forged / results).read_bytes()).hexdigest()
    (forged / "campaign.json").write_text(json.dumps(meta))
    assert "cannot be read" in replay(forged)


def test_campaign_plot_places_checked_before_the_run(tmp_path, capsys):
    """A plot that could not be written was found only after the whole campaign had run."""
    plots = tmp_path / "plots"
    plots.mkdir()
    (plots / "hist_peak_u.png").write_bytes(b"the user's own picture")
    out = tmp_path / "c"
    code = main(["-q", "campaign", str(EXAMPLE), "--samples", "2", "--workers", "0",
                 "--t-final", "0.05", "--out", str(out), "--plot", str(plots)])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1 and "refusing to overwrite" in err and "hist_peak_u.png" in err
    assert not out.exists()  # nothing ran, nothing written
    assert (plots / "hist_peak_u.png").read_bytes() == b"the user's own picture"


def test_zip_bomb_at_an_fmu_name_is_refused_without_inflating_it(tmp_path, capsys):
    """A 64 MiB modelDescription.xml deflated to 64 KiB where `fxtgen fmu` would write: it is
    not read whole (at most 16 MiB; measured 68 MB peak RSS for a 300 MiB bomb) and not
    replaced."""
    import zipfile

    bomb = tmp_path / "robot_link.fmu"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:
        with z.open("modelDescription.xml", "w", force_zip64=True) as f:
            for _ in range(64):
                f.write(bytes(1 << 20))
            f.write(b'generationTool="fxtgen 0.1.0"')
    before = bomb.read_bytes()
    assert main(["-q", "fmu", str(EXAMPLE), "-o", str(tmp_path)]) == 1
    assert "not an FMU written by fxtgen" in capsys.readouterr().err
    assert bomb.read_bytes() == before
