"""`fxtgen campaign`: distributions, scenario draws, summary statistics, Dask runs, replay.

Dask: 1 vs 2 local worker processes give byte-identical Parquet; a real `dask scheduler` and
two `dask worker` processes started here run a campaign submitted with --scheduler.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from fxtgen.cli import main
from fxtgen.errors import FxtError, SpecError
from fxtgen.evaluate import campaign as C
from fxtgen.model.problem import Where
from fxtgen.pipeline import prepare
from fxtgen.spec.load import spec_from_text
from fxtgen.spec.scenarios import draw, parse_distribution
from fxtgen.targets.sim import Engine

pytestmark = pytest.mark.slow  # Dask clusters and C simulator builds

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
SPEC = EXAMPLES / "paper_example_a.yaml"
CAMPAIGN = """
campaign:
  samples: 6
  seed: 7
  t_final: 0.4
  vary:
    x1: around(0.1)
    s1: normal(0.8, 0.05, 0.7, 0.9)
    noise.x1: uniform(0, 1e-3)
    jitter: uniform(0, 0.3)
    disturbance: uniform(0, 0.2)
"""


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("spec") / "paper_example_a.yaml"
    path.write_text(SPEC.read_text() + CAMPAIGN)
    return path


@pytest.fixture(scope="module")
def engine(spec_file):
    spec, _, law = prepare(str(spec_file))
    return spec, Engine.build(law, spec, spec_file.name)


def test_distributions_and_spec_errors():
    w = Where("f.yaml", 3, 5, "campaign.vary.x1")
    d = parse_distribution("normal(1, 1/2, 0, 2)", w)
    r = np.linspace(0, 0.999, 50)
    v = d.value(r, 0.0)
    assert np.all((v >= 0) & (v <= 2)) and np.all(np.diff(v) > 0)
    # inverse CDF of the truncated normal: its CDF at v gives r back
    cdf = (stats.norm.cdf(v, 1, 0.5) - stats.norm.cdf(0, 1, 0.5)) / (
        stats.norm.cdf(2, 1, 0.5) - stats.norm.cdf(0, 1, 0.5)
    )
    assert np.max(np.abs(cdf - r)) < 1e-9
    assert list(parse_distribution("around(0.25)", w).value(np.array([0, 0.5]), 1.0)) == [0.75, 1.0]
    assert parse_distribution("sqrt(4)", w).value(np.zeros(1), 0)[0] == 2.0
    bad = SPEC.read_text() + CAMPAIGN.replace(
        "jitter: uniform(0, 0.3)", "jitter: uniform(0, 1.5)"
    ).replace("x1: around(0.1)", "x9: around(0.1)")
    with pytest.raises(SpecError) as err:
        spec_from_text(bad, "s.yaml")
    lines = str(err.value).splitlines()
    assert lines[0].startswith("s.yaml:") and "campaign.vary.x9: cannot vary 'x9'" in lines[0]
    assert "jitter" in lines[1] and "[0, 1)" in lines[1]
    with pytest.raises(SpecError, match="need lo < hi"):
        parse_distribution("uniform(2, 1)", w)


def test_vary_flags_one_line_errors(spec_file, capsys):
    assert main(["campaign", str(spec_file), "--vary", "x1=uniform(1)", "--workers", "0"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--vary x1=uniform(1)" in err and "takes 2" in err
    assert main(["campaign", str(spec_file), "--vary", "noise=-1"]) == 1
    assert "noise" in capsys.readouterr().err


def test_draws_depend_only_on_seed_and_index(engine):
    spec, eng = engine
    cfg = C.Campaign.from_spec(spec, vary=["x2=normal(0, 0.1)"])
    whole = draw(eng, cfg.seed, 0, 6, cfg.vary, t_final=cfg.t_final)
    parts = np.concatenate(
        [
            draw(eng, cfg.seed, a, b, cfg.vary, t_final=cfg.t_final)
            for a, b in ((0, 1), (1, 4), (4, 6))
        ]
    )
    assert whole.tobytes() == parts.tobytes()
    assert len(set(whole["seed"].tolist())) == 6
    assert np.all(np.abs(whole["x0"][:, 0] - 1.0) <= 0.1)
    assert np.all((whole["p"][:, 0] >= 0.7) & (whole["p"][:, 0] <= 0.9))
    assert np.all(whole["p"][:, 1] == 1.2)  # not varied: the true plant's value
    assert np.all(whole["noise"][:, 1:] == 0) and np.all(whole["noise"][:, 0] <= 1e-3)


def test_clopper_pearson_upper_bound():
    for n in (10, 300, 10000):
        assert C.clopper_pearson_upper(0, n) == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-12)
        assert C.clopper_pearson_upper(n, n) == 1.0
    for k, n in ((1, 10), (7, 200), (50, 1000)):
        p = C.clopper_pearson_upper(k, n)  # P(X <= k | p) = 5 % defines the bound
        assert stats.binom.cdf(k, n, p) == pytest.approx(0.05, rel=1e-9)


def test_summary_quantiles_and_worst():
    n = 40
    rng = np.random.default_rng(1)
    ts = rng.uniform(0.5, 2, n)
    ts[[3, 17]] = np.nan  # never settled
    cols = {
        "index": np.arange(n),
        "seed": np.arange(n, dtype=np.uint64) + 100,
        "status": np.zeros(n, int),
        "settling_time": ts,
        "peak_u": rng.uniform(1, 9, n),
        "tv_u": rng.uniform(1, 9, n),
        "max_z_over_kb_1": rng.uniform(0, 1, n),
        "err_after_10": rng.uniform(0, 1, n),
        "violation": np.zeros(n, bool),
        "fault": np.zeros(n, bool),
    }
    cols["status"][5], cols["violation"][5], cols["fault"][[8, 9]] = 2, True, True
    s = C.summarize(cols, 20.0)
    assert s["violation"]["count"] == 1 and s["fault"]["count"] == 2
    assert s["fault"]["upper_95"] == pytest.approx(stats.beta.ppf(0.95, 3, 38))
    finite = np.sort(ts[np.isfinite(ts)])
    assert s["quantiles"]["settling_time"]["0.5"] == finite[math.ceil(0.5 * n) - 1]
    assert s["quantiles"]["settling_time"]["0.95"] == finite[-1]
    assert s["quantiles"]["settling_time"]["0.99"] is None  # the two unsettled: the top 5 %
    assert [w["index"] for w in s["worst"]["settling_time"][:2]] == [3, 17]
    assert s["worst"]["settling_time"][0]["seed"] == 103
    assert s["worst"]["max_z_over_kb"][0]["index"] == 5  # stopped by the constraint
    top = int(np.argmax(cols["peak_u"]))
    assert s["worst"]["peak_u"][0] == {
        "index": top,
        "seed": 100 + top,
        "value": float(cols["peak_u"][top]),
    }
    json.dumps(s, allow_nan=False)


def test_campaign_replay_and_csv_fallback(engine, spec_file, tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    assert (
        main(
            [
                "campaign",
                str(spec_file),
                "--workers",
                "0",
                "--out",
                str(out),
                "--plot",
                str(tmp_path / "plots"),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "P(constraint violation" in text and "95 % upper bound" in text
    cols = C.read_results(out)
    assert cols["index"].tolist() == list(range(6)) and np.all(cols["t_final"] == 0.4)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["samples"] == 6 and "err_after_0.4" not in summary["quantiles"]
    assert {p.name for p in (tmp_path / "plots").iterdir()} >= {
        "hist_settling_time.png",
        "scatter_peak_u.png",
        "scatter_settling_time.png",
    }
    k = int(np.argmax(cols["peak_u"]))
    csv = tmp_path / "k.csv"
    assert main(["simulate", str(spec_file), "--scenario", f"{out}:{k}", "--csv", str(csv)]) == 0
    assert "the same numbers as the campaign" in capsys.readouterr().out
    u = np.loadtxt(csv, delimiter=",", skiprows=1, usecols=6)
    assert np.max(np.abs(u)) == cols["peak_u"][k]
    # without pyarrow: CSV, read back to the same columns, replayable too
    monkeypatch.setattr(C, "_have_pyarrow", lambda: False)
    out2 = tmp_path / "run_csv"
    meta = json.loads((out / "campaign.json").read_text())
    spec, eng = engine
    result = C.CampaignRun(cols, summary, meta["t_final"], {})
    C.write_campaign(out2, C.campaign_files(spec, C.Campaign.from_spec(spec), result))
    assert (out2 / "results.csv").exists() and not (out2 / "results.parquet").exists()
    cols2 = C.read_results(out2)
    for key, v in cols.items():
        assert np.array_equal(v, cols2[key], equal_nan=v.dtype.kind == "f"), key
    assert main(["simulate", str(spec_file), "--scenario", f"{out2}:{k}"]) == 0
    capsys.readouterr()
    # a directory fxtgen did not write is never replaced; a wrong index is one line
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    assert (
        main(["campaign", str(spec_file), "--workers", "0", "--out", str(tmp_path / "mine")]) == 1
    )
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"
    assert main(["simulate", str(spec_file), "--scenario", f"{out}:99"]) == 1
    assert "scenarios 0..5" in capsys.readouterr().err


HEAVY = ("casadi", "scipy", "fxtgen.codegen.build", "fxtgen.derive.law")


def test_the_task_module_imports_no_casadi_nor_scipy():
    """What a worker imports to run a campaign's tasks: numpy and the simulator's loader, not
    the code generator, CasADi or scipy (a second each of every worker's start)."""
    code = (
        f"import sys, fxtgen.evaluate.campaign; print([n for n in {HEAVY!r} if n in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.slow
def test_local_workers_load_the_simulator_without_casadi(engine):
    """The local workers (forked from the worker server, C.start_worker_server) load the
    cached simulator and draw uniform laws with none of HEAVY imported; a normal law's draw
    imports scipy where it runs."""

    def loaded(names: tuple[str, ...]) -> list[str]:  # sent by value: not this module's import
        import sys

        return [n for n in names if n in sys.modules]

    spec, eng = engine

    def law(text: str) -> dict:  # the spec's own campaign section has a truncated normal
        return {"x1": parse_distribution(text, Where("test"))}

    uniform = C.Campaign(samples=4, vary=law("uniform(0.5, 1.5)"), t_final=0.01)
    client, cluster = C.dask_client(2, None)
    try:
        src = client.scatter(eng.sources, broadcast=True)
        client.gather([client.submit(C.warm_up, src, uniform, pure=False) for _ in range(2)])
        assert list(client.run(loaded, HEAVY).values()) == [[], []]
        cols = C.run(eng, uniform, workers=0)[0]
        chunk = client.submit(C.run_chunk, src, uniform, 0, 4, pure=False).result()
        assert np.array_equal(chunk[2]["t_end"], cols["t_end"])
        normal = C.Campaign(samples=2, vary=law("normal(1, 0.1)"), t_final=0.01)
        client.gather([client.submit(C.warm_up, src, normal, pure=False) for _ in range(2)])
        assert ["scipy"] in client.run(loaded, ("scipy",)).values()
    finally:
        client.close()
        cluster.close()


@pytest.mark.slow
def test_one_and_two_workers_give_identical_parquet(engine):
    spec, eng = engine
    cfg = C.Campaign.from_spec(spec, chunk=2)
    files = [C.results_bytes(C.run(eng, cfg, workers=w)[0]) for w in (1, 2)]
    assert files[0][0] == "results.parquet" and files[0] == files[1]


@pytest.mark.slow
def test_real_scheduler_and_two_workers(engine, spec_file, tmp_path):
    scheduler_file = tmp_path / "scheduler.json"
    dask = [sys.executable, "-m", "dask"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs = [
        subprocess.Popen(
            [
                *dask,
                "scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--no-dashboard",
                "--scheduler-file",
                str(scheduler_file),
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    ]
    try:
        deadline = time.time() + 60
        while not scheduler_file.exists() and time.time() < deadline:
            time.sleep(0.2)
        for _ in range(2):
            procs.append(
                subprocess.Popen(
                    [
                        *dask,
                        "worker",
                        "--scheduler-file",
                        str(scheduler_file),
                        "--nthreads",
                        "1",
                        "--no-dashboard",
                        "--name",
                        f"w{len(procs)}",
                    ],
                    env=env,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
        address = json.loads(scheduler_file.read_text())["address"]
        from distributed import Client

        with Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=90)
            assert len(client.nthreads()) == 2
        assert (
            main(
                [
                    "campaign",
                    str(spec_file),
                    "--scheduler",
                    address,
                    "--chunk",
                    "1",
                    "--out",
                    str(tmp_path / "remote"),
                ]
            )
            == 0
        )
        spec, eng = engine
        local = C.results_bytes(C.run(eng, C.Campaign.from_spec(spec), workers=0)[0])[1]
        assert (tmp_path / "remote" / "results.parquet").read_bytes() == local
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
    assert all(p.poll() is not None for p in procs)
    with pytest.raises(FxtError, match="cannot reach the Dask scheduler"):
        C.dask_client(None, "tcp://127.0.0.1:1", timeout=2)
