"""Sample-time-aware gains (`fxtgen check --gains`, docs/spec.md).

The fixed-time gains k_i, kp_i, kq_i are scaled together by the factors of :data:`SCALES`, in
that order (the spec's own gains first, then the closest changes), and the first scale whose
sampled nominal loop runs :data:`HORIZON` seconds without a fault both at the spec's sample time
h and at :data:`TARGET` x h is chosen, so that the sample-time margin of
:mod:`fxtgen.evaluate.margin`
is at least 2 h. Each trial is one closed loop of :func:`fxtgen.evaluate.margin.trial` through the
generated C, the chain re-analysed from the spec with the scaled gains (so `kb: auto` is chosen
afresh). The margin is not monotonic in the gains (measured, docs/control-law.md section 6),
hence a search and not a formula.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

from fxtgen.evaluate.margin import fresh_controllers, trial
from fxtgen.model.problem import Spec
from fxtgen.model.settings import Gain

#: gain scales tried in turn: the spec's gains, then halved, doubled, quartered, quadrupled
SCALES = (1.0, 0.5, 2.0, 0.25, 4.0)
#: the sample-time margin asked for, in multiples of the spec's h
TARGET = 2.0
#: seconds of each trial loop (at most t_final)
HORIZON = 5.0
#: smallest k_i a scale may give (the contract needs k_i > 1/2)
K_MIN = 0.6


def scaled_spec(spec: Spec, scale: float) -> Spec:
    """``spec`` with k, kp, kq (scalars or per-step lists) times ``scale``, k at least K_MIN."""

    def times(key: str, v: float) -> float:
        w = float(v) * scale
        return max(w, K_MIN) if key == "k" and scale != 1.0 else w

    def scaled(key: str, v: Gain) -> Gain:
        return tuple(times(key, x) for x in v) if isinstance(v, tuple) else times(key, v)

    c = spec.controller
    return replace(
        spec,
        controller=replace(c, k=scaled("k", c.k), kp=scaled("kp", c.kp), kq=scaled("kq", c.kq)),
    )


def _gains(spec: Spec) -> dict[str, Gain]:
    """k, kp, kq of the spec's controller section, as written (one value or one per step)."""
    c = spec.controller
    return {"k": c.k, "kp": c.kp, "kq": c.kq}


def choose_gains(
    spec: Spec,
    spec_file: str,
    say: Callable[[str], None] | None = None,
    run: Callable | None = None,
) -> dict:
    """The first scale of :data:`SCALES` whose nominal loop is stable at h and TARGET x h.

    Returns {"scale", "gains" ({k, kp, kq} as in the spec), "met" (False: none met the target,
    the spec's gains kept), "tried" [{"scale", "stable_h", "stable_2h", "why"}]}. ``run``
    (law, h) -> {"stable", "why"} replaces the C trials (tests)."""
    from fxtgen.analysis.analyze import analyze

    tried = []
    for scale in SCALES:
        sp = scaled_spec(spec, scale)
        law = analyze(sp).law
        ch = law.chain
        law = replace(law, chain=replace(ch, plant=ch.nominal))
        h = ch.sample_time
        run_one = run or _c_trials(law, spec_file)
        results = [run_one(law, h), run_one(law, TARGET * h)]
        row = {
            "scale": scale,
            "stable_h": results[0]["stable"],
            "stable_2h": results[1]["stable"],
            "why": next((r["why"] for r in results if not r["stable"]), ""),
        }
        tried.append(row)
        if say:
            say(
                f"gains x {scale:g}: h {'stable' if row['stable_h'] else 'UNSTABLE'}, "
                f"{TARGET:g} h {'stable' if row['stable_2h'] else 'UNSTABLE'}"
            )
        if row["stable_h"] and row["stable_2h"]:
            return {
                "scale": scale,
                "gains": _gains(sp),
                "met": True,
                "tried": tried,
            }
    return {
        "scale": 1.0,
        "gains": _gains(spec),
        "met": False,
        "tried": tried,
    }


def _c_trials(law, spec_file: str) -> Callable:
    """(law, h) -> one :func:`fxtgen.evaluate.margin.trial` of ``law``'s nominal loop in C at h."""
    from fxtgen.evaluate.margin import PLANT_STEP

    controllers = fresh_controllers(law, spec_file)
    horizon = min(HORIZON, law.chain.t_final)
    step = min(law.chain.sample_time, PLANT_STEP)
    return lambda lw, h: trial(lw, h, controllers, horizon, step)


def describe(choice: dict, h: float) -> str:
    """One line for `fxtgen check --gains`."""

    def show(v) -> str:
        return (
            "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
            if isinstance(v, (list, tuple))
            else f"{v:.4g}"
        )

    gains = ", ".join(f"{k}: {show(v)}" for k, v in choice["gains"].items())
    tried = "; ".join(f"x {r['scale']:g}: {r['why']}" for r in choice["tried"] if r["why"])
    if not choice["met"]:
        return (
            f"gains: no scale of {', '.join(f'{s:g}' for s in SCALES)} keeps the nominal "
            f"loop stable at {TARGET:g} x h = {TARGET * h * 1e3:.4g} ms ({tried}); the spec's "
            f"gains are kept ({gains})"
        )
    how = f" (not met by: {tried})" if tried else ""
    return (
        f"gains for h = {h * 1e3:.4g} ms (sample-time margin >= {TARGET:g} h): x "
        f"{choice['scale']:g} of the spec's: {gains}{how}"
    )
