"""Limits on what a spec may ask for, so that every command ends in bounded time and memory
(each is listed in docs/spec.md, section Limits). Exceeding one is a spec mistake,
reported at its place like any other."""

from __future__ import annotations

#: Bytes of a spec file (read no further: `fxtgen check /dev/zero` stops here).
SPEC_BYTES = 1 << 20
#: Nested YAML collections (mappings, lists) in a spec.
YAML_DEPTH = 32
#: YAML nodes after alias expansion (`*a` counts the whole node it names: no alias bombs).
YAML_NODES = 10_000
#: Characters of the spec's name (it names files: .<name>.tmp-XXXXXXXX-previous, lib<name>.so).
NAME_CHARS = 64
#: Characters of one expression.
EXPR_CHARS = 20_000
#: Nodes (numbers, names, operators, calls) of one expression.
EXPR_NODES = 2_000
#: Parentheses, calls, signs and powers nested inside one another in one expression.
EXPR_NESTING = 100
#: Depth of one expression's tree (a sum of k terms is k deep).
EXPR_DEPTH = 500

# -- option ranges (beyond them a step costs unbounded time, or a number overflows) --------

#: Largest gain-like option: k, kp, kq, mu, rho_p, rho_q, eps, a, ramp, theta0, width,
#: filter omega and damping, simulation t_final.
GAIN = 1e6
#: Largest magnitude of kb, kb_floor, u0, box bounds, x(0) and RBF centre coordinates
#: (kb^2 and the products of the law stay far from overflow).
MAGNITUDE = 1e12
#: Largest q (|zeta|^q overflows soon after).
Q_MAX = 10.0
#: Largest nonsingular.eps (the patch of S_p, S_q on |zeta| < eps).
NONSINGULAR_EPS = 10.0
#: Smallest RBF width b_i (exp(-|Z - c|^2 / b^2) divides by b^2).
WIDTH_MIN = 1e-6
#: Smallest sample time.
SAMPLE_TIME_MIN = 1e-6
#: Largest number of samples of one closed loop: simulation.t_final / sample_time.
SAMPLES = 10_000_000
#: Newton iterations per implicit step and per sample, and the smallest tolerance.
NEWTON_ITER = 1_000
NEWTON_TOL_MIN = 1e-15
#: RBF grid nodes per feature, and listed centres (a grid is summed factorised, see law.py).
NODES = 50
CENTRES = 10_000

# -- costs of the evaluation tools (robustness, campaign: spec sections and command line) ----

#: RK4 steps per sample of a simulated run (campaign substeps, robustness h / plant_step).
SUBSTEPS = 1_000_000
#: RK4 steps of one simulated run: (t_final / h) x substeps, t_final / plant_step.
RUN_STEPS = 100_000_000
#: Scenarios of one campaign (campaign.samples, --samples).
CAMPAIGN_SAMPLES = 1_000_000
#: RK4 steps of a whole campaign: samples x (t_final / h) x substeps (hours of one core).
CAMPAIGN_STEPS = 10_000_000_000
#: Starts of one x0_sweep case.
SWEEP_COUNT = 1_000
#: Local Dask worker processes per CPU of this machine (--workers).
WORKERS_PER_CPU = 4
#: Smallest actuator.max, actuator.rate (a smaller one pins u where it starts) and
#: controller.fallback delta (1 - delta must stay below 1 in float).
ACTUATOR_MIN = 1e-6
FALLBACK_MIN = 1e-6


def run_cost_problem(samples: int, t_final: float, h: float, substeps: int) -> str | None:
    """Why ``samples`` runs of ``t_final`` s at sample time ``h`` with ``substeps`` RK4 steps
    per sample cost too much (or None): the limits above, in the words of docs/spec.md."""
    per_run = t_final / h
    if per_run > SAMPLES:
        return (
            f"t_final / sample_time = {per_run:.3g} samples per run, beyond the limit of "
            f"{SAMPLES:g}"
        )
    if substeps > SUBSTEPS:
        return f"substeps = {substeps:g}, beyond the limit of {SUBSTEPS:g}"
    if per_run * substeps > RUN_STEPS:
        return (
            f"(t_final / sample_time) x substeps = {per_run * substeps:.3g} RK4 steps per "
            f"run, beyond the limit of {RUN_STEPS:g}"
        )
    if samples > CAMPAIGN_SAMPLES:
        return f"samples = {samples:g}, beyond the limit of {CAMPAIGN_SAMPLES:g}"
    if samples * per_run * substeps > CAMPAIGN_STEPS:
        return (
            f"samples x (t_final / sample_time) x substeps = "
            f"{samples * per_run * substeps:.3g} RK4 steps, beyond the limit of "
            f"{CAMPAIGN_STEPS:g}"
        )
    return None
