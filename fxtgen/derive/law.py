"""The backstepping chain, derived in CasADi (docs/control-law.md).

The chain is shared by every law family (:mod:`fxtgen.laws`); a family supplies the per-step
hook (:class:`StepInput` -> :class:`StepTerms`). :func:`derive` turns a
:class:`~fxtgen.model.problem.Chain` into a :class:`Law`: a handful of SX Functions (kernels) with
one
calling convention, ``kernel(s, a)``:

- ``s`` the augmented state ``(t, X_1..X_N, theta_1..theta_N[, yd_0..yd_N][, af_2, afd_2, ..]
  [, t0, c_0..c_(K-1)])``, the last 1 + K the smooth start's (start time, the Taylor
  coefficients of x_1 - y_d at t0 along the nominal flow: c_k = (y - y_d)^(k)(t0) / k!),
- ``a`` the Newton solutions of the implicit steps (in step order),

namely ``start`` (with the smooth start: c_0..c_(K-1) of x_1 - y_d(t) at s, the offsets a
controller captures at its first step), ``blend`` (with the smooth start: the Taylor
coefficients of the blend (1 - R_T(t - t0)) P(t - t0), the first entries of the memo; all 0 from
t0 + T on, where the C skips it), ``stage_i`` (w_i and z_1..z_i, before step i's Newton solve),
``residual_i`` (f_i(x_1..x_i, a_i) and its slope in a_i) and ``output`` (control, theta',
filter', z, zeta, alpha). The same kernels are evaluated from Python (:meth:`Law.evaluate`) and
printed as C.
"""

from __future__ import annotations

import math
import operator
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import cached_property, partial
from typing import Any, TypeAlias

import casadi as ca
import numpy as np

from fxtgen import progress
from fxtgen.derive import jets as J
from fxtgen.derive.jets import Series
from fxtgen.derive.share import Stage, share
from fxtgen.derive.symbolic import to_sx
from fxtgen.laws import symbolic_terms
from fxtgen.model import scale
from fxtgen.model.expr import hoist
from fxtgen.model.problem import (
    START_BISECTIONS,
    START_FLOOR,
    START_MAX_RATE,
    START_SHARE,
    Chain,
    Step,
    fade_peak,
)
from fxtgen.model.status import STATUS_CONSTRAINT, STATUS_NEWTON, STATUS_NONFINITE, STATUS_OK

NEWTON_FAIL = 1e-8  # |G| <= NEWTON_FAIL (1 + |w|) after the last iteration
ROOT_SCAN = 401  # points of the unknown's box scanned for a root when Newton fails


# ---------------------------------------------------------------- the per-step hook
@dataclass
class StepInput:
    """What the chain hands a law family at step i (docs/control-law.md section 2)."""

    step: Step
    z: Series  # z_i = x_i - alpha_{i-1} (eq. 4)
    xs: Sequence[Series]  # x_1..x_N along the nominal flow
    yd: Series
    theta: J.Flow  # theta_i (the family sets its rhs theta_i')
    gbar: Callable[[], Series] | None  # secant slope of f_{i-1} in x_i (None at i = 1)
    prev: Any  # the family's carry from step i-1, of the family's own type (None at i = 1)


@dataclass
class StepTerms:
    """A family's answer at step i."""

    v: Series  # w_i = alpha_{i-1}' + v_i (alpha_i = v_i under compensation `none`)
    zeta: Series  # reported as zeta_i
    carry: Any  # handed to step i+1 as StepInput.prev (of the family's own type)
    #: the family's estimate of the model's error in x_i' (added to the flow x_i' = f_i along
    #: which alpha_i' is taken, `flow: compensated`); None: the nominal flow
    estimate: Series | None = None


# --------------------------------------------------------------------------- the law
@dataclass(frozen=True)
class NewtonFailure:
    """Which implicit step's Newton solve fails, and why (one line: :meth:`Law.newton_failure`)."""

    step: int
    text: str


#: a kernel of a Law: a CasADi Function, or (:meth:`ParametricLaw.evaluator`) a parametric one
#: bound to its parameter values, for numerical evaluation only
Kernel: TypeAlias = "ca.Function | _At"


def function(kernel: Kernel) -> ca.Function:
    """The CasADi Function of a kernel (what codegen prints); an evaluator's bound kernels
    have none."""
    if not isinstance(kernel, ca.Function):
        raise TypeError("a Law from ParametricLaw.evaluator is for evaluation, not codegen")
    return kernel


@dataclass
class Law:
    """The derived chain: kernels plus the layout of their inputs and outputs."""

    chain: Chain
    stages: Sequence[Kernel]  # per implicit step: (s, a, m) -> ([w_i, z_1..z_i], memo)
    residuals: Sequence[Kernel]  # per implicit step: (s, a, m) -> [f_i, df_i/da_i]
    output: Kernel  # (s, a, m) -> [control, theta'(N), filter', z, zeta, alpha]
    ns: int
    na: int
    nm: int  # memo: stage values passed on to later kernels
    memo_offsets: list[int]  # where stage j writes its memo values
    start: Kernel | None = None  # smooth start: s -> c_0..c_(K-1) of x_1 - y_d(t)
    blend: ca.Function | None = None  # smooth start: s -> the blend's coefficients, memo[:nb]
    #: smooth start with K > 1: s -> :func:`start_offsets`' head, what the C's start_offset
    #: finishes by :func:`start_rate`'s bisections in a loop (codegen only)
    start_head: ca.Function | None = None

    @property
    def nb(self) -> int:
        """Memo entries the blend kernel fills (before the stages' values)."""
        return 0 if self.blend is None else self.blend.nnz_out(0)

    @property
    def N(self) -> int:
        return self.chain.N

    @cached_property
    def kb(self) -> np.ndarray:
        """kb_1..kb_N (eq. 5)."""
        return np.array([st.kb for st in self.chain.steps])

    def state_vector(self, t: float, X, theta, yd=None, filt=None, start=None) -> np.ndarray:
        """s at a point; ``start`` = (t0, c_0..c_(K-1)) of the smooth start, by default the
        spec's start (t0 = 0, c of its initial_state: what `check` judges)."""
        parts = [[t], X, theta]
        if self.chain.reference is None:
            parts.append(yd)
        if self.chain.compensation == "filter":
            parts.append(filt)
        if self.start is not None:
            parts.append((0.0, *self.chain.transition_offset) if start is None else start)
        if self.chain.tunables:
            parts.append(self.chain.parameter_values())
        return np.concatenate([np.asarray(p, dtype=float).ravel() for p in parts])

    def split_output(self, out: np.ndarray) -> dict[str, np.ndarray | float]:
        N, nf = self.N, 2 * (self.N - 1) if self.chain.compensation == "filter" else 0
        o = np.asarray(out, dtype=float).ravel()
        return {
            "control": float(o[0]),
            "theta_dot": o[1 : 1 + N],
            "filter_dot": o[1 + N : 1 + N + nf],
            "z": o[1 + N + nf : 1 + 2 * N + nf],
            "zeta": o[1 + 2 * N + nf : 1 + 3 * N + nf],
            "alpha": o[1 + 3 * N + nf :],
        }

    def symbolic(self, s: ca.SX, a: ca.SX) -> tuple[list[ca.SX], ca.SX, ca.SX]:
        """The kernels composed symbolically: ([w_i, z_1..z_i] per implicit step, output, the
        memo the stages fill, which the residuals read too)."""
        vals: list[ca.SX] = [] if self.blend is None else [self.blend(s)]
        outs = []
        for stage in self.stages:
            used = ca.vertcat(*vals) if vals else ca.SX(0, 1)
            m = ca.vertcat(used, ca.SX.zeros(self.nm - used.numel()))
            o, v = stage(s, a, m)
            outs.append(o)
            vals.append(v)
        m = ca.vertcat(*vals) if vals else ca.SX(0, 1)
        return outs, self.output(s, a, m), m

    def solve(
        self, s: np.ndarray, warm, upto: int | None = None, fallback: bool = False
    ) -> tuple[int, np.ndarray, float, np.ndarray, np.ndarray]:
        """Newton for every implicit step in turn (section 4 of docs/control-law.md).

        Returns (status, a, max residual, z of the last stage evaluated, memo); with ``upto``,
        only the implicit steps before step ``upto`` are solved. A violated constraint stops
        at that stage, unless ``fallback`` (the kernels clip z_i/kb_i, so they stay finite):
        then every step is solved and CONSTRAINT is returned with a complete solution.
        """
        ch = self.chain
        a = np.array(warm if warm is not None else ch.newton_start, dtype=float).reshape(self.na)
        m = np.zeros(self.nm)
        if self.blend is not None:
            m[: self.nb] = numeric(self.blend)(s)[0]
        worst = 0.0
        z = np.zeros(0)
        outside = False
        for j, (stage, res) in enumerate(zip(self.stages, self.residuals, strict=True)):
            o, vals = numeric(stage)(s, a, m)
            o = np.asarray(o, dtype=float).ravel()
            vals = np.asarray(vals, dtype=float).ravel()
            m[self.memo_offsets[j] : self.memo_offsets[j] + vals.size] = vals
            if upto is not None and ch.implicit_steps[j] >= upto:
                break  # its memo holds alpha_<upto (the output kernel reads them from there)
            w, z = o[0], o[1:]
            if not np.all(np.abs(z) < self.kb[: z.size]):
                if not fallback:
                    return STATUS_CONSTRAINT, a, worst, z, m
                outside = True
            g = math.inf
            for _ in range(ch.newton_max_iter):
                fv, slope = numeric(res)(s, a, m)[0]
                g = fv - w
                if abs(g) <= ch.newton_tol * (1 + abs(w)):
                    break  # (a converged G needs no slope)
                if not (math.isfinite(g) and math.isfinite(slope)) or slope == 0:
                    return STATUS_NEWTON, a, math.inf, z, m
                lim = 10 * (1 + abs(a[j]))
                a[j] -= min(max(g / slope, -lim), lim)
            else:
                fv, _ = numeric(res)(s, a, m)[0]
                g = fv - w
            if not abs(g) <= NEWTON_FAIL * (1 + abs(w)):
                return STATUS_NEWTON, a, abs(g), z, m
            worst = max(worst, abs(g))
        return STATUS_CONSTRAINT if outside else STATUS_OK, a, worst, z, m

    def newton_failure(self, s: np.ndarray, warm=None) -> NewtonFailure | None:
        """Why Newton fails at s (None: it does not): the first implicit step i
        whose solve fails, where the iteration started and stopped, why (a zero or non-finite
        slope, or no convergence in newton.max_iter), and whether f_i = w_i has a root on the
        box of the unknown (:data:`ROOT_SCAN` points; `fxtgen check`, docs/control-law.md
        section 4)."""
        ch = self.chain
        start = np.array(warm if warm is not None else ch.newton_start, dtype=float)
        for j, i in enumerate(ch.implicit_steps):
            status, a, _, _, m = self.solve(s, start.reshape(self.na), upto=i + 1)
            if status != STATUS_NEWTON:
                if status == STATUS_OK:
                    continue
                return None  # a constraint before step i: not Newton's failure
            res = numeric(self.residuals[j])
            w = float(np.asarray(numeric(self.stages[j])(s, a, m)[0]).ravel()[0])
            unknown = ch.steps[i - 1].next
            if not math.isfinite(w):
                return NewtonFailure(
                    i,
                    f"Newton for alpha_{i} (the {unknown} with f_{i} = w_{i}) cannot start: "
                    f"w_{i} = {w:g}, the law's terms of steps 1..{i} are not finite at this "
                    f"point (not f_{i}: see check's warnings on the RBF width, nn.width)",
                )

            def G(value: float, j=j, a=a, m=m, res=res, w=w) -> tuple[float, float]:
                trial = a.copy()
                trial[j] = value
                fv, slope = res(s, trial, m)[0]
                return float(fv) - w, float(slope)

            x, why = float(start[j]), f"no convergence in {ch.newton_max_iter} iterations"
            for _ in range(ch.newton_max_iter):
                g, slope = G(x)
                if not (math.isfinite(g) and math.isfinite(slope)):
                    why = f"f_{i} or its slope is not finite at {unknown} = {x:.4g}"
                    break
                if abs(g) <= ch.newton_tol * (1 + abs(w)):
                    break
                if slope == 0:
                    why = f"the slope d f_{i}/d {unknown} is 0 at {unknown} = {x:.4g}"
                    break
                lim = 10 * (1 + abs(x))
                x -= min(max(g / slope, -lim), lim)
            box = scale.of(ch.box, unknown)
            lo, hi = box.lo, box.hi
            grid = np.linspace(lo, hi, ROOT_SCAN)
            values = np.array([G(v)[0] for v in grid])
            finite = np.isfinite(values)
            signs = np.flatnonzero((np.diff(np.sign(values)) != 0) & finite[1:] & finite[:-1])
            if signs.size:
                roots = f"a root lies in the box near {unknown} = {grid[signs[0]]:.4g}"
            elif finite.any():
                roots = (
                    f"no root in the box {unknown} in [{lo:g}, {hi:g}]: f_{i} - w_{i} runs from "
                    f"{np.min(values[finite]):.4g} to {np.max(values[finite]):.4g} there"
                )
            else:
                roots = f"f_{i} is not finite anywhere on the box {unknown} in [{lo:g}, {hi:g}]"
            return NewtonFailure(
                i,
                f"Newton for alpha_{i} (the {unknown} with f_{i} = w_{i} = {w:.4g}) fails: "
                f"started at {unknown} = {start[j]:.4g}, {why}; {roots}",
            )
        return None

    def alpha_before(
        self, t: float, X, theta, yd, filt, i: int, start=None, warm: np.ndarray | None = None
    ) -> float | None:
        """alpha_{i-1} at a point whose first i-1 errors are admissible (later X ignored).
        ``warm``: Newton's starts (default :attr:`Chain.newton_start`), overwritten with the
        solutions found, so that a path of points warm-starts like the controller does."""
        s = self.state_vector(t, X, theta, yd, filt, start)
        status, a, _, _, m = self.solve(s, warm, upto=i)
        if status != 0:
            return None
        if warm is not None:
            warm[:] = a
        with np.errstate(all="ignore"):
            alphas = self.split_output(numeric(self.output)(s, a, m)[0])["alpha"]
        alpha = np.asarray(alphas)[i - 2]
        return float(alpha) if math.isfinite(alpha) else None

    def start_at(self, t: float, X) -> np.ndarray | None:
        """The smooth start captured at (t, X): (t0, c_0..c_(K-1)), c_k the Taylor coefficients
        of x_1 - y_d at t along the nominal flow; None when the chain has none
        (docs/control-law.md section 2)."""
        if self.start is None:
            return None
        s = self.state_vector(
            t,
            X,
            np.zeros(self.N),
            None,
            np.zeros(2 * (self.N - 1)) if self.chain.compensation == "filter" else None,
            np.zeros(self.chain.start_size),
        )
        return np.concatenate([[t], numeric(self.start)(s)[0]])

    def evaluate(self, t: float, X, theta, *, yd=None, filt=None, warm=None, start=None) -> dict:
        """Control and internal derivatives at one point (Newton included).

        ``complete`` tells whether the outputs are there: always with OK; with CONSTRAINT under
        a clipping fallback (the best-effort output of section 4), when Newton converged and
        every output is finite.
        """
        s = self.state_vector(t, X, theta, yd, filt, start)
        if not np.all(np.isfinite(s)):
            return {"status": STATUS_NONFINITE, "complete": False}
        fallback = self.chain.fallback is not None
        status, a, residual, _, m = self.solve(s, warm, fallback=fallback)
        result = {"status": status, "a": a, "residual": residual, "complete": False}
        if status == STATUS_OK or (status == STATUS_CONSTRAINT and fallback):
            result.update(self.split_output(numeric(self.output)(s, a, m)[0]))
            if not np.all(np.abs(np.asarray(result["z"])) < self.kb):
                result["status"] = STATUS_CONSTRAINT
            finite = all(
                np.all(np.isfinite(np.asarray(result[k])))
                for k in ("control", "theta_dot", "filter_dot", "z", "zeta", "alpha")
            )
            result["complete"] = bool(finite) and (fallback or status == STATUS_OK)
            if not finite and result["status"] == STATUS_OK:
                result["status"] = STATUS_NONFINITE
        return result


@dataclass
class _Model:
    """An SX Function of some series and then of the tunable model parameters (`tunable:`),
    interpreted on series with the parameters held: ``model(args)`` (jets.interpret)."""

    fn: ca.Function
    held: list[Series]

    def __call__(self, args: Sequence[Series]) -> list[Series]:
        return J.interpret(self.fn, [*args, *self.held])


def model_values(chain: Chain, s: ca.SX) -> dict[str, ca.SX]:
    """The tunable parameters of the model and the reference by name: their entries of s."""
    first = s.numel() - len(chain.tunables)
    return {
        t.key: s[first + j] for j, t in enumerate(chain.tunables) if t.key in chain.model_parameters
    }


def _model(
    name: str, args: list[ca.SX], exprs, env: dict[str, ca.SX], values: dict[str, ca.SX]
) -> _Model:
    """``exprs(env + parameter symbols)`` as a :class:`_Model` of ``args`` then the tunable
    model parameters (``values``: their entries of s)."""
    syms = {k: ca.SX.sym(k) for k in values}
    out = exprs({**env, **syms})
    return _Model(
        ca.Function(name, [ca.vertcat(*args, *syms.values())], [out]),
        [J.constant(values[k]) for k in syms],
    )


def _step_function(chain: Chain, step: Step, values: dict[str, ca.SX]) -> _Model:
    """f_i and its gradient in (x_1..x_i, next) as one SX Function (for Taylor interpretation)."""
    args = [ca.SX.sym(name) for name in chain.chain_states[: step.index]] + [ca.SX.sym(step.next)]
    env: dict[str, ca.SX] = dict(zip(chain.chain_states[: step.index], args, strict=False))
    env[step.next] = args[-1]
    v = ca.vertcat(*args)

    def exprs(names: dict[str, ca.SX]) -> ca.SX:
        f = to_sx(step.f, names)
        return ca.densify(ca.vertcat(f, ca.jacobian(f, v).T))

    return _model(f"f{step.index}", args, exprs, env, values)


def derive(chain: Chain) -> Law:
    """Derive every kernel of the chain (docs/control-law.md sections 2-3)."""
    return derive_parametric(chain).bind(chain)


#: the numbers of each step a derivation keeps symbolic (:class:`ParametricLaw`): kb_i, of
#: which `kb: auto` tries N, and the gains `gains: auto` raises once the law is derived (the
#: coupling rates along its reference path: fxtgen.analysis.gains)
TRACED = ("kb", "k", "eps", "rho_p", "rho_q")
#: the traced patch width of an unpatched last step (never read: its switch is 0)
UNPATCHED_WIDTH = 1.0


@dataclass(frozen=True)
class PatchSwitch:
    """The last step's patch of S_p, S_q of zeta_N as numbers of the derivation (its
    ``patch_eps`` while derived): ``on`` 1, patched at ``width``; 0, not patched. `gains: auto`
    decides it on the derived law's reference path (fxtgen.analysis.gains.last_patch), so it is
    traced like kb_i: both choices are the same derivation."""

    on: Any
    width: Any


def zeta_patch_width(chain: Chain, step: Step) -> float | None:
    """The width inside which S_p, S_q of zeta_i are patched (docs/control-law.md section 4):
    the step's own ``patch_eps`` (noise bands, `gains: auto`'s last step), else the chain's
    eps at a patched step; None: unpatched."""
    if step.patch_eps is not None:
        return step.patch_eps
    return chain.nonsingular_eps if step.patched else None


def traced_numbers(chain: Chain) -> list[float]:
    """The :data:`TRACED` numbers of ``chain``'s steps (every kb_i, then every k_i, ...), then
    the last step's :class:`PatchSwitch` (on, width)."""
    width = zeta_patch_width(chain, chain.steps[-1])
    switch = [0.0, UNPATCHED_WIDTH] if width is None else [1.0, float(width)]
    return [float(getattr(st, name)) for name in TRACED for st in chain.steps] + switch


def untraced(chain: Chain) -> Chain:
    """``chain`` as a derivation reads it: the :data:`TRACED` numbers (and what only the
    evaluation reads: the smooth start of x(0), the theta caps, the notes of `gains: auto` and
    its budget's headroom) left out, so that two chains alike here have the same parametric
    law."""
    blank: dict[str, Any] = dict.fromkeys(TRACED, 0.0) | {"theta_cap": None}
    steps = [replace(st, **blank) for st in chain.steps]
    steps[-1] = replace(steps[-1], patch_eps=None)  # the last step's PatchSwitch
    return replace(
        chain,
        steps=tuple(steps),
        transition_offset=(),
        gains_auto=(),
        budget=None if chain.budget is None else replace(chain.budget, headroom=1.0),
    )


def derive_parametric(chain: Chain) -> ParametricLaw:
    """The kernels of ``chain`` with the :data:`TRACED` numbers (kb_i, k_i, eps_i, rho_i) and
    the last step's :class:`PatchSwitch` left as parameters (the steps' values are not read):
    one derivation for every choice of them (``kb: auto`` tries N, ``gains: auto`` raises k_i
    and may patch step N: fxtgen.analysis)."""
    N = chain.N
    t = ca.SX.sym("t")
    X = ca.SX.sym("X", N)
    theta = ca.SX.sym("theta", N)
    parts = [t, X, theta]
    yd_in = ca.SX.sym("yd", N + 1) if chain.reference is None else None
    filt = ca.SX.sym("filt", 2 * (N - 1)) if chain.compensation == "filter" else None
    start = ca.SX.sym("start", chain.start_size) if chain.transition > 0.0 else None
    P = ca.SX.sym("P", len(chain.tunables)) if chain.tunables else None
    parts += [p for p in (yd_in, filt, start, P) if p is not None]
    s = ca.vertcat(*parts)
    a = ca.SX.sym("a", len(chain.implicit_steps))
    table = Parameters()
    # the TRACED numbers, in traced_numbers' order: a Parameter stands for each (it converts to
    # its SX symbol)
    entries = [table.entry(j) for j in range(len(TRACED) * N + 2)]
    steps = []
    for j, st in enumerate(chain.steps):
        numbers: dict[str, Any] = {name: entries[r * N + j] for r, name in enumerate(TRACED)}
        steps.append(replace(st, **numbers))
    switch: dict[str, Any] = {"patch_eps": PatchSwitch(entries[-2], entries[-1])}
    steps[-1] = replace(steps[-1], **switch)
    # run-time parameters (`tunable:`): the kernels read P, the end of s
    for j, par in enumerate(chain.tunables):
        if par.step:
            assert P is not None  # chain.tunables is not empty
            change: dict[str, Any] = {par.key: P[j]}
            steps[par.step - 1] = replace(steps[par.step - 1], **change)
    traced = replace(chain, steps=tuple(steps))

    tape = J.Tape()
    with tape, progress.stage(f"derive {chain.name}"):
        law = _derive(traced, tape, t, X, theta, yd_in, filt, start, s, a, table)
    return replace(law, derived_for=untraced(chain))


def cut_series(
    make: Callable[[], Series], name: str
) -> tuple[Series, Callable[[], tuple[ca.SX, ca.SX]]]:
    """The series ``make()`` as kernel inputs: a series whose coefficient k is the symbol
    ``name_k``, made when first asked for; the returned callable gives (the symbols made, the
    coefficients of ``make()`` they stand for), for a kernel of its own that the C may skip
    where it knows the values (the smooth start's blend: 0 from t0 + T on). Call it after the
    last cut of the tape: ``make()`` is built then, so no cut replaces its values."""
    syms: list[ca.SX] = []

    def coefficient(k: int) -> ca.SX:
        syms.append(ca.SX.sym(f"{name}_{k}"))
        return syms[-1]

    def kernel() -> tuple[ca.SX, ca.SX]:
        series = make()
        return (
            ca.vertcat(*syms) if syms else ca.SX(0, 1),
            ca.vertcat(*[series[k] for k in range(len(syms))]) if syms else ca.SX(0, 1),
        )

    return J.Series(coefficient), kernel


class Parameters:
    """Numbers a derivation keeps symbolic (:func:`traced_numbers`): entry j stands for number j.
    Arithmetic of entries with plain numbers is recorded, not done, so that each constant a law
    family computes from them (1/kb_i, kb_i^2, -k_i, 1/eps_i, ..) becomes one SX symbol whose
    value is later computed by the same float operations as with the plain numbers; the bound
    kernels are then the numeric derivation's."""

    def __init__(self) -> None:
        self.symbols: list[ca.SX] = []
        self._rules: list[Callable[[list[float]], float]] = []

    def entry(self, j: int) -> Parameter:
        return Parameter(self, lambda v: v[j])

    def vector(self) -> ca.SX:
        return ca.vertcat(*self.symbols) if self.symbols else ca.SX(0, 1)

    def values(self, numbers: list[float]) -> np.ndarray:
        return np.array([rule(numbers) for rule in self._rules], dtype=float)

    def symbol(self, rule: Callable[[list[float]], float]) -> ca.SX:
        self.symbols.append(ca.SX.sym(f"p_{len(self.symbols)}"))
        self._rules.append(rule)
        return self.symbols[-1]


class Parameter:
    """A recorded number of :class:`Parameters`: with numbers it stays recorded, with SX (or a
    Series, through CasADi's ``__SX__`` conversion) it becomes its symbol."""

    def __init__(self, table: Parameters, rule: Callable[[list[float]], float]):
        self._table, self._rule = table, rule
        self._sym: ca.SX | None = None

    def __SX__(self) -> ca.SX:  # noqa: N802 (CasADi's conversion hook)
        if self._sym is None:
            self._sym = self._table.symbol(self._rule)
        return self._sym

    def _apply(self, other, op, flip: bool = False):
        if isinstance(other, Parameter):
            r1, r2 = (other._rule, self._rule) if flip else (self._rule, other._rule)
            return Parameter(self._table, lambda v: op(r1(v), r2(v)))
        if isinstance(other, (int, float)):
            rule = self._rule
            return Parameter(
                self._table,
                (lambda v: op(other, rule(v))) if flip else (lambda v: op(rule(v), other)),
            )
        if isinstance(other, ca.SX):
            return op(other, self.__SX__()) if flip else op(self.__SX__(), other)
        return NotImplemented

    def __add__(self, o):
        return self._apply(o, operator.add)

    def __radd__(self, o):
        return self._apply(o, operator.add, True)

    def __sub__(self, o):
        return self._apply(o, operator.sub)

    def __rsub__(self, o):
        return self._apply(o, operator.sub, True)

    def __mul__(self, o):
        return self._apply(o, operator.mul)

    def __rmul__(self, o):
        return self._apply(o, operator.mul, True)

    def __truediv__(self, o):
        return self._apply(o, operator.truediv)

    def __rtruediv__(self, o):
        return self._apply(o, operator.truediv, True)

    def __pow__(self, o):
        return self._apply(o, operator.pow)

    def __neg__(self):
        return self._apply(-1.0, operator.mul)


@dataclass
class ParametricLaw:
    """The derived chain with kb as parameters: SX expressions over (s, a, memo, parameters)."""

    s: ca.SX
    a: ca.SX
    params: Parameters
    memo: list[ca.SX]  # per implicit step: the memo symbols its stage defines
    values: list[ca.SX]  # ... and their values
    stage_out: list[ca.SX]  # per implicit step: [w_i, z_1..z_i]
    residuals: list[ca.SX]  # per implicit step: [f_i, df_i/da_i]
    out: ca.SX  # the output kernel's vector
    start: ca.SX | None  # smooth start: c_0..c_(K-1), r_1..r_(K-1) at s (r reads kb_1)
    blend: tuple[ca.SX, ca.SX] | None = None  # smooth start: (memo symbols, their values in s)
    start_head: ca.SX | None = None  # smooth start with K > 1: start_offsets' head at s
    derived_for: Chain | None = None  # the chain derived, :func:`untraced`

    def serves(self, chain: Chain) -> bool:
        """True when ``chain`` differs from the chain derived only in the traced numbers (its
        kernels are these, bound at its numbers)."""
        return self.derived_for == untraced(chain)

    def _parameter_values(self, chain: Chain) -> np.ndarray:
        return self.params.values(traced_numbers(chain))

    @property
    def _head(self) -> ca.SX:
        """The memo's first entries: the blend's symbols (empty without the smooth start)."""
        return ca.SX(0, 1) if self.blend is None else self.blend[0]

    def bind(self, chain: Chain) -> Law:
        """The kernels at the kb of ``chain``'s steps: parameters substituted, constants folded
        (a memo value that becomes a constant is folded into the kernels that read it)."""
        known = [self.params.vector()]
        folded = [ca.SX(ca.DM(self._parameter_values(chain)))]
        outs, memo, values = [], [], []
        head = self._head
        for syms, vals, o in zip(self.memo, self.values, self.stage_out, strict=True):
            o, vals = ca.substitute([o, vals], known, folded)
            const = [k for k, v in enumerate(ca.vertsplit(vals)) if v.is_constant()]
            if const:
                known.append(_pick(syms, const))
                folded.append(_pick(vals, const))
            dropped = set(const)
            keep = [k for k in range(vals.numel()) if k not in dropped]
            outs.append(o)
            memo.append(_pick(syms, keep))
            values.append(_pick(vals, keep))
        out = ca.substitute([self.out], known, folded)[0]
        shared, res, out = share(
            self.s,
            self.a,
            head,
            [Stage(o, y, v) for o, y, v in zip(outs, memo, values, strict=True)],
            list(self.residuals),
            out,
        )
        outs, memo, values = (
            [st.out for st in shared],
            [st.syms for st in shared],
            [st.vals for st in shared],
        )
        m = ca.vertcat(head, *memo)
        offsets = np.cumsum([head.numel()] + [v.numel() for v in values]).tolist()
        opts = {"cse": False}  # share's kernels are built one SX per node of a CSE'd graph
        args = [self.s, self.a, m]
        stages = [
            ca.Function(f"stage{i}", args, [o, v], opts)
            for i, o, v in zip(chain.implicit_steps, outs, values, strict=True)
        ]
        residuals = [
            ca.Function(f"residual{i}", args, [r], opts)
            for i, r in zip(chain.implicit_steps, res, strict=True)
        ]
        output = ca.Function("output", args, [out], opts)
        start, start_head = (
            None
            if e is None
            else ca.Function(
                name, [self.s], [ca.substitute([e], known[:1], folded[:1])[0]], {"cse": True}
            )
            for name, e in (("start", self.start), ("start_head", self.start_head))
        )
        return Law(
            chain,
            stages,
            residuals,
            output,
            self.s.numel(),
            self.a.numel(),
            m.numel(),
            offsets[:-1],
            start,
            self._blend_kernel,
            start_head,
        )

    @cached_property
    def _blend_kernel(self) -> ca.Function | None:
        if self.blend is None:
            return None
        return ca.Function("blend", [self.s], [self.blend[1]], {"cse": True})

    def evaluator(self, chain: Chain) -> Law:
        """A Law for numerical evaluation only, at the kb of ``chain``: the parametric kernels
        called with the parameter values as one more input (nothing is built per kb)."""
        p = self._parameter_values(chain)
        fns = self._functions
        nb = self._head.numel()
        nm = nb + sum(m.numel() for m in self.memo)
        offsets = np.cumsum([nb] + [m.numel() for m in self.memo]).tolist()
        start = None if self.start is None else _At(fns["start"], p)
        return Law(
            chain,
            [_At(f, p) for f in fns["stages"]],
            [_At(f, p) for f in fns["residuals"]],
            _At(fns["output"], p),
            self.s.numel(),
            self.a.numel(),
            nm,
            offsets[:-1],
            start,
            self._blend_kernel,
        )

    @cached_property
    def _functions(self) -> dict:
        m = ca.vertcat(self._head, *self.memo)
        args = [self.s, self.a, m, self.params.vector()]
        return {
            "stages": [
                ca.Function("stage", args, [o, v])
                for o, v in zip(self.stage_out, self.values, strict=True)
            ],
            "residuals": [ca.Function("residual", args, [r]) for r in self.residuals],
            "output": ca.Function("output", args, [self.out]),
            **(
                {}
                if self.start is None
                else {"start": ca.Function("start", [self.s, self.params.vector()], [self.start])}
            ),
        }


class _At:
    """A parametric kernel at fixed parameter values, called like a Law kernel: f(s, a, m)
    (the start kernel: f(s))."""

    def __init__(self, f: ca.Function, p: np.ndarray):
        self.f, self.p = f, p

    def __call__(self, *args):
        return numeric(self.f)(*args, self.p)


class _Buffers:
    """A kernel evaluated on float arrays through CasADi's zero-copy buffers: converting an
    array to a DM costs ~0.1 us per entry, 0.4 ms per call of a kernel reading the 3580-entry
    memo of the N = 8 chain, against ~10 us for the evaluation itself."""

    def __init__(self, f: ca.Function):
        self.sizes = [f.nnz_in(k) for k in range(f.n_in())]
        self.buffer, self.run = f.buffer()
        self.out = [np.zeros(f.nnz_out(k)) for k in range(f.n_out())]
        for k, o in enumerate(self.out):
            self.buffer.set_res(k, memoryview(o))  # type: ignore[call-arg, arg-type]  # see below

    def __call__(self, *args) -> tuple[np.ndarray, ...]:
        arrays = [np.ascontiguousarray(x, dtype=float).ravel() for x in args]
        if [x.size for x in arrays] != self.sizes:
            raise ValueError(f"kernel inputs of sizes {[x.size for x in arrays]}, not {self.sizes}")
        for k, x in enumerate(arrays):
            # the stub's size argument is the buffer typemap's own (a size given is refused)
            self.buffer.set_arg(k, memoryview(x))  # type: ignore[call-arg, arg-type]
        self.run()
        return tuple(o.copy() for o in self.out)


def numeric(f: Callable) -> Callable[..., tuple[np.ndarray, ...]]:
    """``f(*arrays)`` -> its outputs as flat float arrays (one tuple entry per output): a dense
    SX kernel through :class:`_Buffers` (one set per kernel and thread), anything else (a
    wrapped kernel) called as it is. A kernel's buffers are looked up first: the sparsity test
    costs more than an evaluation of a small kernel (a reference path calls them ~10^4 times)."""
    kernel = getattr(getattr(f, "__dict__", {}).get("_fxtgen_buffers"), "kernel", None)
    if kernel is not None:
        return kernel
    if not (
        isinstance(f, ca.Function) and all(f.sparsity_in(k).is_dense() for k in range(f.n_in()))
    ):
        return lambda *args: tuple(np.asarray(o, dtype=float).ravel() for o in _outputs(f(*args)))
    local = f.__dict__.get("_fxtgen_buffers")
    if local is None:
        local = f.__dict__.setdefault("_fxtgen_buffers", threading.local())
    if not hasattr(local, "kernel"):
        local.kernel = _Buffers(f)
    return local.kernel


def _outputs(result) -> tuple:
    return tuple(result) if isinstance(result, (tuple, list)) else (result,)


def _pick(v: ca.SX, rows: list[int]) -> ca.SX:
    """The ``rows`` of column ``v`` (split once: an SX index is a SWIG call of ~10 us)."""
    if not rows:
        return ca.SX(0, 1)
    elems = ca.vertsplit(v)
    return ca.vertcat(*[elems[k] for k in rows])


def _nominal_flow(chain: Chain, X: ca.SX, fns: list[_Model]) -> list[J.Flow]:
    """x_1..x_N along x_j' = f_j(x_1..x_{j+1}) (j < N; x_N' is never needed): section 3."""
    xs = [J.Flow(X[j], chain.chain_states[j]) for j in range(chain.N)]
    for j in range(chain.N - 1):
        xs[j].rhs = fns[j](xs[: j + 2])[0]
    return xs


def _derive(
    chain: Chain, tape: J.Tape, t, X, theta, yd_in, filt, start, s, a, params: Parameters
) -> ParametricLaw:
    """The chain of docs/control-law.md sections 2-3 in one pass over the steps: the reference
    and smooth start, then per step z_i, the family's v_i, alpha_i (closed form or a Newton
    stage cut from the tape) and alpha_i', then the output and the memo. One function on
    purpose: every step reads the series the earlier steps left on the same tape, and the
    kernels are cut from that tape in step order (the memo layout follows it)."""
    N = chain.N
    implicit = chain.implicit_steps
    ts = J.time(t)
    thetas = [J.Flow(theta[j], f"theta{j + 1}") for j in range(N)]
    tuned = model_values(chain, s)
    fns = [_step_function(chain, st, tuned) for st in chain.steps]
    xs = _nominal_flow(chain, X, fns)  # flow: compensated adds the estimates below
    start_kernel = start_head = blend = None
    if chain.reference is not None:
        reference = chain.reference
        yd = _model("yd", [t], lambda env: ca.densify(to_sx(reference, env)), {"t": t}, tuned)(
            [ts]
        )[0]
        if start is not None:  # the start matches x_1's derivatives along the nominal flow
            x1 = (xs if chain.flow == "nominal" else _nominal_flow(chain, X, fns))[0]
            start_head = start_offsets(
                [x1[k] - yd[k] for k in range(chain.start_order)],
                chain.steps[0].kb,
                chain.transition,
            )
            start_kernel = start_rate(start_head, chain.start_order, chain.transition)
            offset, blend = cut_series(lambda: smooth_start(ts, start, chain.transition), "blend")
            yd = yd + offset
    else:
        flows = [J.Flow(yd_in[k], f"yd{k}") for k in range(N + 1)]
        for k in range(N):
            flows[k].rhs = flows[k + 1]
        yd = flows[0]
    terms = symbolic_terms(chain.law)(chain, ts)

    alphas: list[Series] = []
    stage_out: dict[int, ca.SX] = {}
    segments: list[tuple[ca.SX, ca.SX]] = []
    ws: dict[int, Series] = {}
    zs: list[Series] = []
    zetas: list[Series] = []
    carry = None
    for step in chain.steps:
        i = step.index
        alpha_prev = yd if i == 1 else alphas[-1]
        z = xs[i - 1] - alpha_prev
        gbar = (
            None
            if i == 1
            else partial(
                _secant_slope, chain, fns[i - 2], xs[: i - 1], alpha_prev, z, chain.steps[i - 2]
            )
        )
        zc = clip_error(z, step.kb, chain.fallback)  # = z inside the fallback margin
        out_i = terms.step(StepInput(step, zc, xs, yd, thetas[i - 1], gbar, carry))
        zeta, carry = out_i.zeta, out_i.carry
        if out_i.estimate is not None and i < N:  # flow: compensated (section 3)
            xs[i - 1].rhs = xs[i - 1].rhs + out_i.estimate
        if chain.compensation == "none":
            alpha = out_i.v
        else:
            if chain.compensation == "model":
                lead = J.derivative(alpha_prev)
            elif i == 1:
                lead = J.constant(J.derivative(yd)[0])
            else:
                lead = J.constant(filt[2 * (i - 2) + 1])
            w = lead + out_i.v
            ws[i] = w
            if step.affine:
                vals = fns[i - 1](xs[:i] + [J.constant(0.0)])
                alpha = (w - vals[0]) / vals[-1]
            else:
                # cut the graph: the stage kernel ends here, Newton solves step i in between
                stage_out[i] = ca.vertcat(w[0], *[zz[0] for zz in zs], z[0])
                segments.append(tape.freeze(f"m{i}"))
                alpha = J.Flow(a[implicit.index(i)], f"alpha{i}")
                if chain.compensation == "model":
                    vals = fns[i - 1](xs[:i] + [alpha])
                    along = J.derivative(w)
                    for j in range(i):
                        along = along - vals[1 + j] * J.derivative(xs[j])
                    alpha.rhs = along / vals[-1]
        alphas.append(alpha)
        zs.append(z)
        zetas.append(zeta)

    filter_dot = []
    if filt is not None:
        om, dm = chain.filter_omega, chain.filter_damping
        for i in range(2, N + 1):
            af, afd = filt[2 * (i - 2)], filt[2 * (i - 2) + 1]
            filter_dot += [afd, om**2 * (alphas[i - 2][0] - af) - 2 * dm * om * afd]

    out = ca.vertcat(
        alphas[-1][0],
        *[th.slope()[0] for th in thetas],
        *filter_dot,
        *[zz[0] for zz in zs],
        *[ze[0] for ze in zetas],
        *[al[0] for al in alphas],
    )
    used = _used_memo([*stage_out.values(), out], segments)
    ends = np.cumsum([0] + [seg[0].numel() for seg in segments])
    kept = [np.flatnonzero(used[a:b]).tolist() for a, b in zip(ends[:-1], ends[1:], strict=True)]
    residuals, memo, values = [], [], []
    for j, i in enumerate(implicit):
        st = chain.steps[i - 1]
        env = dict(zip(chain.chain_states[:i], [X[q] for q in range(i)], strict=False))
        env.update(tuned)
        env[st.next] = a[j]
        # the parts of f_i free of a_i: computed once by the stage, read by every Newton step
        body, free = hoist(st.f, st.next)
        held = [ca.SX.sym(f"h{i}_{k}") for k in range(len(free))]
        f = to_sx(body, {**env, **{f"#{k}": h for k, h in enumerate(held)}})
        residuals.append(ca.vertcat(f, ca.jacobian(f, a[j])))
        memo.append(ca.vertcat(_pick(segments[j][0], kept[j]), *held))
        values.append(ca.vertcat(_pick(segments[j][1], kept[j]), *[to_sx(e, env) for e in free]))
    return ParametricLaw(
        s,
        a,
        params,
        memo,
        values,
        [stage_out[i] for i in implicit],
        residuals,
        out,
        start_kernel,
        None if blend is None else blend(),
        start_head=None if chain.start_order == 1 else start_head,
    )


def _used_memo(outputs: list[ca.SX], segments: list[tuple[ca.SX, ca.SX]]) -> np.ndarray:
    """Which memo symbols (all segments in order) the kernels need, transitively through other
    memo values: a mask. A segment's values read only the symbols of earlier segments (they
    were built before its own symbols existed), so one pass from the last segment back, each
    needed value's symbols found once (``ca.symvar``), closes the set (the Jacobian sparsity of
    all values against all symbols took 2 s of CPU at N = 12)."""
    ends = np.cumsum([0] + [seg[0].numel() for seg in segments])
    used = np.zeros(ends[-1], dtype=bool)
    if ends[-1] == 0:
        return used
    index = {
        seg[0][k].name(): ends[j] + k
        for j, seg in enumerate(segments)
        for k in range(seg[0].numel())
    }

    def mark(expr: ca.SX) -> None:
        for sym in ca.symvar(expr):
            c = index.get(sym.name())
            if c is not None:
                used[c] = True

    mark(ca.vertcat(*outputs))
    for j in reversed(range(len(segments))):
        need = np.flatnonzero(used[ends[j] : ends[j + 1]])
        if need.size:
            mark(ca.vertcat(*[segments[j][1][int(k)] for k in need]))
    return used


def start_offsets(c: list[J.Coef], kb: float, duration: float) -> ca.SX:
    """The head of what the first step captures besides t0 (docs/control-law.md section 2):
    c_0..c_(K-1) and, for K > 1, what the rate r = 1 / T_d of the terms k >= 1 takes
    (:func:`start_rate`): T_d the largest in [T / START_MAX_RATE, T] with
    sum_k m_k |c_k| T_d^k <= A, m_k = fade_peak(k), A = START_SHARE (kb_1 - |c_0|) (at least
    START_FLOOR kb_1), by START_BISECTIONS bisections of log T_d. The head holds after c the
    weights m_k |c_k| (k = K-1..1), A, (lo, hi) after the first bisection and whether T itself
    fits (1 or 0): the first bisection's log T_d is a constant, folded into its test here."""
    K = len(c)
    if K == 1:
        return ca.vertcat(*c)
    room = ca.fmax(kb - ca.fabs(c[0]), START_FLOOR * kb) * START_SHARE
    weights = [fade_peak(k) * ca.fabs(c[k]) for k in range(K - 1, 0, -1)]
    lo, hi = _bisect(weights, room, math.log(duration / START_MAX_RATE), math.log(duration))
    fits = _excess(weights, room, duration) <= 0.0
    return ca.vertcat(*c, *weights, room, lo, hi, fits)


def start_rate(head: ca.SX, K: int, duration: float) -> ca.SX:
    """c_0..c_(K-1) and, for K > 1, r = 1 / T_d from :func:`start_offsets`' ``head``: the
    other START_BISECTIONS - 1 bisections (the generated C's start_offset does the same
    operations in a loop)."""
    if K == 1:
        return head
    part = ca.vertsplit(head)
    weights, room = part[K : 2 * K - 1], part[2 * K - 1]
    lo, hi = part[2 * K], part[2 * K + 1]
    for _ in range(START_BISECTIONS - 1):
        lo, hi = _bisect(weights, room, lo, hi)
    span = ca.if_else(part[2 * K + 2], duration, ca.exp(lo))
    return ca.vertcat(*part[:K], 1.0 / span)


def _excess(weights: list, room, span):
    """sum_k m_k |c_k| span^k - A (``weights`` m_k |c_k| for k = K-1..1), increasing in span."""
    total = weights[0]
    for w in weights[1:]:
        total = total * span + w
    return total * span - room


def _bisect(weights: list, room, lo, hi) -> tuple:
    """One bisection of log T_d in [lo, hi]: the half whose lower end still fits."""
    mid = 0.5 * (lo + hi)
    fits = _excess(weights, room, ca.exp(mid)) <= 0.0
    return ca.if_else(fits, mid, lo), ca.if_else(fits, hi, mid)


def smooth_start(ts: Series, start: ca.SX, duration: float) -> Series:
    """The smooth start's offset y_r - y_d = (1 - R((t - t0) / T)) c_0 + (1 - R(r (t - t0)))
    sum_k>=1 c_k (t - t0)^k, start = (t0, c_0..c_(K-1)[, r]) (docs/control-law.md section 2):
    every derivative of R vanishes at 0, so y_r matches x_1 and its first K - 1 derivatives at
    t0; y_r = y_d from t0 + T on (r >= 1 / T)."""

    tau = ts - J.constant(start[0])
    offset = (1.0 - J.ramp(tau, duration)) * start[1]
    K = start.numel() - 2
    if K <= 0:
        return offset
    poly: Series = J.constant(start[K])
    for k in range(K - 1, 1, -1):  # start[k] = c_(k-1)
        poly = poly * tau + start[k]
    return offset + (1.0 - J.rise(tau * start[K + 1])) * (poly * tau)


def clip_error(z: Series, kb: float, delta: float | None) -> Series:
    """z_i with |z_i| clipped to (1 - delta) kb_i (the fallback of section 4); z_i when delta
    is None. Inside |z_i| < (1 - delta) kb_i it is z_i itself, so the law is unchanged there;
    beyond, the constant (1 - delta) kb_i sign(z_i), so every family's terms stay finite."""
    if delta is None:
        return z
    edge = (1.0 - delta) * kb
    inside = J.step_const(lambda v: ca.fabs(v) < edge, z)
    return J.select(inside, z, J.step_const(lambda v: edge * ca.sign(v), z))


def _secant_slope(
    chain: Chain,
    fn: _Model,
    xs_prev: Sequence[Series],
    alpha_prev: Series,
    z: Series,
    prev: Step,
) -> Series:
    """gbar_{i-1}: mean of d f_{i-1}/d x_i between alpha_{i-1} and x_i (Gauss-Legendre)."""
    if prev.affine:
        return fn([*xs_prev, alpha_prev])[-1]
    nodes, weights = np.polynomial.legendre.leggauss(chain.quad_nodes)
    total: Series = J.constant(0.0)
    for node, weight in zip(nodes, weights, strict=True):
        sq = 0.5 * (node + 1.0)
        total = total + (0.5 * weight) * fn([*xs_prev, alpha_prev + sq * z])[-1]
    return total
