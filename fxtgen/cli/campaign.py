"""`fxtgen campaign` and `fxtgen simulate --scenario`: arguments in, the campaign's summary out."""

from __future__ import annotations

from pathlib import Path

from fxtgen.errors import FxtError
from fxtgen.evaluate.campaign import (
    RESULTS,
    Campaign,
    build_engine,
    campaign_files,
    check_out,
    check_workers,
    error_time,
    format_summary,
    probe_scheduler,
    replay,
    run_campaign,
    same_value,
    start_worker_server,
    write_campaign,
)
from fxtgen.pipeline import prepare


def campaign_command(args) -> int:
    """`fxtgen campaign SPEC ...` (arguments: see fxtgen.cli.main)."""
    if not args.scheduler and args.workers != 0:  # the local workers' imports, beside analysis
        start_worker_server(main_imports=("fxtgen.cli",))
    spec, _, law = prepare(args.spec)
    cfg = Campaign.from_spec(
        spec,
        samples=args.samples,
        seed=args.seed,
        vary=args.vary,
        model=args.model,
        t_final=args.t_final,
        substeps=args.substeps,
        chunk=args.chunk,
    )
    out = Path(args.out or f"{spec.name}-campaign")
    check_out(out, args.force)
    if args.plot:  # the plots are written after the run: their places are checked now
        check_plots(Path(args.plot), cfg.t_final or spec.simulation.t_final)
    if args.scheduler:  # before building the simulator: the address, the server's answer
        probe_scheduler(args.scheduler)
    elif args.workers:
        check_workers(args.workers)
    result = run_campaign(spec, law, args.spec, cfg, workers=args.workers, scheduler=args.scheduler)
    write_campaign(out, campaign_files(spec, cfg, result), args.force)
    print(format_summary(result.summary, result.timing))
    print(
        f"wrote {out}/ ({next(n for n in RESULTS if (out / n).exists())}, summary.json, "
        f"campaign.json)"
    )
    if args.plot:
        from fxtgen.report.campaign_plots import plot_campaign

        T = error_time(result.t_final)
        for p in plot_campaign(
            result.columns,
            args.plot,
            spec.states[0],
            None if T is None else f"err_after_{T:g}",
            spec.name,
            spec.units.get(spec.states[0], ""),
        ):
            print(f"wrote {p}")
    return 0


def check_plots(directory: Path, t_final: float) -> None:
    """FxtError unless ``--plot DIRECTORY`` can take every plot of the campaign."""
    from fxtgen.output import PNG, check_file
    from fxtgen.report.campaign_plots import plot_files

    if directory.exists() and not directory.is_dir():
        raise FxtError(f"--plot {directory}: exists and is not a folder")
    T = error_time(t_final)
    for name in plot_files(None if T is None else f"err_after_{T:g}"):
        check_file(directory / name, PNG)


def replay_command(args):
    """`fxtgen simulate SPEC --scenario DIR:K`: the trajectory, checked against the row."""
    given = [
        f
        for f, on in (
            ("--nominal", args.nominal),
            ("--no-adaptation", args.no_adaptation),
            ("--t-final", args.t_final is not None),
            ("--mode continuous", args.mode != "sampled"),
            ("--engine casadi", args.engine != "c"),
        )
        if on
    ]
    if given:
        raise FxtError(f"--scenario replays the campaign's own settings; drop {', '.join(given)}")
    spec, an, law = prepare(args.spec)
    engine = build_engine(spec, law, args.spec)
    traj, m, cols, k = replay(engine, spec, args.scenario, an.bounds)
    same = all(
        same_value(m[key], cols[key][k])
        for key in ("status", "samples", "settling_time", "peak_u", "tv_u")
    )
    verdict = "the same numbers as" if same else "DIFFERENT numbers than"
    print(
        f"scenario {k} of {args.scenario.rpartition(':')[0]} (seed {int(cols['seed'][k])}): "
        f"{verdict} the campaign"
    )
    if not same:
        raise FxtError("the replay does not reproduce the campaign's row (another build?)")
    return traj
