"""The sample-time margin: the largest sample time at which the sampled nominal loop stays
stable (`fxtgen check`, `fxtgen robustness`; docs/robustness.md).

Method: a bracketing and bisection of simulations. A trial at sample time h runs the generated
C at h in the sampled loop of the nominal model (or of the true plant) from the spec's initial
state over t_final (plant by RK4 substeps, input held); h is stable when that run completes
without a controller fault (every |z_i| < kb_i, Newton converged, finite) and without the plant
leaving ten times its box. Given the spec, the loops run in the C closed-loop simulator linked
at each h (:mod:`fxtgen.targets.sim_h`: one compile for every h); else each h is a C build
driven through its Python binding (:func:`trial`, the same loop, ~40x slower). Linearising
instead is not possible: the last step's
S_p(zeta_N) = |zeta_N|^p is not Lipschitz at zeta_N = 0, so the Jacobian of the sampled loop
along the converged trajectory is unbounded (docs/robustness.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from fxtgen.codegen.loader import build_temporary
from fxtgen.derive.law import Law
from fxtgen.model.problem import Chain
from fxtgen.model.status import STATUS_TEXT
from fxtgen.sim.closed_loop import Conditions, sample_count, simulate
from fxtgen.targets.sim_h import SampleTimes

#: sample times tried above the spec's: h, 2h, 4h, ... up to H_MAX (s)
H_MAX = 0.1
#: below the spec's h when that is unstable: h/2, h/4, ... at most this many halvings
HALVINGS = 4
#: geometric bisections of the bracket [stable, unstable]: ratio 2^(1/2^REFINE)
REFINE = 3

#: a run diverged once some |x_j| exceeds ESCAPE times the larger end of x_j's box
ESCAPE = 10.0
#: the fine plant step (s) when the robustness section does not set plant_step
PLANT_STEP = 1e-3


def escape_bounds(chain: Chain) -> tuple[float, ...]:
    """ESCAPE x max(|lo|, |hi|) of each plant state's box."""
    return tuple(ESCAPE * max(abs(v) for v in chain.box[s]) for s in chain.plant_states)


def substeps(h: float, plant_step: float) -> int:
    """RK4 substeps per sample so that the plant step is at most ``plant_step``."""
    return max(1, math.ceil(h / plant_step - 1e-9))


Controllers = Callable[[float], object]


def fresh_controllers(law: Law, spec_file: str) -> Controllers:
    """h -> a new controller of the generated C rebuilt at sample time h (one build per h)."""
    builds: dict[float, Any] = {}  # the loaded bindings (modules made at run time)

    def controller(h: float):
        if h not in builds:
            lw = replace(law, chain=replace(law.chain, sample_time=h))
            builds[h] = build_temporary(lw, "double", spec_file)
        return builds[h].Controller()

    return controller


def trial(law: Law, h: float, controllers: Controllers, horizon: float, plant_step: float) -> dict:
    """One sampled loop of ``law.chain.plant`` at sample time h: {"h", "stable", "why"}."""

    ch = replace(law.chain, sample_time=h)
    lw = replace(law, chain=ch)
    traj = simulate(
        lw,
        t_final=horizon,
        controller=controllers(h),
        conditions=Conditions(substeps=substeps(h, plant_step), escape=escape_bounds(ch)),
    )
    return {
        "h": h,
        "stable": traj.message is None,
        "why": traj.message or f"{horizon:g} s without a fault",
    }


def simulated_trial(
    loops: SampleTimes, chain: Chain, plant: str, h: float, horizon: float, plant_step: float
) -> dict:
    """:func:`trial` with the loop in the C simulator at h (``plant``: "nominal" or "true")."""
    sample_count(replace(chain, sample_time=h), horizon)  # the same bounds on the samples
    sc = loops.scenarios(1, plant)
    sc["t_final"] = horizon
    sc["substeps"] = substeps(h, plant_step)
    sc["escape"] = escape_bounds(chain)
    m = loops.run(h, sc)[0]
    status = int(m["status"])
    why = f"{horizon:g} s without a fault"
    if status != 0:  # the words of fxtgen.sim.closed_loop.simulate
        why = f"stopped at t = {int(m['samples']) * h:.4f} s: {STATUS_TEXT[status]}"
    elif int(m["violations"]):
        why = (
            f"constraint violated at t = {float(m['t_violation']):.4f} s (|z_i| >= kb_i): "
            "fallback output while outside"
        )
    return {"h": h, "stable": status == 0 and not int(m["violations"]), "why": why}


def sample_time_margin(
    law: Law,
    spec_file: str,
    *,
    plant: str = "nominal",
    horizon: float | None = None,
    plant_step: float | None = None,
    progress: Callable[[str], None] | None = None,
    controllers: Controllers | None = None,
    loops: SampleTimes | None = None,
) -> dict:
    """Bracket and bisect the largest stable sample time (see the module docstring) of the
    loop with the nominal model (``plant="nominal"``) or the spec's true plant (``"true"``).

    Returns {"method", "plant", "horizon", "spec_h", "stable" (largest h found stable, None if
    none), "unstable" (smallest h found unstable, None if none up to H_MAX), "trials"}.
    ``loops``: the trials in the C simulator (:func:`simulated_trial`); else ``controllers``
    (h -> controller, to share C builds; default: fresh ones) in Python loops (:func:`trial`).
    """

    ch = law.chain
    if plant == "nominal":
        law = replace(law, chain=replace(ch, plant=ch.nominal))
    h0 = ch.sample_time
    horizon = horizon or ch.t_final
    step = plant_step or min(h0, PLANT_STEP)
    if loops is None:
        controllers = controllers or fresh_controllers(law, spec_file)
    trials: list[dict] = []

    def run(h: float) -> bool:
        if loops is not None:
            r = simulated_trial(loops, ch, plant, h, horizon, step)
        else:
            assert controllers is not None  # made above when loops is None
            r = trial(law, h, controllers, horizon, step)
        trials.append(r)
        if progress:
            progress(
                f"margin ({plant} loop): h = {h * 1e3:.4g} ms: "
                f"{'stable' if r['stable'] else 'UNSTABLE'} ({r['why']})"
            )
        return r["stable"]

    lo: float | None = None
    hi: float | None = None
    if run(h0):
        lo = h0
        while lo < H_MAX:
            h = min(2 * lo, H_MAX)
            if not run(h):
                hi = h
                break
            lo = h
    else:
        hi = h0
        for _ in range(HALVINGS):
            if run(hi / 2):
                lo = hi / 2
                break
            hi /= 2
    if lo is not None and hi is not None:
        for _ in range(REFINE):
            mid = math.sqrt(lo * hi)
            if run(mid):
                lo = mid
            else:
                hi = mid
    return {
        "method": "bisection of sampled loops",
        "plant": plant,
        "horizon": horizon,
        "spec_h": h0,
        "stable": lo,
        "unstable": hi,
        "trials": trials,
    }


def describe(m: dict) -> str:
    """One line: the margin, the bracket, how it was found."""
    how = f"(bisection of {m['horizon']:g} s {m['plant']} loops, {len(m['trials'])} trials)"
    if m["stable"] is None:  # what stopped the shortest h: a fault at every h tried
        h = f"{m['unstable'] * 1e3:.4g} ms"
        last = min(m["trials"], key=lambda r: r["h"])["why"]
        return f"unstable down to {h} {how}; at {h}: {last}"
    if m["unstable"] is None:
        return f"stable up to at least {m['stable'] * 1e3:.4g} ms {how}"
    return (
        f"stable up to {m['stable'] * 1e3:.4g} ms, unstable at {m['unstable'] * 1e3:.4g} ms {how}"
    )


def warning(m: dict) -> str | None:
    """The check's warning when the spec's sample time is above half the margin (of the
    nominal or the true-plant loop)."""
    h0 = m["spec_h"]
    if m["stable"] is None or m["stable"] < h0:
        return (
            f"the sampled {m['plant']} loop is unstable at the spec's sample_time "
            f"{h0 * 1e3:.4g} ms: {describe(m)}"
        )
    if m["unstable"] is not None and h0 > m["stable"] / 2:
        return f"sample_time {h0 * 1e3:.4g} ms is above half the sample-time margin ({describe(m)})"
    return None
