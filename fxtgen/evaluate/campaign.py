"""`fxtgen campaign`: Monte-Carlo closed loops on Dask, results as Parquet, a summary.

The closed loop runs in C (:mod:`fxtgen.targets.sim`); scenarios are drawn from the campaign's
distributions (:mod:`fxtgen.spec.scenarios`) on the workers, in chunks of consecutive indices, so a
task carries only (sources, settings, start, stop) and the scheduler is not the bottleneck.
Results come back per chunk and are put in index order, so they are identical whatever the
number of workers. Python API::

    from fxtgen.evaluate.campaign import Campaign, run, summarize
    from fxtgen.targets.sim import Engine
    engine = Engine.build(law, spec)                    # spec, _, law =
    fxtgen.pipeline.prepare(path)
    cfg = Campaign.from_spec(spec, samples=2000, vary=["x1=uniform(0.5, 1.5)"])
    columns, timing = run(engine, cfg, workers=2)       # or scheduler="tcp://host:8786"
    summary = summarize(columns, t_final=20.0)
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fxtgen import progress
from fxtgen.errors import FxtError, SpecError
from fxtgen.model.problem import Spec, Where
from fxtgen.model.settings import Distribution
from fxtgen.model.status import (
    BAD_SCENARIO,
    CODES,
    STATUS_CONSTRAINT,
    STATUS_OK,
    STATUS_TEXT,
)
from fxtgen.output import Folder, check_folder, manifest_files, sha256_of, write_folder
from fxtgen.report.metrics import ERROR_AFTER_TIMES
from fxtgen.spec import limits
from fxtgen.spec.scenarios import check_varied, draw, parse_distribution
from fxtgen.targets.sim import Engine, Sources
from fxtgen.version import __version__

RESULTS = ("results.parquet", "results.csv")
#: what the status column's values are (the step's codes, then the simulator's own)
STATUS_LEGEND = ", ".join(f"{c.value} {c.name}" for c in CODES.step + CODES.simulator[1:])
QUANTILES = (0.5, 0.9, 0.95, 0.99, 1.0)
WORST = 5
#: Seconds a Dask scheduler has to answer (connection and handshake).
SCHEDULER_TIMEOUT = 20.0


@dataclass(frozen=True)
class Campaign:
    """What to run: ``samples`` scenarios drawn with ``seed`` from ``vary``."""

    samples: int
    seed: int = 0
    vary: dict[str, Distribution] = field(default_factory=dict)
    model: str = "true"
    t_final: float | None = None
    substeps: int = 1
    chunk: int | None = None

    @classmethod
    def from_spec(
        cls,
        spec: Spec,
        *,
        samples: int | None = None,
        seed: int | None = None,
        vary: Sequence[str] = (),
        model: str | None = None,
        t_final: float | None = None,
        substeps: int | None = None,
        chunk: int | None = None,
    ) -> Campaign:
        """The spec's `campaign:` section, overridden by the command line's values and
        ``--vary NAME=LAW`` flags."""
        c = spec.campaign
        laws = dict(c.vary)
        values = (
            {**spec.parameters, **spec.plant_parameters}
            if (model or c.model) == "true"
            else spec.parameters
        )
        for flag in vary:
            name, sep, text = flag.partition("=")
            where = Where(f"--vary {flag}")
            if not sep or not name.strip():
                raise FxtError(f"--vary {flag}: expected NAME=LAW, e.g. x1=uniform(0.5, 1.5)")
            try:
                law = parse_distribution(text, where)
                check_varied(
                    name.strip(),
                    law,
                    spec.states,
                    spec.parameters,
                    spec.initial_state,
                    values,
                    where,
                    spec.tunable,
                )
            except SpecError as exc:
                raise FxtError(str(exc)) from None
            laws[name.strip()] = law

        def pick(given, own):
            return given if given is not None else own

        cfg = cls(
            samples=int(pick(samples, c.samples)),
            seed=int(pick(seed, c.seed)),
            vary=laws,
            model=pick(model, c.model),
            t_final=pick(t_final, c.t_final),
            substeps=int(pick(substeps, c.substeps)),
            chunk=pick(chunk, c.chunk),
        )
        if cfg.samples < 1 or cfg.substeps < 1 or cfg.seed < 0 or (cfg.chunk or 1) < 1:
            raise FxtError("--samples, --substeps and --chunk must be >= 1, --seed >= 0")
        if cfg.t_final is not None and not (math.isfinite(cfg.t_final) and cfg.t_final > 0):
            raise FxtError(f"--t-final {cfg.t_final}: must be a number > 0")
        t_run = cfg.t_final if cfg.t_final is not None else spec.simulation.t_final
        problem = limits.run_cost_problem(
            cfg.samples, t_run, spec.controller.sample_time, cfg.substeps
        )
        if problem is not None:
            raise FxtError(
                f"campaign: {problem} (docs/spec.md, Limits): lower --samples, --t-final or "
                f"--substeps"
            )
        return cfg

    def settings(self) -> dict:
        """JSON-ready description (campaign.json)."""
        return {
            "samples": self.samples,
            "seed": self.seed,
            "model": self.model,
            "t_final": self.t_final,
            "substeps": self.substeps,
            "vary": {k: v.text for k, v in sorted(self.vary.items())},
        }


def run_chunk(src: Sources, cfg: Campaign, start: int, stop: int) -> tuple:
    """Scenarios start..stop-1 drawn and run (a Dask task; also usable in-process)."""
    t0, c0 = time.perf_counter(), time.process_time()
    eng = Engine.from_sources(src)
    sc = draw(
        eng,
        cfg.seed,
        start,
        stop,
        cfg.vary,
        model=cfg.model,
        t_final=cfg.t_final,
        substeps=cfg.substeps,
    )
    m = eng.run(sc)
    return start, sc, m, (time.perf_counter() - t0, time.process_time() - c0)


def warm_up(src: Sources, cfg: Campaign) -> None:
    """Compile or load the simulator and import what drawing ``cfg``'s scenarios needs (scipy
    for the normal laws only), once per worker."""
    Engine.from_sources(src)
    for law in cfg.vary.values():
        law.value(np.full(1, 0.5), 0.0)


def _chunks(samples: int, workers: int, chunk: int | None) -> list[tuple[int, int]]:
    size = chunk or max(1, min(250, math.ceil(samples / (8 * max(1, workers)))))
    return [(a, min(a + size, samples)) for a in range(0, samples, size)]


def check_workers(workers: int | None) -> None:
    """FxtError unless ``workers`` local processes are at most
    :data:`limits.WORKERS_PER_CPU` per CPU of this machine."""
    cap = limits.WORKERS_PER_CPU * (os.cpu_count() or 1)
    if workers is not None and workers > cap:
        raise FxtError(
            f"--workers {workers}: at most {cap} local worker processes on this machine "
            f"({limits.WORKERS_PER_CPU} per CPU; docs/campaign.md)"
        )


def probe_scheduler(address: str, timeout: float = SCHEDULER_TIMEOUT) -> None:
    """FxtError unless a Dask scheduler answers at ``address`` within ``timeout`` seconds,
    handshake included (distributed's connect timeout does not cover the handshake: a server
    that accepts and stays silent would hang the client forever)."""
    import asyncio

    from distributed.comm.addressing import parse_address
    from distributed.comm.core import connect

    try:
        parse_address(address, strict=True)
    except ValueError as exc:
        raise FxtError(
            f"--scheduler {address}: not a Dask address (e.g. tcp://host:8786): {exc}"
        ) from None

    async def identity() -> object:
        comm = await connect(address, timeout=timeout)
        try:
            await comm.write({"op": "identity"})
            return await comm.read()
        finally:
            comm.abort()

    try:
        answer = asyncio.run(asyncio.wait_for(identity(), timeout))
    except (OSError, TimeoutError) as exc:  # refused, unreachable, or silent
        why = str(exc) or f"no answer within {timeout:g} s (connection and handshake)"
        raise FxtError(f"cannot reach the Dask scheduler at {address}: {why}") from None
    except Exception as exc:  # anything a server that is not a scheduler makes the client raise
        raise FxtError(
            f"--scheduler {address}: not a Dask scheduler ({type(exc).__name__}: {exc})"
        ) from None
    if not (isinstance(answer, dict) and answer.get("type") == "Scheduler"):
        raise FxtError(f"--scheduler {address}: the server there is not a Dask scheduler")


#: what the server the local workers are forked from imports once for all of them: Dask and
#: the module of a campaign's tasks
WORKER_PRELOAD = ("distributed", "fxtgen.evaluate.campaign")


def start_worker_server(main_imports: tuple[str, ...] = ()) -> bool:
    """Start this process's forkserver (:mod:`multiprocessing`'s; once per process) with
    :data:`WORKER_PRELOAD` and ``main_imports`` imported (what the main script imports: each
    forked worker runs the script again, as a spawned one does), SIGINT ignored like the
    workers it forks; False where the platform has none. The local workers are forked from it,
    not from this process: it is single-threaded, so a fork cannot inherit a lock held by
    another thread (this process runs Dask's event loop and the client's threads), and its
    imports are done once for every worker. Started early (before the analysis or the
    simulator's build), it imports them while this process works."""
    import multiprocessing
    from multiprocessing import forkserver

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return False
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        preload = [*WORKER_PRELOAD, *main_imports]
        multiprocessing.get_context("forkserver").set_forkserver_preload(preload)
        forkserver.ensure_running()
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    return True


#: a local cluster's housekeeping at the pace of tasks that take seconds, not milliseconds: no
#: statistical profiler (every 10 ms in each worker) nor GIL monitor, the system monitor every
#: 2 s (0.5), the memory thresholds every 1 s (0.1), the event loop's health every 0.2 s (0.02);
#: measured, 2 local workers idle for 30 s: 0.148 -> 0.019 s CPU per second; the paper
#: example's battery on 2 workers, warm cache, load 11-12: 15.3 / 14.5 -> 12.4 / 13.4 s CPU
QUIET = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.admin.system-monitor.gil.enabled": False,
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.tick.interval": "200ms",
}


def dask_client(workers: int | None, scheduler: str | None, timeout: float = SCHEDULER_TIMEOUT):
    """(client, cluster or None): a LocalCluster of worker processes forked from the worker
    server (:func:`start_worker_server`), or the scheduler's."""
    import logging

    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        probe_scheduler(scheduler, timeout)
        try:
            return Client(scheduler, timeout=timeout), None
        except (OSError, TimeoutError) as exc:
            raise FxtError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    check_workers(workers)
    # Ctrl-C sends SIGINT to the whole process group. It is ignored while the cluster starts:
    # the worker processes inherit it ignored (Python keeps an ignored SIGINT), so only this
    # process ends them, without their tracebacks (a Ctrl-C during those seconds is lost:
    # docs/campaign.md). A task exception the interrupted client leaves behind is not logged,
    # nor are the workers' own logs below CRITICAL: a failing task reaches the client as its
    # exception, and an interrupted cluster's workers log a traceback for the heartbeat that
    # meets the closed scheduler (CommClosedError, seen under load).
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    method = "forkserver" if start_worker_server() else "spawn"
    try:
        with dask.config.set({"distributed.worker.multiprocessing-method": method, **QUIET}):
            cluster = LocalCluster(
                n_workers=workers or os.cpu_count() or 1,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=logging.CRITICAL,
            )
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    logging.getLogger("asyncio").setLevel(logging.CRITICAL)
    return Client(cluster), cluster


def run(
    engine: Engine, cfg: Campaign, workers: int | None = None, scheduler: str | None = None
) -> tuple[dict[str, np.ndarray], dict]:
    """Every scenario of ``cfg`` on Dask: (result columns in index order, timing).

    ``workers=0`` runs in this process without Dask (for small campaigns and tools). Timing:
    ``startup_s`` (cluster start, sources sent, every worker's simulator loaded), then
    ``wall_s`` of the campaign proper, ``compute_s`` (wall) and ``cpu_s`` (CPU) summed inside
    the tasks."""
    if engine.sources is None:
        raise FxtError("the engine has no sources to send to Dask workers")
    t0 = t_ready = time.perf_counter()
    sc = np.zeros(cfg.samples, dtype=engine.module.SCENARIO)
    m = np.zeros(cfg.samples, dtype=engine.module.METRICS)
    filled = np.zeros(cfg.samples, dtype=bool)
    compute = cpu = 0.0
    with progress.bar(total=cfg.samples, desc="campaign", unit="scenario") as bar:
        if workers == 0:
            nworkers = 1
            for a, b in _chunks(cfg.samples, 1, cfg.chunk):
                _, sc[a:b], m[a:b], (dt, dc) = run_chunk(engine.sources, cfg, a, b)
                filled[a:b] = True
                compute, cpu = compute + dt, cpu + dc
                bar.update(b - a)
            t_done = time.perf_counter()
        else:
            from distributed import as_completed

            client, cluster = dask_client(workers, scheduler)
            try:
                addresses = list(client.nthreads())
                nworkers = max(1, len(addresses))
                src = client.scatter(engine.sources, broadcast=True)
                client.gather(
                    [client.submit(warm_up, src, cfg, workers=[a], pure=False) for a in addresses]
                )
                t_ready = time.perf_counter()
                futures = [
                    client.submit(run_chunk, src, cfg, a, b, pure=False)
                    for a, b in _chunks(cfg.samples, nworkers, cfg.chunk)
                ]
                for fut in as_completed(futures):
                    a, s_chunk, m_chunk, (dt, dc) = fut.result()
                    sc[a : a + s_chunk.size], m[a : a + m_chunk.size] = s_chunk, m_chunk
                    filled[a : a + m_chunk.size] = True
                    compute, cpu = compute + dt, cpu + dc
                    bar.update(s_chunk.size)
                t_done = time.perf_counter()  # before the cluster's shutdown
            finally:
                client.close()
                if cluster is not None:
                    cluster.close()
    check_complete(engine, sc, m, filled)
    wall = t_done - t_ready
    simulated = float(np.sum(m["t_end"][np.isfinite(m["t_end"])]))
    timing = {
        "wall_s": wall,
        "startup_s": t_ready - t0,
        "compute_s": compute,
        "cpu_s": cpu,
        "workers": nworkers,
        "simulated_s": simulated,
        "simulated_per_wall_s": simulated / wall,
        "overhead_per_scenario_ms": 1e3 * max(0.0, wall * nworkers - compute) / cfg.samples,
    }
    return columns(engine, sc, m), timing


def _parameters_text(engine: Engine, scenario) -> str:
    """A scenario's run-time parameters, for the message of a refused one ("" without)."""
    names = list(getattr(engine.module, "CONTROLLER_PARAMETERS", {}))
    if not names:
        return ""
    values = ", ".join(f"{n} {float(v):g}" for n, v in zip(names, scenario["params"], strict=True))
    return f", run-time parameters {values} (each within its range of `tunable:`?)"


def check_complete(engine: Engine, sc: np.ndarray, m: np.ndarray, filled: np.ndarray) -> None:
    """FxtError unless every scenario came back and ran what it was asked: no invalid
    scenario (nothing simulated), and every run that ended DONE holds all of its samples,
    round(t_final / h) + 1. A result covering fewer scenarios, samples or less time than
    asked is never summarised as a success."""
    missing = np.flatnonzero(~filled)
    if missing.size:
        raise FxtError(f"campaign: {missing.size} scenarios never came back (first {missing[0]})")
    bad = np.flatnonzero(m["status"] == BAD_SCENARIO)
    if bad.size:
        k = int(bad[0])
        raise FxtError(
            f"campaign: scenario {k} was refused by the simulator ({STATUS_TEXT[BAD_SCENARIO]}:"
            f" t_final {float(sc['t_final'][k]):g}, substeps {int(sc['substeps'][k])}, jitter "
            f"{float(sc['jitter'][k]):g}, u in [{float(sc['u_min'][k]):g}, "
            f"{float(sc['u_max'][k]):g}]{_parameters_text(engine, sc[k])}); nothing of "
            f"{bad.size} scenarios was simulated"
        )
    expected = np.floor(sc["t_final"] / engine.module.SAMPLE_TIME + 0.5) + 1
    short = np.flatnonzero((m["status"] == 0) & (m["samples"] != expected))
    if short.size:
        k = int(short[0])
        raise FxtError(
            f"campaign: scenario {k} ended with {int(m['samples'][k])} of "
            f"{int(expected[k])} samples yet reports success (a simulator fault)"
        )


#: the scenario's scalar fields, one result column each (templates/sim.h.j2, the scenario struct)
SCENARIO_SCALARS = (
    "u_min",
    "u_max",
    "d_bias",
    "d_amp",
    "d_omega",
    "d_phase",
    "jitter",
    "t_final",
    "substeps",
)


def columns(engine: Engine, sc: np.ndarray, m: np.ndarray) -> dict[str, np.ndarray]:
    """Flat named columns: index, the scenario's inputs, its metrics, violation and fault."""
    mod = engine.module
    out: dict[str, np.ndarray] = {
        "index": np.arange(sc.size, dtype=np.int64),
        "seed": sc["seed"],
        "model": sc["model"],
    }
    for j, s in enumerate(mod.STATES):
        out[f"x0_{s}"] = sc["x0"][:, j]
    for j, p in enumerate(mod.PARAMETERS):
        out[f"p_{p}"] = sc["p"][:, j]
    for j, s in enumerate(mod.STATES):
        out[f"noise_{s}"] = sc["noise"][:, j]
    for key in SCENARIO_SCALARS:
        out[key] = sc[key]
    for key in ("status", "samples", "t_end", "settling_time", "output_settling_time"):
        out[key] = m[key]
    for j, T in enumerate(mod.ERROR_AFTER):
        out[f"err_after_{T:g}"] = m["err_after"][:, j]
    for i in range(mod.N):
        out[f"max_z_over_kb_{i + 1}"] = m["max_z_over_kb"][:, i]
    for j, p in enumerate(getattr(mod, "CONTROLLER_PARAMETERS", {})):
        out[f"tunable_{p}"] = sc["params"][:, j]
    for key in ("peak_u", "peak_u_after_1s", "tv_u", "violations", "t_violation"):
        out[key] = m[key]
    out["violation"] = (
        (m["status"] == STATUS_CONSTRAINT)
        | (m["violations"] > 0)
        | np.any(m["max_z_over_kb"] >= 1, axis=1)
    )
    out["fault"] = ~np.isin(m["status"], (STATUS_OK, STATUS_CONSTRAINT))
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


def scenario_from_row(engine: Engine, cols: dict[str, np.ndarray], k: int) -> np.ndarray:
    """The scenario of row ``k`` of result columns (inverse of :func:`columns`)."""
    mod = engine.module
    sc = np.zeros(1, dtype=mod.SCENARIO)
    sc["seed"], sc["model"] = cols["seed"][k], cols["model"][k]
    sc["x0"][0] = [cols[f"x0_{s}"][k] for s in mod.STATES]
    if mod.PARAMETERS:
        sc["p"][0] = [cols[f"p_{p}"][k] for p in mod.PARAMETERS]
    sc["noise"][0] = [cols[f"noise_{s}"][k] for s in mod.STATES]
    if getattr(mod, "CONTROLLER_PARAMETERS", None):
        sc["params"][0] = [cols[f"tunable_{p}"][k] for p in mod.CONTROLLER_PARAMETERS]
    for key in SCENARIO_SCALARS:
        sc[key] = cols[key][k]
    return sc[0]


# -- results files ----------------------------------------------------------------------------


def _have_pyarrow() -> bool:
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def results_bytes(cols: dict[str, np.ndarray]) -> tuple[str, bytes]:
    """(file name, content): Parquet when pyarrow is installed, else CSV ('%.17g' floats)."""
    if _have_pyarrow():
        import io

        import pyarrow as pa
        import pyarrow.parquet as pq

        buf = io.BytesIO()
        pq.write_table(pa.table(cols), buf)
        return RESULTS[0], buf.getvalue()
    names = list(cols)
    lines = [",".join(names)]
    for k in range(len(cols["index"])):
        lines.append(",".join(_csv_cell(cols[n][k]) for n in names))
    return RESULTS[1], ("\n".join(lines) + "\n").encode()


def _csv_cell(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "1" if v else "0"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return f"{float(v):.17g}"


def read_results(directory: Path) -> dict[str, np.ndarray]:
    """The columns of a campaign directory's results file."""
    directory = Path(directory)
    if (directory / RESULTS[0]).exists():
        import pyarrow.parquet as pq

        table = pq.read_table(directory / RESULTS[0])
        return {n: table.column(n).to_numpy() for n in table.column_names}
    path = directory / RESULTS[1]
    if not path.exists():
        raise FxtError(f"{directory}: no {RESULTS[0]} or {RESULTS[1]} (not a campaign directory?)")
    lines = path.read_text().splitlines()
    names = lines[0].split(",")
    cells = [line.split(",") for line in lines[1:]]
    out = {}
    for j, n in enumerate(names):
        col = [row[j] for row in cells]
        if n in ("violation", "fault"):
            out[n] = np.array([c == "1" for c in col])
        elif n == "seed":
            out[n] = np.array([int(c) for c in col], dtype=np.uint64)
        elif n in ("index", "model", "status", "samples", "substeps", "violations"):
            out[n] = np.array([int(c) for c in col], dtype=np.int64)
        else:
            out[n] = np.array([float(c) for c in col])
    return out


#: A campaign folder: campaign.json lists results and summary by sha256 (nothing else in it).
FOLDER = Folder(
    "an fxtgen campaign",
    "campaign folder",
    manifest="campaign.json",
    option="--out",
    force="--force",
)


def check_out(directory: Path, force: bool = False) -> None:
    """FxtError unless ``directory`` is absent, empty or wholly an earlier campaign's (files
    changed since: only with ``force``)."""
    check_folder(directory, FOLDER, force)


def write_campaign(directory: Path, files: dict[str, bytes], force: bool = False) -> Path:
    """Replace ``directory`` by one holding ``files`` (:func:`campaign_files`), atomically;
    refuses a folder that holds anything `fxtgen campaign` did not write
    (:func:`fxtgen.output.write_folder`)."""
    return write_folder(directory, files, FOLDER, force=force)


# -- summary ----------------------------------------------------------------------------------


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided upper confidence bound on a probability seen k times in n trials."""
    from scipy.stats import beta

    return 1.0 if k >= n else float(beta.ppf(confidence, k + 1, n - k))


def error_time(cfg_t_final: float) -> float | None:
    """The error metric's T: 10 s, or the largest of ERROR_AFTER_TIMES within t_final."""
    ok = [T for T in ERROR_AFTER_TIMES if T <= cfg_t_final + 1e-12]
    return max(ok) if ok else None


def _worst(values: np.ndarray, cols: dict, count: int = WORST) -> list[dict]:
    order = sorted(range(values.size), key=lambda k: (-values[k], k))[:count]
    return [
        {
            "index": int(cols["index"][k]),
            "seed": int(cols["seed"][k]),
            "value": _json_float(values[k]),
        }
        for k in order
    ]


def _json_float(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def summarize(cols: dict[str, np.ndarray], t_final: float) -> dict:
    """Probabilities (with 95 % Clopper-Pearson upper bounds), quantiles, worst scenarios.

    Quantiles are empirical (inverted CDF); a run that never settled, stopped before T or has
    no samples counts as +inf (listed as null in JSON) so that it is never hidden."""
    n = int(cols["index"].size)
    out: dict = {"samples": n}
    for key in ("violation", "fault"):
        k = int(np.sum(cols[key]))
        out[key] = {"count": k, "probability": k / n, "upper_95": clopper_pearson_upper(k, n)}
    out["completed"] = int(np.sum(cols["status"] == 0))
    status = {
        str(s): int(c) for s, c in zip(*np.unique(cols["status"], return_counts=True), strict=True)
    }
    out["status_counts"] = status
    T = error_time(t_final)
    z = np.max(
        np.column_stack([v for k, v in cols.items() if k.startswith("max_z_over_kb_")]), axis=1
    )
    metrics: dict[str, np.ndarray] = {
        k: cols[k] for k in ("settling_time", "output_settling_time", "peak_u", "tv_u") if k in cols
    }
    # a violation: its z/kb >= 1 samples are not recorded (stop) or clipped (fallback)
    metrics["max_z_over_kb"] = np.where(cols["violation"], np.inf, z)
    if T is not None:
        metrics[f"err_after_{T:g}"] = cols[f"err_after_{T:g}"]
    out["quantiles"], out["worst"] = {}, {}
    for name, v in metrics.items():
        v = np.where(np.isfinite(v), v, np.inf)
        out["quantiles"][name] = {
            f"{q:g}": _json_float(np.quantile(v, q, method="inverted_cdf")) for q in QUANTILES
        }
        out["worst"][name] = _worst(v, cols)
    out["never_settled"] = int(np.sum(~np.isfinite(cols["settling_time"])))
    return out


def format_summary(s: dict, timing: dict | None = None) -> str:
    lines = [
        f"{s['samples']} scenarios: {s['completed']} completed; status counts "
        f"{s['status_counts']} ({STATUS_LEGEND})"
    ]
    for key, what in (
        ("violation", "constraint violation (some |z_i| >= kb_i)"),
        ("fault", "fault (non-finite, Newton, plant lost)"),
    ):
        v = s[key]
        lines.append(
            f"P({what}) = {v['count']}/{s['samples']} = {v['probability']:.4g}, "
            f"95 % upper bound {v['upper_95']:.4g}"
        )
    lines.append(f"never settled: {s['never_settled']}")
    head = "".join(f"{'q' + q:>11}" for q in s["quantiles"]["settling_time"])
    lines.append(f"{'metric':<21}{head}   worst (index: value)")
    for name, qs in s["quantiles"].items():
        cells = "".join(f"{_num(v):>11}" for v in qs.values())
        worst = ", ".join(f"{w['index']}: {_num(w['value'])}" for w in s["worst"][name][:3])
        lines.append(f"{name:<21}{cells}   {worst}")
    if timing:
        lines.append(
            f"{timing['wall_s']:.1f} s wall on {timing['workers']} worker(s) (after "
            f"{timing['startup_s']:.1f} s to start): "
            f"{timing['simulated_per_wall_s']:.0f} simulated s per wall s, "
            f"scheduling overhead {timing['overhead_per_scenario_ms']:.2f} ms per "
            f"scenario"
        )
    return "\n".join(lines)


def _num(v: float | None) -> str:
    return "inf" if v is None else f"{v:.4g}"


def campaign_files(spec: Spec, cfg: Campaign, result: CampaignRun) -> dict[str, bytes]:
    """The campaign folder's files: the results, summary.json and campaign.json (the manifest)."""
    name, data = results_bytes(result.columns)
    files = {
        name: data,
        "summary.json": (
            json.dumps(result.summary, indent=2, sort_keys=True, allow_nan=False) + "\n"
        ).encode(),
    }
    meta = {
        "generated_by": f"fxtgen {__version__}",
        "spec": spec.source,
        "spec_sha256": spec.text_hash,
        "name": spec.name,
        "t_final": result.t_final,
        "results": name,
        "files": manifest_files(files),
        **cfg.settings(),
    }
    return {**files, "campaign.json": (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode()}


def replay(engine: Engine, spec: Spec, ref: str, bounds: dict | None = None):
    """(trajectory, C metrics, stored columns, K) of scenario K of the campaign ``DIR:K``."""
    directory, sep, k_text = ref.rpartition(":")
    if not sep or not directory or not k_text.strip().isdigit():
        raise FxtError(f"--scenario {ref}: expected DIR:K, e.g. out/campaign:17")
    folder = Path(directory)
    meta = FOLDER.read_manifest(folder)
    if meta is None:
        raise FxtError(
            f"--scenario {ref}: {folder} is not a campaign folder of fxtgen (no readable "
            f"campaign.json listing its files)"
        )
    results, listed = meta.get("results"), meta["files"]
    path = folder / str(results)
    if results not in RESULTS or results not in listed or not path.is_file():
        raise FxtError(f"--scenario {ref}: campaign.json lists no results file of {folder}")
    if sha256_of(path) != listed[results]:
        raise FxtError(
            f"--scenario {ref}: {path} was changed or truncated since fxtgen wrote it (its "
            f"sha256 differs from campaign.json); run the campaign again"
        )
    if meta.get("spec_sha256") != spec.text_hash:
        raise FxtError(
            f"--scenario {ref}: the campaign was run on another version of the spec "
            f"(sha256 {meta.get('spec_sha256', '?')[:12]}.., this one "
            f"{spec.text_hash[:12]}..)"
        )
    try:
        cols = read_results(folder)
        scenario_from_row(engine, cols, 0)  # every column the replay needs is there
    except (ValueError, KeyError, IndexError, OSError) as exc:
        raise FxtError(f"--scenario {ref}: {path} cannot be read ({exc})") from None
    k = int(k_text)
    if k >= cols["index"].size:
        raise FxtError(f"--scenario {ref}: the campaign has scenarios 0..{cols['index'].size - 1}")
    traj, m = engine.trajectory(scenario_from_row(engine, cols, k), bounds)
    return traj, m, cols, k


# -- commands ---------------------------------------------------------------------------------


def build_engine(spec: Spec, law, spec_path: str) -> Engine:
    with progress.stage(f"build the simulator of {law.chain.name}"):
        return Engine.build(law, spec, Path(spec_path).name)


@dataclass(frozen=True)
class CampaignRun:
    """What `fxtgen campaign` and :meth:`fxtgen.api.Controller.campaign` report: the result
    columns (index order), their :func:`summarize` (summary.json), the simulated horizon and
    the timing of :func:`run`."""

    columns: dict[str, np.ndarray]
    summary: dict
    t_final: float
    timing: dict


def run_campaign(
    spec: Spec,
    law,
    spec_path: str,
    cfg: Campaign,
    workers: int | None = None,
    scheduler: str | None = None,
) -> CampaignRun:
    """Build the simulator and run ``cfg`` (the local workers' server started first: it
    imports their modules while the simulator is built)."""
    if scheduler is None and workers != 0:
        start_worker_server()
    engine = build_engine(spec, law, spec_path)
    t_final = cfg.t_final if cfg.t_final is not None else law.chain.t_final
    cols, timing = run(engine, cfg, workers=workers, scheduler=scheduler)
    return CampaignRun(cols, summarize(cols, t_final), t_final, timing)


def same_value(a, b) -> bool:
    a, b = float(a), float(b)
    return a == b or (math.isnan(a) and math.isnan(b))
