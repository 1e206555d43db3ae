"""Limits on what a spec may ask for, so that every command ends in bounded time and memory
(issue 10; each is listed in docs/spec.md, section Limits). Exceeding one is a spec mistake,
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
