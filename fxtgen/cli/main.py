"""The `fxtgen` command: one subcommand per job (`fxtgen -h` lists them all)."""

from __future__ import annotations

import argparse
import math
import os
import re
import signal
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from fxtgen import progress
from fxtgen.errors import FxtError, SpecError
from fxtgen.laws import FAMILIES
from fxtgen.model import scale
from fxtgen.pipeline import prepare
from fxtgen.version import __version__


def cmd_check(args) -> int:
    from fxtgen.api import step_rows

    spec, an, law = prepare(args.spec)
    ch = an.chain
    print(f"{ch.name}: states {', '.join(ch.plant_states)}, input {ch.input}")
    family = FAMILIES[ch.law]
    print(f"law {ch.law}: {family.title}")
    options = (
        f"compensation {ch.compensation}, coupling {ch.coupling}, robust {ch.steps[0].robust}"
        if family.fixed_time
        else f"compensation {ch.compensation}"
    )
    print(f"chain length N = {ch.N}, input handling: {ch.mode} ({options})")
    print(
        f"{'step':>4} {'state':>8} {'next':>6} {'affine':>7} {'g range on box':>22} "
        f"{'z_i(0)':>12} {'kb_i':>10} {'|z|/kb':>7}"
    )
    for r in step_rows(an):
        g = r["g_range"]
        print(
            f"{r['index']:>4} {r['state']:>8} {r['next']:>6} "
            f"{'yes' if r['affine'] else 'Newton':>7} {f'[{g[0]:.3g}, {g[1]:.3g}]':>22} "
            f"{r['z0']:>12.6g} {r['kb']:>10.4g} {r['z0_over_kb']:>7.3f}"
        )
    if family.fixed_time:
        print(
            f"gains: p = {ch.p:.6g}, q = {ch.q:.6g} (0 < p < 1 < q); k, kp, kq, mu, rho, kb in "
            "range"
        )
        print(
            f"settling-time bound, paper eq. 63: {an.bounds['paper']:.4g} s; "
            f"exact coupling (docs section 5): {an.bounds['exact']:.4g} s"
        )
        for line in an.k_floors:
            print(f"gains: {line}")
        _print_auto_gains(ch)
    else:
        print(f"gains: k = {', '.join(f'{st.k:.6g}' for st in ch.steps)}")
        print(f"law {ch.law} is asymptotic: the fixed-time settling-time bounds do not apply")
    _print_tunables(ch)
    warnings = _print_actuator(ch, law) + _print_start(law)
    _print_noise(spec.sensors.noise, ch)
    if an.transition:
        print(an.transition)
    for line in an.constraints:
        print(line)
    for w in an.warnings:
        print(f"warning: {w}")
    warnings += an.warnings
    if not args.no_margin:
        warnings += _print_margins(an, law, spec, args.spec, None if args.quiet else progress.note)
    if args.gains:
        _print_gains(args.spec, ch, None if args.quiet else progress.note)
    return check_verdict(len(warnings), args.strict)


#: `fxtgen check`'s exit statuses (docs/spec.md, "The verdict of `fxtgen check`")
EXIT_USABLE, EXIT_NOT_USABLE, EXIT_WARNINGS = 0, 1, 3


def check_verdict(warnings: int, strict: bool) -> int:
    """The verdict line and exit status: usable (0), usable with warnings (3), not usable (1:
    an error, or a warning under --strict)."""
    if not warnings:
        print("spec is usable")
        return EXIT_USABLE
    count = f"{warnings} warning{'s' if warnings > 1 else ''}"
    if strict:
        print(f"spec is not usable: {count} (--strict counts warnings as errors)")
        return EXIT_NOT_USABLE
    print(f"spec is usable with {count} (exit status {EXIT_WARNINGS}; --strict makes them errors)")
    return EXIT_WARNINGS


def _print_tunables(ch) -> None:
    """The run-time parameters of `tunable:`, each with its default and range (docs/spec.md)."""
    if ch.tunables:
        print(
            "run-time parameters (tunable:, default in range): "
            + ", ".join(f"{t.name} = {ch.parameter_value(t):.6g} in {t.range}" for t in ch.tunables)
        )


def _print_auto_gains(ch) -> None:
    """What `gains: auto` chose for the spec's sample time (fxtgen.laws.fxt.gains)."""
    if not ch.gains_auto:
        print("gains: as in the spec (`gains: spec`, or nothing to limit)")
        return
    print(f"gains: auto for h = {ch.sample_time * 1e3:.4g} ms (sample-time limits, docs/spec.md):")
    for line in ch.gains_auto:
        print(f"  {line}")


def _print_margins(an, law, spec, spec_path: str, say) -> list[str]:
    """The sample-time margins (nominal loop, true-plant loop), warning when the spec's h is
    above half either loop's margin; returns the warnings."""
    from fxtgen.codegen.build import BuildError
    from fxtgen.evaluate.margin import describe, warning
    from fxtgen.evaluate.robustness import margins

    if an.chain.reference is None:
        print("sample-time margin: not computed (`reference: input`: nothing to simulate)")
        return []
    try:
        found = margins(law, Path(spec_path).name, say, spec=spec)
    except BuildError as err:
        print(f"sample-time margin: not computed ({str(err).splitlines()[0]})")
        return []
    for m in found:
        print(f"sample-time margin, {m['plant']} loop: {describe(m)}")
    found_warnings = [w for w in map(warning, found) if w]
    for w in found_warnings:
        print(f"warning: {w}")
    return found_warnings


def _print_gains(spec_path: str, ch, say) -> None:
    """`check --gains`: the fixed-time gains for a sample-time margin >= 2 h
    (fxtgen.evaluate.gain_search)."""
    from fxtgen.evaluate.gain_search import choose_gains, describe
    from fxtgen.spec.load import load_spec

    if not FAMILIES[ch.law].fixed_time or ch.reference is None:
        raise FxtError(
            f"--gains: needs law fxt and a reference expression (law {ch.law}"
            f"{', reference: input' if ch.reference is None else ''})"
        )
    print(describe(choose_gains(load_spec(spec_path), Path(spec_path).name, say), ch.sample_time))


def _print_actuator(ch, law) -> list[str]:
    """The reference's steady-state need against the actuator limit (docs/spec.md); returns
    the warning when the need is above it."""
    from fxtgen.analysis.path import need_profile, need_times, path_failure

    profile = need_profile(law)
    need = None if profile is None else float(profile[1].max())
    limit = f"actuator.max = {ch.u_max:g}" if ch.u_max is not None else "no actuator.max"
    if need is None:
        why = path_failure(law, need_times(law))
        if why is None:
            print(
                f"actuator: {limit}; steady-state need not defined for this chain (no "
                "reference expression, or compensation other than model)"
            )
            return []
        text = f"the reference cannot be followed exactly (every z_i = 0): {why}"
        print(f"warning: {text}")
        return [text]
    assert profile is not None  # need is its peak
    over = ch.u_max is not None and need > ch.u_max
    start = _start_need(ch, *profile) if over else None
    verdict = ""
    if ch.u_max is not None:
        verdict = ": feasible"
        if over:
            verdict = ": INFEASIBLE" + (
                " during the smooth start"
                if start
                else ", the reference cannot be followed under the limit"
            )
    print(
        f"actuator: steady-state need max |u| = {need:.4g} over [0, {ch.t_final:g}] s "
        f"(every z_i = 0), {limit}{verdict}"
    )
    if not over:
        return []
    text = start or f"the reference needs |u| up to {need:.4g} > actuator.max = {ch.u_max:g}"
    print(f"warning: {text}")
    return [text]


def _start_need(ch, times, need) -> str | None:
    """The need warning when only the smooth start asks more than actuator.max (the reference
    after it does not): when it peaks, what the reference needs after it, and why the start
    is that steep; None otherwise (docs/spec.md, "The smooth start, checked")."""
    T = ch.transition
    after = need[times >= T]
    if T == 0.0 or not after.size or after.max() > ch.u_max:
        return None
    peak = int(np.argmax(need))
    text = (
        f"the smooth start needs |u| up to {need[peak]:.4g} at t = {times[peak]:.3g} s > "
        f"actuator.max = {ch.u_max:g}; the reference after it (t >= {T:g} s) needs "
        f"{after.max():.4g}: "
    )
    value = "" if ch.transition_match == "value" else " or `transition_match: value`"
    fade = 1.0 / ch.transition_offset[-1] if ch.start_order > 1 else T
    if fade < 0.99 * T:  # Reference.start_at shortened the fade of the derivative terms
        return text + (
            f"its derivative terms fade within {fade:.3g} s, not T = {T:g} s, so that y_r stays "
            f"within kb_1 = {ch.steps[0].kb:.4g} of y_d: a wider kb_1 (`constraints:` on "
            f"{ch.plant_states[0]}, or `kb`){value}"
        )
    return text + f"a longer `transition`{value} (tuning.md: need above actuator.max)"


def _print_start(law) -> list[str]:
    """The smooth start's predicted path from x(0) against the box and kb_1
    (fxtgen.analysis.start); returns the warning when it leaves them."""
    from fxtgen.analysis.start import describe

    text, warned = describe(law)
    print(f"warning: {text}" if warned else text)
    return [text] if warned else []


def _print_noise(declared, ch) -> None:
    """The noise bands derived from `sensors.noise` (docs/control-law.md section 4)."""
    if not declared:
        return
    sigma = ", ".join(f"{v:g}" for v in declared)
    if ch.noise is None:
        print(f"sensors: noise ({sigma}) declared; law {ch.law} has no noise bands (ignored)")
        return
    from fxtgen.analysis.noise import reference_theta

    theta = ", ".join(f"{v:g}" for v in reference_theta(ch))
    print(
        f"sensors: noise ({sigma}); noise bands per step (std of z_i, dead zone delta_i, "
        f"patch width, tanh width, leakage rho_p = rho_q), sized at theta = ({theta}):"
    )
    for st in ch.steps:
        if st.dead_zone is None:
            print(f"  step {st.index}: std 0 (not measured): no bands")
        else:
            print(
                f"  step {st.index}: std {st.noise:.3g}, dead zone {st.dead_zone:.3g}, patch "
                f"{st.patch_eps:.3g}, tanh {st.eps:.3g}, leakage {st.rho_p:.3g}"
            )


def cmd_simulate(args) -> int:
    from fxtgen.output import PNG, check_file
    from fxtgen.report.metrics import (
        box_warnings,
        format_metrics,
        metrics,
        run_warnings,
        write_csv,
        write_json,
    )
    from fxtgen.sim.closed_loop import simulate

    if args.plot:
        from fxtgen.report.plots import FIGURE_NAMES

        for fname in FIGURE_NAMES:  # refused now rather than after the run
            check_file(Path(args.plot) / fname, PNG)
    if args.scenario:
        from fxtgen.cli.campaign import replay_command

        traj = replay_command(args)
    else:
        _, an, law = prepare(args.spec, nominal=args.nominal, adaptation=not args.no_adaptation)
        controller = None
        if args.engine == "c":
            from fxtgen.codegen.loader import build_temporary

            controller = build_temporary(law, "double", Path(args.spec).name).Controller()
        traj = simulate(
            law, t_final=args.t_final, mode=args.mode, bounds=an.bounds, controller=controller
        )
    m = metrics(traj, args.output_tol)
    print(format_metrics(m))
    for w in [*box_warnings(m), *run_warnings(traj)]:
        print(f"fxtgen: warning: {w}", file=sys.stderr)
    if args.csv:
        write_csv(traj, args.csv)
    if args.json:
        write_json(m, args.json)
    if args.plot:
        from fxtgen.report.plots import plot_trajectory

        for p in plot_trajectory(traj, args.plot, args.output_tol):
            print(f"wrote {p}")
    if traj.message:
        print(f"fxtgen: error: {traj.message}", file=sys.stderr)
        return 1
    return 0


#: `fxtgen sweep`'s default number of starts (over scale.sweep_range of the box of x_1)
SWEEP_COUNT = 14


def cmd_sweep(args) -> int:
    from fxtgen.analysis.analyze import analyze
    from fxtgen.analysis.start import describe as describe_start
    from fxtgen.output import PNG, check_file
    from fxtgen.report.metrics import settling_time
    from fxtgen.report.plots import SweepPoint, plot_sweep
    from fxtgen.spec import limits
    from fxtgen.spec.load import load_spec
    from fxtgen.targets.sim import Engine

    if args.plot:
        check_file(args.plot, PNG)  # refused now rather than after the sweep
    spec = load_spec(args.spec)
    y = spec.states[0]
    lo, hi, count = args.x1 or (*scale.sweep_range(spec.box, y), SWEEP_COUNT)
    if not (
        math.isfinite(lo) and math.isfinite(hi) and float(count).is_integer() and 1 <= count <= 1000
    ):
        raise FxtError(
            f"--x1 LO HI COUNT: need finite LO, HI and a whole COUNT in 1..1000, got "
            f"{lo:g} {hi:g} {count:g}"
        )
    t_run = args.t_final if args.t_final is not None else spec.simulation.t_final
    problem = limits.run_cost_problem(1, t_run, spec.controller.sample_time, 1)
    if problem is not None:  # the C would refuse every run (nothing simulated)
        raise FxtError(f"--t-final {t_run:g}: {problem} (docs/spec.md, Limits)")
    if not FAMILIES[spec.controller.law].fixed_time:
        raise FxtError(
            f"sweep measures the settling time against the fixed-time bounds; law "
            f"{spec.controller.law} is asymptotic and has none"
        )
    if args.kb_auto:
        spec = replace(spec, controller=replace(spec.controller, kb="auto"))
    print(
        f"{'x1(0)':>8} {'zeta settled':>12} {'bound (s)':>10} {'max |z|/kb':>11} "
        f"{'peak |u|':>10}  kb"
    )
    ok, rows = True, []
    for x1 in progress.bar(np.linspace(lo, hi, int(count)), "sweep", unit="start"):
        try:
            an = analyze(replace(spec, initial_state=(float(x1), *spec.initial_state[1:])))
        except FxtError as err:
            why = str(err).splitlines()[0]
            print(f"{x1:>8.3f} infeasible: {why}")
            ok = False
            rows.append(SweepPoint(float(x1), outcome="infeasible", why=why))
            continue
        law = an.law  # the loop in C (a build per distinct controller, cached)
        engine = Engine.build(law, spec, Path(args.spec).name)
        sc = engine.scenarios(1, "true" if args.true_plant else "nominal")
        sc["x0"], sc["t_final"] = an.chain.initial_state, args.t_final
        traj = engine.trajectory(sc[0], an.bounds)[0]
        ts = settling_time(traj) if traj.message is None else None
        kb = ", ".join(f"{s.kb:.3g}" for s in an.chain.steps)
        note = f"  {traj.message}" if traj.message else ""
        start, warned = describe_start(law)
        note += f"  warning: {start}" if warned else ""
        print(
            f"{x1:>8.3f} {'never' if ts is None else f'{ts:.3f}':>12} "
            f"{an.bounds['exact']:>10.3g} {np.max(np.abs(traj.z) / traj.kb):>11.3f} "
            f"{np.max(np.abs(traj.u)):>10.3g}  [{kb}]{note}"
        )
        ok = ok and ts is not None and ts <= an.bounds["exact"]
        outcome = "fault" if traj.message else ("unsettled" if ts is None else "settled")
        rows.append(
            SweepPoint(
                float(x1), ts, an.bounds["exact"], an.bounds["paper"], outcome, traj.message or ""
            )
        )
    if args.plot:
        about = f"{spec.name} (law fxt, {'true plant' if args.true_plant else 'nominal model'})"
        unit = spec.units.get(spec.states[0], "")
        print(f"wrote {plot_sweep(rows, args.plot, unit, about)}")
    return 0 if ok else 1


def cmd_robustness(args) -> int:
    from fxtgen.evaluate.robustness import (
        battery,
        format_table,
        markdown_table,
        noise_scale_warnings,
        row_warnings,
        write_outputs,
    )
    from fxtgen.output import MARKDOWN, MARKDOWN_MARK, write_file
    from fxtgen.report.metrics import write_json
    from fxtgen.spec.load import load_spec

    spec = load_spec(args.spec)
    laws = ["fxt", "blf"] if args.law == "both" else [args.law]
    cases = None
    if args.cases is not None:
        cases = [c.strip() for c in args.cases.split(",")]
        if not all(cases):
            raise FxtError(
                f"--cases {args.cases!r}: an empty case name; give comma-separated names, "
                f"e.g. --cases nominal,h10 (or leave --cases out for every case)"
            )
    trajs: dict = {}
    keep = None
    if args.csv_dir or args.plot:

        def keep(law, label, traj):
            trajs[(law, label)] = traj

    result = battery(
        spec,
        laws,
        Path(args.spec).name,
        cases,
        progress=None if args.quiet else progress.note,
        keep=keep,
        margin=not args.no_margin,
        workers=args.workers,
        scheduler=args.scheduler,
    )
    print(format_table(result))
    for w in [*row_warnings(result), *noise_scale_warnings(spec, cases)]:
        print(f"fxtgen: warning: {w}", file=sys.stderr)
    if args.json:
        write_json(result, args.json)
    if args.markdown:
        write_file(
            args.markdown, f"{MARKDOWN_MARK} {__version__} -->\n" + markdown_table(result), MARKDOWN
        )
    for path in write_outputs(result, trajs, args.csv_dir, args.plot):
        print(f"wrote {path}")
    return 0


def cmd_init(args) -> int:
    from fxtgen.cli.init import cmd_init as init

    return init(args)


def cmd_campaign(args) -> int:
    from fxtgen.cli.campaign import campaign_command

    return campaign_command(args)


def cmd_build(args) -> int:
    from fxtgen.codegen.build import Codegen, write_atomically

    spec, _, law = prepare(args.spec)
    gen = Codegen(law, args.precision, Path(args.spec).name)
    target = Path(args.output) / law.chain.name
    also = None
    if args.sim:
        from fxtgen.targets.sim import compile_sim
        from fxtgen.targets.sim_codegen import SimCodegen

        if args.precision != "double":
            raise FxtError("--sim: the closed-loop simulator is built in double precision only")
        gen = SimCodegen(law, spec, Path(args.spec).name)

        def also(tmp):
            return compile_sim(tmp, law.chain.name)

    files = gen.render()
    mex_note = None
    if args.mex:
        files, also, mex_note = _with_mex(gen, files, also, compiled=not args.no_compile)
    if args.misra:
        from fxtgen.codegen import misra

        result = misra.check_files(files, gen.name, gen.context()["kernels"])
        files[misra.REPORT] = misra.format_report(result)
    with ThreadPoolExecutor(1) as pool:  # the cross-compile beside the host compile
        skip = args.no_compile or args.no_footprint
        lines = files[f"{law.chain.name}.c"].count("\n")
        size = None if skip else pool.submit(board_footprint, law, args, lines)
        write_atomically(
            files, target, not args.no_compile, law.chain.name, also, measure=gen, force=args.force
        )
        size_line = None if size is None else size.result()
    sim = f", {law.chain.name}_sim.c/.h/.py (closed-loop simulator)" if args.sim else ""
    print(
        f"wrote {target}/ ({law.chain.name}.c, {law.chain.name}.h, {law.chain.name}.py, "
        f"Makefile, CMakeLists.txt, manifest.json{', ' + misra.REPORT if args.misra else ''}"
        f"{sim})"
    )
    if size_line:
        print(size_line)
    if mex_note:
        print(mex_note)
    if args.misra:
        print(
            f"MISRA C 2012 (cppcheck): {len(result.of('template'))} findings in the template "
            f"parts, {len(result.of('kernel'))} in the printed kernels"
        )
    if args.fmu:
        write_fmus(law, target, Path(args.spec).name, plant=True, fmi=args.fmi)
    return 0


def _with_mex(gen, files: dict[str, str], also, compiled: bool):
    """`build --mex`: (``files`` with the MEX gateway and the example script, the build's
    ``also`` with `mkoctfile --mex` after it when it is on PATH, what to tell the user)."""
    from fxtgen.targets.mex import compile_mex, mex_files, mkoctfile

    name = gen.name
    files = gen.with_files(files, mex_files(gen))
    wrote = f"wrote {name}_mex.c and {name}_example.m"
    if compiled and mkoctfile() is not None:

        def build(tmp):
            if also is not None:
                also(tmp)
            compile_mex(tmp, name)

        return files, build, f"{wrote}; {name}_mex.mex built by Octave's mkoctfile --mex"
    how = f"mkoctfile --mex {name}_mex.c {name}.c (Octave) or mex {name}_mex.c {name}.c (MATLAB)"
    why = "--no-compile" if not compiled else "mkoctfile is not on PATH"
    return files, also, f"{wrote} ({why}: build the MEX function there with {how})"


def board_footprint(law, args, c_lines: int) -> str:
    """Flash and RAM of the controller object on a Cortex-M4F at -Os (`fxtgen pil`'s
    cross-compile), or a note when arm-none-eabi-gcc is not installed or the C is beyond
    LARGE_C_LINES (its cross-compile would cost more than the whole build)."""
    from fxtgen.codegen.build import LARGE_C_LINES, Codegen
    from fxtgen.targets.pil import ToolchainMissing, footprint

    gen = Codegen(law, args.precision, Path(args.spec).name)
    if c_lines > LARGE_C_LINES:
        return (
            f"(flash and RAM on a Cortex-M4F: skipped, {gen.name}.c is over {LARGE_C_LINES} "
            "lines; benchmarks/footprint.py --examples SPEC measures it)"
        )
    try:
        return footprint(gen, "-Os").line()
    except ToolchainMissing:
        return "(flash and RAM on a Cortex-M4F: skipped, arm-none-eabi-gcc not on PATH)"
    except FxtError as err:  # the host build stands; the size is not known
        return f"(flash and RAM on a Cortex-M4F: not measured, {str(err).splitlines()[0]})"


def write_fmus(law, directory: Path, spec_file: str, plant: bool, fmi: str) -> None:
    """The FMUs of ``fmi`` ("2", "3" or "both") into ``directory``."""
    from fxtgen.targets.fmu import export, standards_of

    for path in export(law, directory, spec_file, plant=plant, standards=standards_of(fmi)):
        print(f"wrote {path}")


def cmd_fmu(args) -> int:
    _, _, law = prepare(args.spec)
    write_fmus(law, Path(args.output), Path(args.spec).name, not args.no_plant, args.fmi)
    return 0


def cmd_verify(args) -> int:
    from fxtgen.evaluate.verify import format_table, json_rows, verify

    spec, _, law = prepare(args.spec)
    options = _options(args, "precision", "points", "t_final", "full")
    rows = verify(law, Path(args.spec).name, spec=spec, **options)
    passed = all(r["pass"] for r in rows)
    return _report(format_table(rows), {"checks": json_rows(rows), "passed": passed}, args, passed)


def cmd_pil(args) -> int:
    from fxtgen.targets.pil import format_report, json_ready, pil

    _, _, law = prepare(args.spec)
    options = _options(args, "precision", "board", "t_final", "keep", "timeout")
    result = pil(law, Path(args.spec).name, **options)
    return _report(format_report(result), json_ready(result), args, result["passed"])


def _options(args, *names: str) -> dict:
    """The arguments ``names`` as keyword arguments (each option's dest is the parameter's)."""
    return {name: getattr(args, name) for name in names}


def _report(text: str, data: dict, args, passed: bool) -> int:
    """A check's report on stdout and, with --json, its data; exit status 0 when it passed."""
    from fxtgen.report.metrics import write_json

    print(text)
    if args.json:
        write_json(data, args.json)
    return 0 if passed else 1


def _precision_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--precision", choices=("double", "float"), default="double", help=PRECISION_HELP
    )


def _dask_options(p: argparse.ArgumentParser, workers: str) -> None:
    """--workers N (help ``workers``) or --scheduler ADDR: where a command's runs go."""
    group = p.add_mutually_exclusive_group()
    group.add_argument("--workers", type=_workers, default=None, help=workers)
    group.add_argument("--scheduler", metavar="ADDR", help="an existing Dask scheduler")


SPEC_HELP = "the plant spec (YAML, docs/spec.md)"
PRECISION_HELP = "C floating-point type of the generated controller (default double)"
FMI_CHOICES = ("2", "3", "both")
FMI_HELP = (
    "FMI version of the FMUs: 2 (<name>.fmu, default), 3 (<name>_fmi3.fmu) or both (docs/fmu.md)"
)


class _Parser(argparse.ArgumentParser):
    """Usage mistakes as one ``fxtgen: error: ...`` line and exit 1, like every other error."""

    def error(self, message: str):
        self.exit(1, f"fxtgen: error: {message} (see {self.prog} --help)\n")


def _above_zero(text: str, what: str) -> float:
    """A finite number > 0 from the command line, or an error saying it expected ``what``."""
    value = float(text) if re.fullmatch(r"[-+0-9.eE]+", text.strip()) else math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def _seconds(text: str) -> float:
    """A command-line duration."""
    return _above_zero(text, "a finite number of seconds > 0")


def _positive(text: str) -> float:
    """A command-line tolerance."""
    return _above_zero(text, "a finite number > 0")


def _count(text: str) -> int:
    """A command-line count: an integer in 1..1e6."""
    if not re.fullmatch(r"\s*\+?[0-9]+\s*", text) or not 1 <= int(text) <= 1_000_000:
        raise argparse.ArgumentTypeError(f"expected a whole number in 1..1000000, got {text!r}")
    return int(text)


def _workers(text: str) -> int:
    """--workers: a count, or 0 (no Dask: in this process)."""
    return 0 if text.strip() == "0" else _count(text)


def parser() -> argparse.ArgumentParser:
    """The whole command line (every flag with its help text). Long by design: a flat,
    declarative list of add_argument calls, one per flag, read top to bottom like `--help`."""
    ap = _Parser(prog="fxtgen")
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    ap.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="no progress bars (they go to stderr, and only on a terminal)",
    )
    ap.add_argument(
        "--debug",
        action="store_true",
        help="show the Python traceback of an error instead of one line",
    )
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser(
        "init",
        help="start a new plant: a commented starter spec, a main.c and a Makefile",
        description="Write NAME/ (or DIR/) with NAME.yaml, a commented starter spec, main.c, "
        "which runs the generated controller against the plant, and a Makefile: `make run` "
        "(docs/getting-started.md). Never replaces an existing file or folder.",
    )
    p.add_argument("name", metavar="NAME", help="the controller's name (a C identifier)")
    p.add_argument("-o", "--output", metavar="DIR", help="the new folder (default: NAME)")
    p.set_defaults(func=cmd_init)
    p = sub.add_parser(
        "check",
        help="analyse a spec: chain, feasibility, bounds, h margin",
        description="Analyse a spec: chain, feasibility, bounds, sample-time margin; warns "
        "where the spec is usable but something will not work as written (docs/spec.md).",
        epilog=f"exit status: {EXIT_USABLE} usable; {EXIT_WARNINGS} usable with warnings (each "
        f"printed as 'warning: ...'); {EXIT_NOT_USABLE} not usable (an error, or a warning "
        "under --strict)",
    )
    p.add_argument("spec", help=SPEC_HELP)
    p.add_argument(
        "--strict",
        action="store_true",
        help=f"count warnings as errors: exit status {EXIT_NOT_USABLE} instead of {EXIT_WARNINGS}",
    )
    p.add_argument(
        "--no-margin",
        action="store_true",
        help="skip the sample-time margin (simulations through the generated C)",
    )
    p.add_argument(
        "--gains",
        action="store_true",
        help="choose k, kp, kq (a common scale) so that the sample-time margin is at "
        "least 2x the spec's sample_time, and print them",
    )
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("simulate", help="closed loop of the true plant")
    p.add_argument("spec", help=SPEC_HELP)
    p.add_argument(
        "--t-final",
        type=_seconds,
        default=None,
        metavar="S",
        help="simulated seconds (default: the spec's simulation.t_final)",
    )
    p.add_argument(
        "--mode",
        choices=("sampled", "continuous"),
        default="sampled",
        help="sampled: the C step's semantics, input held over each sample "
        "(default); continuous: plant and controller states integrated together",
    )
    p.add_argument("--nominal", action="store_true", help="simulate the nominal model")
    p.add_argument(
        "--no-adaptation", action="store_true", help="NN off: mu_i = 0, theta_i stays at theta0_i"
    )
    p.add_argument(
        "--engine",
        choices=("c", "casadi"),
        default="c",
        help="controller evaluated by the generated C (fast) or the CasADi kernels",
    )
    p.add_argument(
        "--csv",
        metavar="FILE",
        help="write the trajectory (t, y, y_d, x, u, z, zeta, theta per sample)",
    )
    p.add_argument("--json", metavar="FILE", help="write the metrics as JSON")
    p.add_argument(
        "--output-tol",
        type=_positive,
        default=None,
        metavar="TOL",
        help="output settling time: |y - y_d| < TOL from then on (units of y; default 1e-3 of "
        "the half-width of the box of y, docs/spec.md 'Units and scaling')",
    )
    p.add_argument("--plot", metavar="DIR", help="write the paper-style figures (PNG) into DIR")
    p.add_argument(
        "--scenario",
        metavar="DIR:K",
        help="replay scenario K of the campaign in DIR exactly (C simulator)",
    )
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("campaign", help="Monte-Carlo closed loops in C on Dask")
    p.add_argument("spec", help=SPEC_HELP)
    p.add_argument("--samples", type=_count, help="scenarios (default: campaign.samples, 100)")
    p.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="NAME=LAW",
        help="e.g. x1=uniform(0.5, 1.5), s1=normal(0.8, 0.05), noise=1e-3 "
        "(repeatable; adds to / overrides the spec's campaign.vary)",
    )
    p.add_argument(
        "--seed", type=int, help="seed of the scenario draws (default: campaign.seed, 0)"
    )
    p.add_argument(
        "--t-final",
        type=_seconds,
        metavar="S",
        help="simulated seconds per scenario (default: campaign.t_final, else simulation.t_final)",
    )
    p.add_argument(
        "--model",
        choices=("true", "nominal"),
        help="simulate the true plant or the nominal model (default: campaign.model, true)",
    )
    p.add_argument("--substeps", type=_count, help="RK4 steps per sample (default 1)")
    p.add_argument("--chunk", type=_count, help="scenarios per Dask task (default: automatic)")
    _dask_options(p, "local worker processes (default: the CPU count; 0: no Dask)")
    p.add_argument(
        "--out",
        metavar="DIR",
        help="results directory (default <name>-campaign); "
        "replaced only if it holds nothing but an "
        "earlier campaign's files",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace the earlier campaign's files even if they were edited",
    )
    p.add_argument(
        "--plot", metavar="DIR", help="write the histograms and scatter plots (PNG) into DIR"
    )
    p.set_defaults(func=cmd_campaign)

    p = sub.add_parser("sweep", help="settling time against the initial state x1(0)")
    p.add_argument("spec", help=SPEC_HELP)
    p.add_argument(
        "--x1",
        type=float,
        nargs=3,
        metavar=("LO", "HI", "COUNT"),
        default=None,
        help="COUNT starts x1(0) evenly in [LO, HI] (default: 14 starts over the middle 60 %% "
        "of the box of x1)",
    )
    p.add_argument(
        "--t-final",
        type=_seconds,
        default=10.0,
        metavar="S",
        help="simulated seconds per start (default 10)",
    )
    p.add_argument(
        "--kb-auto",
        action="store_true",
        help="pick kb afresh for every start (kb: auto) instead of the spec's",
    )
    p.add_argument(
        "--true-plant",
        action="store_true",
        help="simulate the spec's true plant (default: the nominal model)",
    )
    p.add_argument("--plot", metavar="PNG", help="write settling time vs x1(0) as a figure")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("robustness", help="battery of perturbed sampled loops through the C")
    p.add_argument("spec", help=SPEC_HELP)
    p.add_argument(
        "--law",
        choices=("fxt", "blf", "both"),
        default="fxt",
        help="the law(s) under test; both: fxt and the BLF baseline side by side",
    )
    p.add_argument(
        "--cases",
        metavar="NAMES",
        help="comma-separated case names or groups: default (the spec's battery, the default), "
        "deploy (compute delay, actuator lag and gain, ADC, bias, undeclared noise, other "
        "references, jitter), all",
    )
    p.add_argument("--json", metavar="FILE", help="write every number as JSON")
    p.add_argument("--markdown", metavar="F", help="the table as markdown (docs/robustness.md)")
    p.add_argument("--csv-dir", metavar="D", help="one CSV per run: D/<law>_<case>.csv")
    p.add_argument("--plot", metavar="DIR", help="u and |y - y_d| per case: DIR/<case>.png")
    p.add_argument("--no-margin", action="store_true", help="skip the sample-time margin")
    _dask_options(
        p, "run the rows on this many local Dask worker processes (default: in this process)"
    )
    p.set_defaults(func=cmd_robustness)

    p = sub.add_parser("build", help="generate the C controller and Python binding")
    p.add_argument("spec", help=SPEC_HELP)
    p.add_argument(
        "-o",
        "--output",
        default="generated",
        metavar="DIR",
        help="write DIR/<name>/ (default: generated); replaced atomically, and "
        "only if it holds nothing but an earlier build's files",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace the earlier build's files even if they were edited (never a "
        "file fxtgen did not write)",
    )
    _precision_option(p)
    p.add_argument(
        "--no-compile",
        action="store_true",
        help="only write the files; do not compile lib<name>.so for the binding",
    )
    p.add_argument(
        "--no-footprint",
        action="store_true",
        help="skip the Cortex-M4F cross-compile that prints the controller's flash and RAM "
        "(done when arm-none-eabi-gcc is on PATH; also skipped by --no-compile)",
    )
    p.add_argument(
        "--misra",
        action="store_true",
        help="also write misra-report.txt (cppcheck MISRA C 2012 addon)",
    )
    p.add_argument(
        "--fmu",
        action="store_true",
        help="also write <name>.fmu and <name>_plant.fmu there (docs/fmu.md; --fmi)",
    )
    p.add_argument("--fmi", choices=FMI_CHOICES, default="2", help=FMI_HELP)
    p.add_argument(
        "--mex",
        action="store_true",
        help="also <name>_mex.c (MATLAB/Octave MEX gateway), <name>_example.m and, with "
        "Octave's mkoctfile on PATH, <name>_mex.mex (docs/fmu.md)",
    )
    p.add_argument(
        "--sim",
        action="store_true",
        help="also <name>_sim.c/.h/.py and lib<name>_sim.so: the closed-loop "
        "simulator of fxtgen campaign (docs/campaign.md)",
    )
    p.set_defaults(func=cmd_build)

    p = sub.add_parser(
        "fmu", help="FMI 2.0 / 3.0 co-simulation FMUs of the controller and the plant"
    )
    p.add_argument("spec", help=SPEC_HELP)
    p.add_argument(
        "-o",
        "--output",
        default=".",
        metavar="DIR",
        help="directory for <name>.fmu and <name>_plant.fmu (default: .)",
    )
    p.add_argument("--no-plant", action="store_true", help="only the controller FMU")
    p.add_argument("--fmi", choices=FMI_CHOICES, default="2", help=FMI_HELP)
    p.set_defaults(func=cmd_fmu)

    p = sub.add_parser("verify", help="compare the generated C with the numpy reference")
    p.add_argument("spec", help=SPEC_HELP)
    _precision_option(p)
    p.add_argument(
        "--points",
        type=_count,
        default=1000,
        metavar="N",
        help="random admissible points of the pointwise check (default 1000)",
    )
    p.add_argument(
        "--t-final",
        type=_seconds,
        default=None,
        metavar="S",
        help="closed-loop seconds (default: the first 1 s, or the spec's "
        "simulation.t_final if shorter)",
    )
    p.add_argument(
        "--full", action="store_true", help="closed loops over the spec's whole simulation.t_final"
    )
    p.add_argument("--json", metavar="FILE", help="write the checks as JSON")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("pil", help="processor-in-the-loop: the C on an emulated Cortex-M4F")
    p.add_argument("spec", help=SPEC_HELP)
    _precision_option(p)
    p.add_argument(
        "--board",
        choices=("mps2-an386",),
        default="mps2-an386",
        help="QEMU machine (mps2-an386: Cortex-M4F with FPU)",
    )
    p.add_argument(
        "--t-final",
        type=_seconds,
        default=None,
        metavar="S",
        help="replayed seconds (default: the spec's simulation.t_final)",
    )
    p.add_argument("--json", metavar="FILE", help="write the report as JSON")
    p.add_argument(
        "--keep",
        metavar="DIR",
        help="keep the target build and run in DIR (replaced only if it holds "
        "nothing but an earlier kept run)",
    )
    p.add_argument(
        "--timeout",
        type=_seconds,
        default=None,
        metavar="S",
        help="seconds for the QEMU run (default 60 + 5 ms per sample)",
    )
    p.set_defaults(func=cmd_pil)
    ap.description = (
        f"fxtgen turns a plant spec into a verified C controller. Commands: "
        f"{', '.join(sub.choices)} (fxtgen COMMAND -h for each)."
    )
    return ap


def check_outputs(args) -> None:
    """Refuse now, before any work, an output file that would be refused at the end
    (:func:`fxtgen.output.check_file`: e.g. ``--json SPEC``)."""
    from fxtgen.output import CSV, JSON, MARKDOWN, check_file

    for option, kind in (("json", JSON), ("csv", CSV), ("markdown", MARKDOWN)):
        if getattr(args, option, None):
            check_file(getattr(args, option), kind)


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    progress.set_quiet(args.quiet)
    try:
        check_outputs(args)
        with np.errstate(all="ignore"):
            return args.func(args)
    except BrokenPipeError:
        raise  # the reader went away: nothing to tell it (run())
    except Exception as err:
        if args.debug:
            raise
        print(error_text(err), file=sys.stderr)
        return 1


def error_text(err: Exception) -> str:
    """What the user sees for ``err``: spec mistakes as ``file:line:col: key: message`` lines,
    everything else as one ``fxtgen: error: ...`` line (the traceback only with --debug)."""
    if isinstance(err, SpecError):
        return str(err)
    if isinstance(err, FxtError):
        return f"fxtgen: error: {err}"
    if isinstance(err, OSError):
        where = f"{err.filename}: " if err.filename else ""
        return f"fxtgen: error: {where}{err.strerror or err}"
    if isinstance(err, MemoryError):
        return "fxtgen: error: out of memory"
    return (
        f"fxtgen: error: internal error ({type(err).__name__}: {err}); rerun with --debug "
        "for the traceback and please report it"
    )


def run() -> None:
    """The ``fxtgen`` command: :func:`main`, plus the two ways a shell ends a command early.

    Ctrl-C prints ``fxtgen: interrupted`` and exits 130 (128 + SIGINT) without a traceback
    (builds in progress leave the previous output in place: codegen's temp dir and swap); a
    reader that closes the pipe (``fxtgen check spec | head``) ends the command quietly with
    the shell's 141 (128 + SIGPIPE). :func:`main` itself lets both propagate, for callers and
    tests that want them.
    """
    try:
        code = main()
        sys.stdout.flush()
    except KeyboardInterrupt:
        if "--debug" in sys.argv[1:]:
            raise
        print("fxtgen: interrupted", file=sys.stderr)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C: not into the cleanup
        code = 130
    except BrokenPipeError:
        # Python flushes stdout again at exit: point it at /dev/null so that cannot fail too
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        code = 141
    sys.exit(code)
