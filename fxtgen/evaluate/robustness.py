"""`fxtgen robustness`: the battery of sampled closed loops through the generated C.

Every case (:mod:`fxtgen.model.cases`) is a sampled loop of the true plant (or the nominal
model) with the generated C controller, run by the closed-loop simulator in C
(:mod:`fxtgen.targets.sim`: the controller's C linked with the plant printed to C, RK4 substeps
with the input held, and the case's departures: noise, clipping, compute delay, actuator lag
and gain, sensor resolution and bias, jitter), one build per law variant, cached by content;
the rows on Dask workers when asked (``workers``). The loop keeps going through controller
faults with the output the C returns, as a deployed controller would, and stops only when the
plant state diverges (leaves ten times its box). Definitions of every number:
docs/robustness.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from fxtgen.analysis.analyze import analyze
from fxtgen.analysis.structure import inline_parameters
from fxtgen.derive.law import Law
from fxtgen.errors import FxtError, SpecError
from fxtgen.evaluate.margin import PLANT_STEP, escape_bounds, substeps
from fxtgen.laws import FAMILIES
from fxtgen.model.cases import GROUPS, PRESETS, Case, Settings
from fxtgen.model.expr import Binary, Expr
from fxtgen.model.problem import Chain, Spec, Where
from fxtgen.model.status import STATUS_CONSTRAINT, STATUS_NAMES, STATUS_OK
from fxtgen.model.trajectory import RunContext, Trajectory
from fxtgen.report.metrics import (
    _max_abs,
    box_exits,
    chatter_share,
    input_activity,
    max_abs_error_window,
    run_warnings,
)
from fxtgen.sim.closed_loop import run_context, yd_value
from fxtgen.spec.parser import parse_expr
from fxtgen.targets.sim import Engine, Sources
from fxtgen.targets.sim_h import SampleTimes, link_time_sources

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


def expand_cases(names: list[str], battery: tuple[str, ...]) -> list[str]:
    """Case names with the groups replaced by their cases, each name once: ``default`` the
    spec's battery (``battery``), ``deploy`` :data:`fxtgen.model.cases.DEPLOY_CASES`, ``all``
    both."""
    groups = {**GROUPS, "default": battery, "all": (*battery, *GROUPS["deploy"])}
    out: list[str] = []
    for name in names:
        out.extend(groups.get(name, (name,)))
    return list(dict.fromkeys(out))


@dataclass
class LawUnderTest:
    """One law of the battery: its derivation and its simulators (``engine(h, disturbance)``:
    the closed-loop simulator of this law built at sample time h, rendered once)."""

    name: str
    spec: Spec
    law: Law
    spec_file: str

    variants: dict = field(init=False, default_factory=dict)
    rendered: dict = field(init=False, default_factory=dict)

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
        as `sensors.noise` (only adaptive families have noise bands, fxtgen.analysis.noise),
        and for a saturation row, with its clip level declared as `actuator.max`
        (docs/robustness.md); itself when the row declares nothing new."""
        if noise is not None and not FAMILIES[self.name].adaptive:
            noise = None
        if u_max == self.law.chain.u_max:
            u_max = None
        if noise is None and u_max is None:
            return self
        spec = (
            self.spec
            if noise is None
            else replace(self.spec, sensors=replace(self.spec.sensors, noise=noise))
        )
        if u_max is not None:
            spec = replace(spec, actuator=replace(spec.actuator, max=u_max))
        return self._rebuilt(("declared", noise, u_max), spec)

    def tracking(self, reference: Expr | None) -> LawUnderTest:
        """The law rebuilt for another y_d (a reference row), as a user would rebuild it."""
        if reference is None:
            return self
        return self._rebuilt(("reference", str(reference)), replace(self.spec, reference=reference))

    def sources(self, h: float, disturbance: Expr | None) -> Sources:
        """The closed-loop simulator of this law at sample time h, a link-time constant
        (rendered, not compiled: the rows of one law share the compile of its C),
        with ``disturbance`` added to the last state equation."""
        key = (h, None if disturbance is None else str(disturbance))
        if key not in self.rendered:
            law = replace(self.law, chain=replace(self.law.chain, sample_time=h))
            self.rendered[key] = link_time_sources(law, self.spec, self.spec_file, disturbance)
        return self.rendered[key]


def prepare_law(spec: Spec, law: str, spec_file: str) -> LawUnderTest:
    s = law_spec(spec, law)
    return LawUnderTest(law, s, analyze(s).law, spec_file)


def case_parameters(spec: Spec, case: Case) -> dict[str, float]:
    """The parameter values of a case's plant: the true plant's (or the model's), with every
    parameter the true plant sets (the model's, without a plant) scaled by ``case.params``."""
    nominal = case.plant == "nominal"
    values = dict(spec.parameters) if nominal else {**spec.parameters, **spec.plant_parameters}
    if case.params is not None:
        scaled = spec.plant_parameters if spec.plant_parameters and not nominal else values
        values.update({k: case.params * v for k, v in scaled.items()})
    return values


def case_plant(spec: Spec, chain: Chain, case: Case) -> tuple:
    """The plant equations of a case: true plant or model, parameters scaled, disturbance."""
    nominal = case.plant == "nominal"
    plant = list(chain.nominal if nominal else chain.plant)
    if case.params is not None:
        exprs = spec.dynamics if nominal else (spec.plant or spec.dynamics)
        plant = [inline_parameters(f, case_parameters(spec, case)) for f in exprs]
    if case.disturbance is not None:
        plant[-1] = Binary("+", plant[-1], case.disturbance)
    return tuple(plant)


def reference_scale(chain: Chain, t_final: float) -> tuple[float, float]:
    """(centre c, half-range A) of the spec's y_d over [0, t_final] (1000 samples); A falls
    back to a tenth of x_1's box half-width for a constant y_d."""
    t = np.linspace(0.0, t_final, 1001)
    yd = np.asarray(yd_value(chain).map(t.size)(t), dtype=float).ravel()
    lo, hi = float(np.min(yd)), float(np.max(yd))
    a = (hi - lo) / 2
    if not a > 0:
        box = chain.box[chain.plant_states[0]]
        a = (box[1] - box[0]) / 20
    return (lo + hi) / 2, a


def case_reference(chain: Chain, shape: str | Expr | None, t_final: float) -> Expr | None:
    """The y_d of a reference row: an expression as given, or a shape that starts where the
    spec's y_d starts (y0 = y_d(0)), scaled to its half-range A (:func:`reference_scale`) and
    heading towards the plant's initial output (s = +1 if x_1(0) >= y0, else -1), so that the
    spec's start is as far from the new y_d as from its own: ``sin3t`` y0 + A sin(3 t);
    ``step`` y0 + s A/2 (1 + tanh((t - T/4) / (T/40))), a smoothed step of A at a quarter of
    the run T; ``setpoint`` the constant y0 + s A/2."""
    if shape is None or not isinstance(shape, str):
        return shape
    _, a = reference_scale(chain, t_final)
    y0 = float(yd_value(chain)(0.0))
    s = a / 2 if chain.initial_state[0] >= y0 else -a / 2
    text = {
        "sin3t": f"{y0!r} + {a!r}*sin(3*t)",
        "step": f"{y0!r} + {s!r}*(1 + tanh((t - {t_final / 4!r})/{t_final / 40!r}))",
        "setpoint": f"{y0 + s!r}",
    }[shape]
    return parse_expr(text, {"t"}, Where())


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
    "box_held",
    "first_fault",
    "fault_samples",
    "message",
    "t_end",
    "max_error_late",
    "peak_u",
    "peak_u_late",
    "tv_u_late",
    "freq_u_late",
    "rms_u_hf_late",
    "theta_end",
    "theta_over_cap",
    "u_chatter",
    "warnings",
)


def theta_caps(chain: Chain) -> tuple[float | None, ...]:
    """The cap of each theta_i: the smaller of `gains: auto`'s clip and the projection's
    bound (None where theta_i has neither)."""
    return tuple(None if math.isinf(c) else c for c in run_context(chain).theta_cap)


def loop_row(traj: Trajectory, window: float, caps: tuple[float | None, ...] | None = None) -> dict:
    """The figures of one run (docs/robustness.md): completed, constraint held, box held,
    first fault, errors and input activity overall and over [window, t_final], theta at the
    end against its cap (``caps``, per step).

    Held: from the first sample on, every |z_i| the controller reports < kb_i (z_1 against
    the reference it tracks, y_d blended from the plant's output over the smooth start) and
    no CONSTRAINT fault; the plant's own |y - y_d| < kb_1 from the end of the smooth start on
    (t >= t_0 + T, where that reference is y_d itself: docs/spec.md `constraints`)."""
    t = np.asarray(traj.t, dtype=float)
    status = np.zeros(t.size, int) if traj.status is None else np.asarray(traj.status)
    bad = np.flatnonzero(status != 0)
    e1 = np.abs(traj.y - traj.yd)
    z_ratio = np.abs(traj.z) / traj.kb if t.size else np.zeros((0, 1))
    blended = t < t[0] + traj.context.transition if t.size else np.zeros(0, bool)
    held = bool(
        t.size
        and traj.message is None
        and np.all((e1 < traj.kb[0]) | blended)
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
    theta = [float(v) for v in traj.theta[-1]] if t.size else None
    ratios = (
        []
        if theta is None or caps is None
        else [v / c for v, c in zip(theta, caps, strict=True) if c is not None and c > 0]
    )
    return {
        "completed": traj.message is None,
        "constraint_held": held,
        "box_held": bool(t.size and traj.message is None and not box_exits(traj)),
        "first_fault": fault,
        "fault_samples": int(bad.size),
        "message": traj.message,
        "t_end": float(t[-1]) if t.size else None,
        "max_error_late": max_abs_error_window(traj, window) if traj.message is None else None,
        "peak_u": _max_abs(traj.u),
        "peak_u_late": late["peak_abs_u"],
        "tv_u_late": late["tv_u_per_s"],
        "freq_u_late": late["freq_u_hz"],
        "rms_u_hf_late": late["rms_u_hf"],
        "theta_end": theta,
        "theta_over_cap": max(ratios) if ratios else None,
        "u_chatter": chatter_share(traj, window),
        "warnings": run_warnings(traj, window),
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
        "box_held": all(r["box_held"] for r in rows),
        "first_fault": min(faults, key=lambda f: f["t"]) if faults else None,
        "fault_samples": sum(r["fault_samples"] for r in rows),
        "message": f"{sum(r['completed'] for r in rows)} of {len(rows)} starts completed, "
        f"{sum(r['constraint_held'] for r in rows)} held the constraint",
        "t_end": min(r["t_end"] or 0.0 for r in rows),
        "theta_end": None,
        **{
            k: _worst([r[k] for r in rows])
            for k in (
                "max_error_late",
                "peak_u",
                "peak_u_late",
                "tv_u_late",
                "freq_u_late",
                "rms_u_hf_late",
                "theta_over_cap",
                "u_chatter",
            )
        },
        "warnings": _sweep_warnings(rows),
    }


def _sweep_warnings(rows: list[dict]) -> list[str]:
    """The starts' warnings, one line per kind (chatter, cap): which starts, then the first
    one's text (13 lines of the same cap warning were printed for a sweep of 13)."""
    kinds: dict[str, list[tuple[int, str]]] = {}
    for k, r in enumerate(rows, 1):
        for w in r["warnings"]:
            kinds.setdefault(w.split(":")[0], []).append((k, w))
    out = []
    for found in kinds.values():
        k, w = found[0]
        if len(found) == 1:
            out.append(f"start {k}: {w}")
            continue
        runs: list[list[int]] = []
        for j, _ in found:
            if runs and runs[-1][-1] == j - 1:
                runs[-1].append(j)
            else:
                runs.append([j])
        starts = ", ".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else f"{r[0]}" for r in runs)
        out.append(f"starts {starts} ({len(found)} of {len(rows)}), the first: {w}")
    return out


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
        assert run.sat_reference is not None  # else skip_reason() skipped the row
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


def box_widths(chain: Chain) -> np.ndarray:
    """hi - lo of each plant state's box."""
    return np.array([chain.box[s][1] - chain.box[s][0] for s in chain.plant_states])


def sensor_quanta(case: Case, width: np.ndarray) -> list[float]:
    """Each measurement's rounding step: the box over 2^adc_bits, or the case's resolution
    (one quantum for all states, or one each), else 0 (none)."""
    if case.adc_bits:
        return list(width / 2.0**case.adc_bits)
    if case.resolution is not None:
        return list(np.broadcast_to(np.asarray(case.resolution, dtype=float), width.shape))
    return [0.0] * width.size


def sensor_noise(case: Case, chain: Chain) -> tuple[float, ...] | None:
    """sigma per plant state: ``noise`` (absolute) or ``noise_box`` x the box half-width."""
    if case.noise is not None:
        return case.noise if isinstance(case.noise, tuple) else (case.noise,) * chain.n
    if case.noise_box is not None:
        return tuple(float(v) for v in case.noise_box * box_widths(chain) / 2)
    return None


def scenario_fields(
    case: Case, spec: Spec, chain: Chain, run: Run, limit: float | None, h: float
) -> dict:
    """The simulator's scenario of a case (templates/sim.h.j2), as field -> value."""
    width = box_widths(chain)
    params = case_parameters(spec, case)
    noise = sensor_noise(case, chain)
    return {
        "p": [params[k] for k in spec.parameters] or [0.0],
        "noise": list(noise) if noise is not None else [0.0] * chain.n,
        "noise_hz": case.noise_hz or 0.0,
        "bias": list((case.bias or 0.0) * width),
        "quant": sensor_quanta(case, width),
        "escape": list(escape_bounds(chain)),
        "u_min": -limit if limit is not None else -math.inf,
        "u_max": limit if limit is not None else math.inf,
        "jitter": case.jitter or 0.0,
        "delay": case.delay or 0,
        "lag": case.lag or 0.0,
        "gain_rate": (case.gain_drift or 0.0) / run.t_final,
        "gain_step": case.gain_step or 0.0,
        "gain_step_t": (case.gain_step_at if case.gain_step_at is not None else run.t_final / 4)
        if case.gain_step
        else 0.0,
        "t_final": run.t_final,
        "seed": run.seed,
        "hold": 1,
        "substeps": substeps(h, run.plant_step),
    }


@dataclass(frozen=True)
class Loop:
    """One closed loop of a row, ready for the simulator (on any Dask worker): the rendered
    simulator, the scenario's fields, the caps of theta."""

    label: str
    src: Sources
    model: str
    fields: dict
    caps: tuple[float | None, ...]
    x1_0: float | None = None
    context: RunContext | None = None  # what the figures and warnings say about the run


def run_loops(loops: list[Loop], window: float, keep: bool) -> list[tuple[dict, Trajectory | None]]:
    """(row figures, the trajectory when ``keep``) of each loop (a Dask task; also in-process)."""
    out = []
    for lp in loops:
        eng = Engine.from_sources(lp.src)
        sc = eng.scenarios(1, lp.model)
        for key, value in lp.fields.items():
            sc[key] = value
        traj, _ = eng.trajectory(sc[0], context=lp.context)
        row = loop_row(traj, window, lp.caps)
        out.append(
            ({**row, **({} if lp.x1_0 is None else {"x1_0": lp.x1_0})}, traj if keep else None)
        )
    return out


def plan_case(lut: LawUnderTest, case: Case, run: Run) -> tuple[dict, list[Loop]]:
    """The row's settings (what the table and JSON say besides the figures) and its loops
    (none when the case cannot run on this spec: then the row says why)."""
    h = case.sample_time or lut.law.chain.sample_time

    def skipped(why: str) -> tuple[dict, list[Loop]]:
        return {
            "case": case.name,
            "sample_time": h,
            "u_limit": None,
            "skipped": why,
            **dict.fromkeys(ROW_KEYS),
        }, []

    try:  # the rebuilds a row asks for, as a user would make them, may refuse the spec
        lut = lut.tracking(case_reference(lut.law.chain, case.reference, run.t_final))
        own = lut.at(h) is not lut  # `gains: auto` re-chose the gains for this h
        lut = lut.at(h)
        why = skip_reason(case, lut, run)
        if why:
            return skipped(why)
        limit = clip_level(case, lut.law.chain, run)
        lut = lut.declaring(
            sensor_noise(case, lut.law.chain) if case.noise is not None else None, limit
        )
    except SpecError as e:  # one row's rebuild, not the battery (a reference kb_2 cannot start)
        return skipped(f"the spec as written does not build for this row: {e}")
    ch = replace(lut.law.chain, sample_time=h)
    src = lut.sources(h, case.disturbance)
    fields = scenario_fields(case, lut.spec, ch, run, limit, h)
    caps = theta_caps(ch)
    context = run_context(ch)
    if case.x0_sweep is None:
        loops = [
            Loop(
                case.name,
                src,
                case.plant,
                {**fields, "x0": list(ch.initial_state)},
                caps,
                context=context,
            )
        ]
    else:
        loops = [
            Loop(
                f"{case.name}_{k + 1:02d}",
                src,
                case.plant,
                {**fields, "x0": list(rest_state(ch, x1))},
                caps,
                x1,
                context,
            )
            for k, x1 in enumerate(sweep_starts(ch, *case.x0_sweep))
        ]
    meta = {
        "case": case.name,
        "sample_time": h,
        "u_limit": limit,
        "sensors_noise": list(ch.noise) if ch.noise else None,
        "actuator_max": ch.u_max,
        "transition": ch.transition,
        "gains_auto": list(ch.gains_auto),
        "own_gains": own,
        "theta_cap": list(caps),
    }
    return meta, loops


def fold_row(
    meta: dict,
    case: Case,
    loops: list[Loop],
    results: list[tuple[dict, Trajectory | None]],
    keep: Callable[[str, Trajectory], None] | None = None,
) -> dict:
    """A row from its settings and the figures of its loops (``keep`` receives each loop's
    label and trajectory)."""
    if keep is not None:
        for lp, (_, traj) in zip(loops, results, strict=True):
            assert traj is not None  # the loops were run with keep
            keep(lp.label, traj)
    if meta.get("skipped"):
        return meta
    rows = [r for r, _ in results]
    out = rows[0] if case.x0_sweep is None else {**sweep_row(rows), "starts": rows}
    return {**meta, **out}


def run_case(
    lut: LawUnderTest,
    case: Case,
    run: Run,
    keep: Callable[[str, Trajectory], None] | None = None,
) -> dict:
    """One row of the battery for one law, in this process (``keep`` receives every
    trajectory)."""
    meta, loops = plan_case(lut, case, run)
    results = run_loops(loops, run.window, keep is not None)
    return fold_row(meta, case, loops, results, keep)


def select_cases(settings: Settings, cases: list[str] | None) -> list[Case]:
    """The cases to run: the spec's (or the default) battery, or those named (any preset or
    case of the spec; groups expanded)."""
    selected = list(settings.cases)
    if not cases:
        return selected
    known = {**PRESETS, **{c.name: c for c in selected}}
    names = expand_cases(cases, tuple(c.name for c in selected))
    unknown = [n for n in names if n not in known]
    if unknown:
        raise FxtError(
            f"unknown case {', '.join(unknown)}; cases of this spec: "
            f"{', '.join(c.name for c in selected)}; presets: "
            f"{', '.join(PRESETS)}; groups: {', '.join(GROUPS)}"
        )
    return [known[n] for n in names]


#: a case's absolute noise beyond this share of a state's half-width: warned as out of scale
NOISE_SHARE = 0.05


def noise_scale_warnings(spec: Spec, cases: list[str] | None) -> list[str]:
    """Cases whose absolute sensor noise (`noise:`, the default rows noise1e-3 and noise1e-2)
    is more than :data:`NOISE_SHARE` of a state's half-width: in a small box (SI units) they
    measure a sensor no one would fit; the deploy rows scale with the box."""
    half = np.array([(hi - lo) / 2.0 for lo, hi in (spec.box[x] for x in spec.states)])
    out = []
    for case in select_cases(spec.robustness or Settings(), cases):
        if case.noise is None:
            continue
        sigma = np.broadcast_to(np.asarray(case.noise, dtype=float), (len(spec.states),))
        j = int(np.argmax(sigma / half))
        if sigma[j] > NOISE_SHARE * half[j]:
            out.append(
                f"case {case.name}: its noise sigma {sigma[j]:g} (absolute, in the states' units) "
                f"is {100 * sigma[j] / half[j]:.3g} % of the half-width of {spec.states[j]}'s box "
                f"({half[j]:g}): out of scale for this box; the rows undeclared1e-3, "
                "undeclared1e-2 and coloured1e-2 (--cases deploy) scale with each box"
            )
    return out


class Executor:
    """Runs the loops of each row: in this process, or on Dask (``workers`` local worker
    processes, or the scheduler at ``scheduler``; the campaign's cluster): rows are submitted
    as they are planned, so the workers run while the next variants are analysed. With local
    workers, each row's simulator is compiled into the machine's simulator cache by one thread
    of this process before the row is submitted (the objects of a law variant's rows, and of
    the margins' and saturation reference's loops, then compiled once, as in one process:
    paper example 22 -> 15 compiles on 2 workers); the workers load it."""

    def __init__(
        self, window: float, keep: bool, workers: int | None = None, scheduler: str | None = None
    ):
        self.window, self.keep = window, keep
        self.client = self.cluster = self.compiler = None
        if workers or scheduler:
            from fxtgen.evaluate.campaign import dask_client

            self.client, self.cluster = dask_client(workers, scheduler)
        if self.cluster is not None:
            self.compiler = ThreadPoolExecutor(1, thread_name_prefix="fxtgen-compile")

    def submit(self, loops: list[Loop]):
        if self.client is None:
            return run_loops(loops, self.window, self.keep)
        if self.compiler is None or not loops:
            return self._submitted(loops)
        return self.compiler.submit(self._submitted, loops, compile_first=True)

    def _submitted(self, loops: list[Loop], compile_first: bool = False):
        if compile_first:
            Engine.compile(loops[0].src)
        assert self.client is not None  # submit() runs in this process without a client
        return self.client.submit(run_loops, loops, self.window, self.keep, pure=False)

    def result(self, pending) -> list[tuple[dict, Trajectory | None]]:
        if self.client is None:
            return pending
        if self.compiler is not None and isinstance(pending, Future):
            pending = pending.result()  # the compile, then the row's task
        return pending.result()

    def close(self) -> None:
        if self.compiler is not None:
            self.compiler.shutdown(wait=True, cancel_futures=True)
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def battery(
    spec: Spec,
    laws: list[str],
    spec_file: str,
    cases: list[str] | None = None,
    progress: Callable[[str], None] | None = None,
    keep: Callable[[str, str, Trajectory], None] | None = None,
    margin: bool = True,
    workers: int | None = None,
    scheduler: str | None = None,
) -> dict:
    """Run the battery for each law; returns the JSON-ready result (docs/robustness.md).
    ``cases``: names (presets, the spec's cases, groups such as ``deploy``); ``workers`` /
    ``scheduler``: run the loops on Dask."""
    settings = spec.robustness or Settings()
    selected = select_cases(settings, cases)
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
    result: dict[str, Any] = {
        "spec": spec.name,
        "t_final": t_final,
        "window": run.window,
        "plant_step": run.plant_step,
        "seed": run.seed,
        "sat_reference": run.sat_reference,
        "laws": {},
    }
    executor = Executor(run.window, keep is not None, workers, scheduler)

    def finish(name: str, case: Case, meta: dict, loops: list[Loop], pending, start: float):
        kept = None if keep is None else (lambda label, traj: keep(name, label, traj))
        row = fold_row(meta, case, loops, executor.result(pending), kept)
        rows = result["laws"].setdefault(name, {"rows": []})["rows"]
        rows.append(row)
        say(
            f"robustness: {name} {case.name} ({len(rows)}/{len(selected)}): {_verdict(row)} "
            f"[{time.perf_counter() - start:.1f} s]"
        )

    try:
        planned = []
        for name, lut in luts.items():
            for case in selected:
                start = time.perf_counter()
                meta, loops = plan_case(lut, case, run)
                item = (name, case, meta, loops, executor.submit(loops), start)
                if executor.client is None:
                    finish(*item)
                else:
                    planned.append(item)
        for item in planned:
            finish(*item)
    finally:
        executor.close()
    if margin:
        for name, lut in luts.items():
            result["laws"][name]["margins"] = margins(
                lut.law, spec_file, say, run.plant_step, spec=lut.spec
            )
    return result


def margins(
    law: Law,
    spec_file: str,
    progress: Callable[[str], None] | None = None,
    plant_step: float | None = None,
    *,
    spec: Spec,
) -> list[dict]:
    """The sample-time margins of the nominal loop and, when the spec has a different true
    plant, of the true-plant loop (:mod:`fxtgen.evaluate.margin`), in one C simulator linked
    at each h (:mod:`fxtgen.targets.sim_h`)."""
    from fxtgen.evaluate.margin import sample_time_margin

    loops = SampleTimes(law, spec, spec_file)
    plants = ["nominal"] + (["true"] if law.chain.plant != law.chain.nominal else [])
    return [
        sample_time_margin(
            law, spec_file, plant=p, progress=progress, plant_step=plant_step, loops=loops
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
    _, loops = plan_case(lut, PRESETS["nominal"], run)
    ((_, traj),) = run_loops(loops, run.window, keep=True)
    assert traj is not None  # keep=True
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
    ("box", "box_held"),
    ("fault", "first_fault"),
    ("err late", "max_error_late"),
    ("peak|u|", "peak_u"),
    ("|u| late", "peak_u_late"),
    ("TV(u)/s", "tv_u_late"),
    ("f(u) Hz", "freq_u_late"),
    ("u>2Hz", "rms_u_hf_late"),
    ("th/cap", "theta_over_cap"),
)
#: the text table's width of each column
WIDTHS = (5, 5, 5, 17, 9, 9, 9, 9, 8, 8, 6)


def cell(row: dict, key: str) -> str:
    if row.get("skipped"):
        return "n/a"
    v = row[key]
    if key == "first_fault":
        return "-" if v is None else f"{v['kind']} {v['t']:.3g}"
    if key == "completed" and "starts" in row:
        return f"{sum(r['completed'] for r in row['starts'])}/{len(row['starts'])}"
    if key in ("constraint_held", "box_held") and "starts" in row:
        return f"{sum(r[key] for r in row['starts'])}/{len(row['starts'])}"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if v is None:
        return "-"
    return f"{v:.3g}"


def format_table(result: dict) -> str:
    """The battery as a text table, the laws side by side, then the sample-time margins."""
    laws = list(result["laws"])
    rows = result["laws"][laws[0]]["rows"]
    name = max([4, *(len(r["case"]) for r in rows)])
    head = " | ".join(
        " ".join(f"{c[0]:>{w}}" for c, w in zip(COLUMNS, WIDTHS, strict=True)) for _ in laws
    )
    lines = [
        f"{result['spec']}: {result['t_final']:g} s, late window [{result['window']:g}, "
        f"{result['t_final']:g}] s, plant RK4 step {result['plant_step']:g} s; "
        f"laws: {' | '.join(laws)}",
        f"{'case':<{name}} {head}",
    ]
    for k, row in enumerate(rows):
        cells = [
            " ".join(
                f"{cell(result['laws'][law]['rows'][k], key):>{w}}"
                for (_, key), w in zip(COLUMNS, WIDTHS, strict=True)
            )
            for law in laws
        ]
        lines.append(f"{row['case']:<{name}} {' | '.join(cells)}")
    return "\n".join(lines + footer(result))


def footer(result: dict) -> list[str]:
    """The clip levels of the saturation cases, why a row is n/a, and the sample-time
    margins."""
    from fxtgen.evaluate.margin import describe

    rows = next(iter(result["laws"].values()))["rows"]
    clips = [f"{r['case']} |u| <= {r['u_limit']:.4g}" for r in rows if r.get("u_limit")]
    lines = [f"clipped: {', '.join(clips)}"] if clips else []
    for law, entry in result["laws"].items():
        lines += [
            f"n/a: {r['case']} ({law}): {r['skipped']}" for r in entry["rows"] if r.get("skipped")
        ]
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
        if replace(case, sample_time=None, plant="true") != Case(case.name):
            continue  # another departure too (h10+delay1): the margin does not speak of it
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
            plants = sorted({traj.context.plant for traj in runs.values() if traj.context.plant})
            title = f"{result['spec']}: case {label} (laws {' | '.join(runs)}"
            title += f", {' / '.join(plants)})" if plants else ")"
            written.append(plot_inputs(runs, title, Path(plot_dir) / f"{label}.png"))
    return written


def row_warnings(result: dict) -> list[str]:
    """Every row's warnings (chatter, theta at its cap), prefixed with its law and case."""
    return [
        f"{law} {row['case']}: {w}"
        for law, entry in result["laws"].items()
        for row in entry["rows"]
        for w in row.get("warnings") or ()
    ]
