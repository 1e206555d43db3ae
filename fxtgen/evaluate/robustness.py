"""`fxtgen robustness`: the battery of sampled closed loops through the generated C.

Every case (:mod:`fxtgen.model.cases`) is a sampled loop of the true plant (or the nominal model)
with
the generated C controller, built into a temporary directory and loaded through its binding,
the plant integrated by RK4 substeps with the input held (:func:`fxtgen.sim.closed_loop.simulate`
with :class:`~fxtgen.sim.closed_loop.Conditions`). The loop keeps going through controller faults
with
the output the C returns, as a deployed controller would, and stops only when the plant state
diverges (leaves ten times its box). Definitions of every number: docs/robustness.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from fxtgen.analysis.analyze import analyze, inline_parameters
from fxtgen.derive.law import Law
from fxtgen.errors import FxtError
from fxtgen.evaluate.margin import (
    PLANT_STEP,
    Controllers,
    escape_bounds,
    fresh_controllers,
    substeps,
)
from fxtgen.laws import FAMILIES
from fxtgen.model.cases import PRESETS, Case, Settings
from fxtgen.model.expr import Binary
from fxtgen.model.problem import Chain, Spec
from fxtgen.model.settings import SensorSettings
from fxtgen.model.status import STATUS_CONSTRAINT, STATUS_NAMES, STATUS_OK
from fxtgen.model.trajectory import Trajectory
from fxtgen.report.metrics import _max_abs, input_activity, max_abs_error_window
from fxtgen.sim.closed_loop import Conditions, simulate, yd_value

FAULT_NAMES = {k: v for k, v in STATUS_NAMES.items() if k != STATUS_OK}
#: the nominal loop's peak |u| over [SAT_FROM s, t_final] is the reference of saturation_factor
SAT_FROM = 5.0


def law_spec(spec: Spec, law: str) -> Spec:
    """The spec with ``controller.law`` set to ``law`` (a clear error for an unknown law)."""
    if law == spec.controller.law:
        return spec
    if law not in FAMILIES:
        raise FxtError(
            f"law '{law}' is not available in this version of fxtgen (known: {', '.join(FAMILIES)})"
        )
    return replace(spec, controller=replace(spec.controller, law=law))


@dataclass
class LawUnderTest:
    """One law of the battery: its derivation and its C builds (``controller(h)``: a new
    controller of the C built at sample time h, one build per h, shared with the margins)."""

    name: str
    spec: Spec
    law: Law
    spec_file: str
    controller: Controllers = field(init=False)

    variants: dict = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self.controller = fresh_controllers(self.law, self.spec_file)

    def _rebuilt(self, key: tuple, spec: Spec) -> LawUnderTest:
        """This law re-analysed from ``spec``, once per distinct ``key``."""
        if key not in self.variants:
            self.variants[key] = prepare_law(spec, self.name, self.spec_file)
        return self.variants[key]

    def at(self, h: float) -> LawUnderTest:
        """The law for a row at sample time h: the spec re-analysed at h when `gains: auto`
        makes the gains depend on h (docs/spec.md), else this one (rebuilt in C at h)."""
        if (
            h == self.law.chain.sample_time
            or self.spec.controller.gains != "auto"
            or not FAMILIES[self.name].adaptive
        ):
            return self
        return self._rebuilt(
            ("h", h), replace(self.spec, controller=replace(self.spec.controller, sample_time=h))
        )

    def declaring(
        self, noise: tuple[float, ...] | None, u_max: float | None = None
    ) -> LawUnderTest:
        """The law rebuilt for a row that injects sensor noise, with the row's sigma declared
        as `sensors.noise` (only adaptive families have noise bands, fxtgen.analysis.noise), and
        for a
        saturation row, with its clip level declared as `actuator.max` (docs/robustness.md);
        itself when the row declares nothing new."""
        if noise is not None and not FAMILIES[self.name].adaptive:
            noise = None
        if u_max == self.law.chain.u_max:
            u_max = None
        if noise is None and u_max is None:
            return self
        spec = self.spec if noise is None else replace(self.spec, sensors=SensorSettings(noise))
        if u_max is not None:
            spec = replace(spec, actuator=replace(spec.actuator, max=u_max))
        return self._rebuilt(("declared", noise, u_max), spec)


def prepare_law(spec: Spec, law: str, spec_file: str) -> LawUnderTest:
    s = law_spec(spec, law)
    return LawUnderTest(law, s, analyze(s).law, spec_file)


def case_plant(spec: Spec, chain: Chain, case: Case) -> tuple:
    """The plant equations of a case: true plant or model, parameters scaled, disturbance."""
    nominal = case.plant == "nominal"
    plant = list(chain.nominal if nominal else chain.plant)
    if case.params is not None:
        exprs = spec.dynamics if nominal else (spec.plant or spec.dynamics)
        values = dict(spec.parameters) if nominal else {**spec.parameters, **spec.plant_parameters}
        scaled = spec.plant_parameters if spec.plant_parameters and not nominal else values
        values.update({k: case.params * v for k, v in scaled.items()})
        plant = [inline_parameters(f, values) for f in exprs]
    if case.disturbance is not None:
        plant[-1] = Binary("+", plant[-1], case.disturbance)
    return tuple(plant)


def sweep_starts(chain: Chain, count: int, span: float) -> list[float]:
    """x_1(0) = y_d(0) + s kb_1, s evenly over [-span, span], kept strictly inside the box."""
    yd0 = float(yd_value(chain)(0.0))
    kb1 = chain.steps[0].kb
    lo, hi = chain.box[chain.plant_states[0]]
    s = np.linspace(-span, span, count) if count > 1 else np.zeros(1)
    return [float(min(max(yd0 + v * kb1, lo), hi)) for v in s]


def rest_state(chain: Chain, x1: float) -> tuple[float, ...]:
    """The plant at rest through x_1(0) = x1 (docs/robustness.md, x0-sweep): x_(i+1) solves the
    model's f_i(x_1..x_(i+1)) = 0, i = 1..n-1, in step order (g_i = d f_i/d x_(i+1) has one
    sign on the box, which `check` ensures, so f_i is monotone there: one root, found by
    bisection on x_(i+1)'s box; the nearer end of the box when f_i has no root in it)."""
    from scipy.optimize import brentq

    from fxtgen.numeric.expressions import eval_float

    names = chain.plant_states
    x = [float(x1), *chain.initial_state[1:]]
    for i in range(1, len(names)):

        def f(v: float, i: int = i) -> float:
            values = dict(zip(names, x[:i] + [v] + x[i + 1 :], strict=True))
            return eval_float(chain.nominal[i - 1], {**values, chain.input: chain.u0, "t": 0.0})

        lo, hi = chain.box[names[i]]
        f_lo, f_hi = f(lo), f(hi)
        if f_lo * f_hi <= 0.0:
            x[i] = float(brentq(f, lo, hi, xtol=1e-12))
        else:
            x[i] = lo if abs(f_lo) < abs(f_hi) else hi
    return tuple(x)


ROW_KEYS = (
    "completed",
    "constraint_held",
    "first_fault",
    "fault_samples",
    "message",
    "t_end",
    "max_error_late",
    "peak_u",
    "peak_u_late",
    "tv_u_late",
    "freq_u_late",
)


def loop_row(traj: Trajectory, window: float) -> dict:
    """The figures of one run (docs/robustness.md): completed, constraint held, first fault,
    errors and input activity overall and over [window, t_final]."""
    t = np.asarray(traj.t, dtype=float)
    status = np.zeros(t.size, int) if traj.status is None else np.asarray(traj.status)
    bad = np.flatnonzero(status != 0)
    e1 = np.abs(traj.y - traj.yd)
    z_ratio = np.abs(traj.z) / traj.kb if t.size else np.zeros((0, 1))
    held = bool(
        t.size
        and traj.message is None
        and np.all(e1 < traj.kb[0])
        and np.all(z_ratio < 1)
        and not np.any(status == STATUS_CONSTRAINT)
    )
    if bad.size:
        fault = {"t": float(t[bad[0]]), "kind": FAULT_NAMES[int(status[bad[0]])]}
    elif traj.message is not None:
        fault = {"t": float(t[-1]) if t.size else 0.0, "kind": "diverged"}
    else:
        fault = None
    late = input_activity(traj, window)
    return {
        "completed": traj.message is None,
        "constraint_held": held,
        "first_fault": fault,
        "fault_samples": int(bad.size),
        "message": traj.message,
        "t_end": float(t[-1]) if t.size else None,
        "max_error_late": max_abs_error_window(traj, window) if traj.message is None else None,
        "peak_u": _max_abs(traj.u),
        "peak_u_late": late["peak_abs_u"],
        "tv_u_late": late["tv_u_per_s"],
        "freq_u_late": late["freq_u_hz"],
    }


def _worst(values: list) -> float | None:
    """max of the values, None if any is None (a run that has no such number)."""
    return None if any(v is None for v in values) or not values else max(values)


def sweep_row(rows: list[dict]) -> dict:
    """The x0-sweep's starts folded into one row: all must pass; worst numbers; earliest
    fault."""
    faults = [r["first_fault"] for r in rows if r["first_fault"]]
    return {
        "completed": all(r["completed"] for r in rows),
        "constraint_held": all(r["constraint_held"] for r in rows),
        "first_fault": min(faults, key=lambda f: f["t"]) if faults else None,
        "fault_samples": sum(r["fault_samples"] for r in rows),
        "message": f"{sum(r['completed'] for r in rows)} of {len(rows)} starts completed, "
        f"{sum(r['constraint_held'] for r in rows)} held the constraint",
        "t_end": min(r["t_end"] or 0.0 for r in rows),
        **{
            k: _worst([r[k] for r in rows])
            for k in ("max_error_late", "peak_u", "peak_u_late", "tv_u_late", "freq_u_late")
        },
    }


@dataclass
class Run:
    """What a case needs besides the law: horizon, late window, plant step, seed, the
    saturation reference level."""

    t_final: float
    window: float
    plant_step: float
    seed: int
    sat_reference: float | None = None


def clip_level(case: Case, chain: Chain, run: Run) -> float | None:
    """The case's |u| clip: actuator_factor x actuator.max when the spec has one, else
    saturation_factor x the nominal loop's peak |u| over [SAT_FROM s, t_final], else the
    absolute saturation (None: no clip)."""
    if case.actuator_factor is not None and chain.u_max is not None:
        return case.actuator_factor * chain.u_max
    if case.saturation_factor is not None:
        return case.saturation_factor * run.sat_reference
    if case.actuator_factor is not None:
        raise FxtError(f"case {case.name}: actuator_factor needs actuator: {{max: ...}}")
    return case.saturation


def skip_reason(case: Case, lut: LawUnderTest, run: Run) -> str | None:
    """Why a case cannot run on this spec (its row is then n/a), or None."""
    if case.params is not None and not lut.spec.parameters:
        return "the spec has no parameters to scale"
    if (
        case.saturation_factor is not None
        and run.sat_reference is None
        and (case.actuator_factor is None or lut.law.chain.u_max is None)
    ):
        return "the nominal loop diverged: no peak |u| to scale the clip by"
    return None


def run_case(
    lut: LawUnderTest, case: Case, run: Run, keep: Callable[[str, Trajectory], None] | None = None
) -> dict:
    """One row of the battery for one law (``keep`` receives every trajectory)."""
    h = case.sample_time or lut.law.chain.sample_time
    own = lut.at(h) is not lut  # `gains: auto` re-chose the gains for this h
    lut = lut.at(h)
    ch = lut.law.chain
    why = skip_reason(case, lut, run)
    if why:
        return {
            "case": case.name,
            "sample_time": h,
            "u_limit": None,
            "skipped": why,
            **dict.fromkeys(ROW_KEYS),
        }
    limit = clip_level(case, ch, run)
    noise = None
    if case.noise is not None:
        noise = case.noise if isinstance(case.noise, tuple) else (case.noise,) * ch.n
    cond = Conditions(
        noise=noise,
        seed=run.seed,
        u_limit=limit,
        substeps=substeps(h, run.plant_step),
        hold=True,
        escape=escape_bounds(ch),
    )
    declared = lut.declaring(noise, limit)
    lut, ch = declared, declared.law.chain
    chain = replace(ch, plant=case_plant(lut.spec, ch, case), sample_time=h)
    starts = [None] if case.x0_sweep is None else sweep_starts(chain, *case.x0_sweep)
    rows = []
    for k, x1 in enumerate(starts):
        c = chain if x1 is None else replace(chain, initial_state=rest_state(chain, x1))
        traj = simulate(
            replace(lut.law, chain=c),
            t_final=run.t_final,
            controller=lut.controller(h),
            conditions=cond,
        )
        if keep:
            keep(case.name if x1 is None else f"{case.name}_{k + 1:02d}", traj)
        rows.append({**loop_row(traj, run.window), **({} if x1 is None else {"x1_0": x1})})
    out = rows[0] if case.x0_sweep is None else {**sweep_row(rows), "starts": rows}
    return {
        "case": case.name,
        "sample_time": h,
        "u_limit": limit,
        "sensors_noise": list(ch.noise) if ch.noise else None,
        "actuator_max": ch.u_max,
        "transition": ch.transition,
        "gains_auto": list(ch.gains_auto),
        "own_gains": own,
        **out,
    }


def battery(
    spec: Spec,
    laws: list[str],
    spec_file: str,
    cases: list[str] | None = None,
    progress: Callable[[str], None] | None = None,
    keep: Callable[[str, str, Trajectory], None] | None = None,
    margin: bool = True,
) -> dict:
    """Run the battery for each law; returns the JSON-ready result (docs/robustness.md)."""
    settings = spec.robustness or Settings()
    selected = list(settings.cases)
    if cases:
        known = {c.name: c for c in selected}
        unknown = [n for n in cases if n not in known]
        if unknown:
            raise FxtError(
                f"unknown case {', '.join(unknown)}; cases of this spec: {', '.join(known)}"
            )
        selected = [known[n] for n in cases]
    say = progress or (lambda _msg: None)
    t_final = float(settings.t_final or spec.simulation.t_final)
    luts = {name: prepare_law(spec, name, spec_file) for name in laws}
    h0 = next(iter(luts.values())).law.chain.sample_time
    run = Run(
        t_final=t_final,
        window=min(settings.window, t_final / 2),
        plant_step=settings.plant_step or min(h0, PLANT_STEP),
        seed=settings.seed,
    )
    u_max = next(iter(luts.values())).law.chain.u_max
    if any(
        c.saturation_factor is not None and (c.actuator_factor is None or u_max is None)
        for c in selected
    ):
        run.sat_reference = saturation_reference(spec, spec_file, luts, run, say)
    result = {
        "spec": spec.name,
        "t_final": t_final,
        "window": run.window,
        "plant_step": run.plant_step,
        "seed": run.seed,
        "sat_reference": run.sat_reference,
        "laws": {},
    }
    for name, lut in luts.items():
        rows = []
        for k, case in enumerate(selected, 1):
            start = time.perf_counter()
            row = run_case(
                lut,
                case,
                run,
                None if keep is None else lambda label, traj, name=name: keep(name, label, traj),
            )
            rows.append(row)
            say(
                f"robustness: {name} {case.name} ({k}/{len(selected)}): {_verdict(row)} "
                f"[{time.perf_counter() - start:.1f} s]"
            )
        entry = {"rows": rows}
        if margin:
            entry["margins"] = margins(lut.law, spec_file, say, run.plant_step, lut.controller)
        result["laws"][name] = entry
    return result


def margins(
    law: Law,
    spec_file: str,
    progress: Callable[[str], None] | None = None,
    plant_step: float | None = None,
    controllers: Controllers | None = None,
) -> list[dict]:
    """The sample-time margins of the nominal loop and, when the spec has a different true
    plant, of the true-plant loop (:mod:`fxtgen.evaluate.margin`), sharing the C builds."""
    from fxtgen.evaluate.margin import sample_time_margin

    controllers = controllers or fresh_controllers(law, spec_file)
    plants = ["nominal"] + (["true"] if law.chain.plant != law.chain.nominal else [])
    return [
        sample_time_margin(
            law,
            spec_file,
            plant=p,
            progress=progress,
            plant_step=plant_step,
            controllers=controllers,
        )
        for p in plants
    ]


def saturation_reference(
    spec: Spec, spec_file: str, luts: dict[str, LawUnderTest], run: Run, say: Callable[[str], None]
) -> float | None:
    """The reference level of saturation_factor: the spec's own law's nominal loop, peak |u|
    over [SAT_FROM s, t_final], the same for every law under test."""
    own = spec.controller.law
    lut = luts.get(own) or prepare_law(spec, own, spec_file)
    ch = replace(lut.law.chain, plant=lut.law.chain.nominal)
    cond = Conditions(
        substeps=substeps(ch.sample_time, run.plant_step), hold=True, escape=escape_bounds(ch)
    )
    traj = simulate(
        replace(lut.law, chain=ch),
        t_final=run.t_final,
        controller=lut.controller(ch.sample_time),
        conditions=cond,
    )
    peak = input_activity(traj, min(SAT_FROM, run.t_final / 2))["peak_abs_u"]
    if not peak or traj.message is not None:
        say(
            "robustness: the nominal loop diverged or its u is 0: no peak |u| to scale the "
            "saturation cases by (they are skipped; give saturation: levels instead)"
        )
        return None
    say(
        f"robustness: saturation reference: the nominal loop's peak |u| over "
        f"[{min(SAT_FROM, run.t_final / 2):g}, {run.t_final:g}] s = {peak:.4g}"
    )
    return peak


def _verdict(row: dict) -> str:
    if row.get("skipped"):
        return f"skipped: {row['skipped']}"
    fault = row["first_fault"]
    text = "completed" if row["completed"] else "DIVERGED"
    text += ", constraint held" if row["constraint_held"] else ", constraint VIOLATED"
    if fault:
        text += f", first fault {fault['kind']} at {fault['t']:.3g} s"
    return text


# ------------------------------------------------------------------------------------ output

COLUMNS = (
    ("done", "completed"),
    ("held", "constraint_held"),
    ("fault", "first_fault"),
    ("err late", "max_error_late"),
    ("peak|u|", "peak_u"),
    ("|u| late", "peak_u_late"),
    ("TV(u)/s", "tv_u_late"),
    ("f(u) Hz", "freq_u_late"),
)


def cell(row: dict, key: str) -> str:
    if row.get("skipped"):
        return "n/a"
    v = row[key]
    if key == "first_fault":
        return "-" if v is None else f"{v['kind']} {v['t']:.3g}"
    if key == "completed" and "starts" in row:
        return f"{sum(r['completed'] for r in row['starts'])}/{len(row['starts'])}"
    if key == "constraint_held" and "starts" in row:
        return f"{sum(r['constraint_held'] for r in row['starts'])}/{len(row['starts'])}"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if v is None:
        return "-"
    return f"{v:.3g}"


def format_table(result: dict) -> str:
    """The battery as a text table, the laws side by side, then the sample-time margins."""
    laws = list(result["laws"])
    widths = (5, 5, 17, 9, 9, 9, 9, 8)
    head = " | ".join(
        " ".join(f"{c[0]:>{w}}" for c, w in zip(COLUMNS, widths, strict=True)) for _ in laws
    )
    lines = [
        f"{result['spec']}: {result['t_final']:g} s, late window [{result['window']:g}, "
        f"{result['t_final']:g}] s, plant RK4 step {result['plant_step']:g} s; "
        f"laws: {' | '.join(laws)}",
        f"{'case':<12} {head}",
    ]
    for k, row in enumerate(result["laws"][laws[0]]["rows"]):
        cells = [
            " ".join(
                f"{cell(result['laws'][law]['rows'][k], key):>{w}}"
                for (_, key), w in zip(COLUMNS, widths, strict=True)
            )
            for law in laws
        ]
        lines.append(f"{row['case']:<12} {' | '.join(cells)}")
    return "\n".join(lines + footer(result))


def footer(result: dict) -> list[str]:
    """The clip levels of the saturation cases and the sample-time margins."""
    from fxtgen.evaluate.margin import describe

    rows = next(iter(result["laws"].values()))["rows"]
    clips = [f"{r['case']} |u| <= {r['u_limit']:.4g}" for r in rows if r.get("u_limit")]
    lines = [f"clipped: {', '.join(clips)}"] if clips else []
    for law, entry in result["laws"].items():
        for m in entry.get("margins", []):
            lines.append(f"sample-time margin ({law}, {m['plant']} loop): {describe(m)}")
        check = margin_agreement(entry)
        if check:
            lines.append(f"sample-time rows vs margin ({law}): {check}")
    return lines


def margin_agreement(entry: dict) -> str | None:
    """Whether the rows that only change the sample time agree with the margin of the same
    plant: held at h <= the stable end, not held at h >= the unstable end."""
    margins = {m["plant"]: m for m in entry.get("margins", [])}
    said = []
    for row in entry["rows"]:
        case = PRESETS.get(row["case"])
        if case is None or case.sample_time is None or row.get("skipped"):
            continue
        m = margins.get(case.plant) or margins.get("nominal")
        if m is None:
            continue
        if row.get("own_gains"):  # `gains: auto` chose this row's gains for its h
            said.append(f"{row['case']} not judged (gains: auto for its h)")
            continue
        h = row["sample_time"]
        expect = (
            True
            if m["stable"] is not None and h <= m["stable"]
            else False
            if m["unstable"] is not None and h >= m["unstable"]
            else None
        )
        if expect is None:
            continue
        verdict = "held" if row["constraint_held"] else "not held"
        ok = "agrees" if expect == row["constraint_held"] else "DISAGREES"
        said.append(f"{row['case']} {verdict} ({ok})")
    return ", ".join(said) or None


def markdown_table(result: dict) -> str:
    """The battery as a markdown table (laws side by side), then the margins."""
    laws = list(result["laws"])
    tag = (lambda law: f" ({law})") if len(laws) > 1 else (lambda law: "")
    head = ["case", *[f"{c[0]}{tag(law)}" for law in laws for c in COLUMNS]]
    lines = [
        "| " + " | ".join(h.replace("|", "\\|") for h in head) + " |",
        "|" + "---|" * len(head),
    ]
    for k, row in enumerate(result["laws"][laws[0]]["rows"]):
        cells = [cell(result["laws"][law]["rows"][k], key) for law in laws for _, key in COLUMNS]
        lines.append(f"| {row['case']} | " + " | ".join(cells) + " |")
    return "\n".join([*lines, "", *(f"- {f}" for f in footer(result))]) + "\n"


def write_outputs(
    result: dict,
    trajs: dict[tuple[str, str], Trajectory],
    csv_dir: str | None,
    plot_dir: str | None,
) -> list[Path]:
    """CSV of every run (``<law>_<case>.csv``) and a plot of u per case (laws overlaid)."""
    from fxtgen.report.metrics import write_csv

    written = []
    if csv_dir:
        for (law, label), traj in trajs.items():
            written.append(write_csv(traj, Path(csv_dir) / f"{law}_{label}.csv"))
    if plot_dir:
        from fxtgen.report.plots import plot_inputs

        labels = dict.fromkeys(label for _, label in trajs)
        for label in labels:
            runs = {law: traj for (law, lab), traj in trajs.items() if lab == label}
            written.append(
                plot_inputs(runs, f"{result['spec']}: {label}", Path(plot_dir) / f"{label}.png")
            )
    return written
