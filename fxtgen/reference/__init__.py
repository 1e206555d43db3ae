"""Independent numpy reference of the control law (docs/control-law.md).

This module is what the CasADi derivation (``fxtgen.derive.law``) and the generated C are judged
against, so it is written to be read against docs/control-law.md line by line and shares no
code with the CasADi side: it imports only numpy and the plain-data modules
:mod:`fxtgen.model.problem` and :mod:`fxtgen.model.expr`.

How the time derivatives are obtained (docs section 3). Every time-dependent quantity q is a
truncated Taylor series in tau around the current sample t0,

    q(t0 + tau) = sum_k c_k tau^k,   c_k = q^(k)(t0) / k!     (class :class:`Series`),

with its own arithmetic (no finite differences, no CasADi). The series are built by the
Taylor method, order by order:

1. the chain states: x_j' = f_j(x_1..x_{j+1}) (j < N), so coefficient k+1 of x_j is
   coefficient k of f_j / (k+1), which needs x_1..x_{j+1} only up to order k. x_j gets
   N - j + 1 coefficients (x_N only its value: x_N' is never needed);
2. step by step, i = 1..N: z_i from x_i and alpha_{i-1}; the law family's step terms
   (:mod:`fxtgen.laws.fxt.reference`: zeta_i, m_i, ||Psi_i||, theta_i from its own adaptive law
   theta_i' = mu_i R(t) (phi_i - ...), order by order since the right-hand side contains
   S_p(theta_i); :mod:`fxtgen.laws.blf.reference`: the barrier terms); then alpha_i from
   w_i = alpha_{i-1}' + v_i, with alpha_{i-1}' the shifted series
   of alpha_{i-1}. An implicit alpha_i (Newton) gets its value from Newton and its
   coefficients from the implicit function theorem, order by order (see
   :meth:`Reference._implicit_series`).

Binary operations truncate to the shorter operand, so every series carries exactly the
coefficients that are correct: alpha_i comes out with N - i + 1 of them (alpha_i and its
derivatives 0..N-i), as the law needs.

Derivatives of the user's f_i in their last argument (the g_i of the affine closed form, the
Newton slope, the secant gbar of the exact coupling) come from a small symbolic
differentiator on the :mod:`fxtgen.model.expr` trees (:func:`diff`), evaluated like any expression.

Cost. Each expression tree is compiled once per chain (:func:`compile_expr`) into Python
closures, over Series for the Taylor coefficients and over plain numbers for Newton, with
subtrees free of variables folded to numbers. A Series holds its coefficients as a plain
list (floats, or arrays over a batch); the exact-coupling quadrature and the RBF sum run as
batches. All of this reorganises the arithmetic without changing it: each value is produced
by the same floating-point operations, in the same order, as a plain walk of the tree over
numpy arrays would produce it (tests/derive/test_reference.py checks this bit for bit).
:meth:`Reference.evaluate_batch` runs the same code on arrays over many samples at once (the
choices made on values, per row: :func:`fxtgen.numeric.series.branch`), giving bit for bit
what one sample at a time gives, at ~1/20 of the cost per sample (`fxtgen verify`'s points).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from fxtgen.laws import reference_terms
from fxtgen.laws.fxt.gains import capped_rate, capped_update
from fxtgen.model import actuator
from fxtgen.model.problem import (
    START_BISECTIONS,
    START_FLOOR,
    START_MAX_RATE,
    START_SHARE,
    Chain,
    fade_peak,
)
from fxtgen.model.status import STATUS_CONSTRAINT, STATUS_NEWTON, STATUS_NONFINITE, STATUS_OK
from fxtgen.numeric.expressions import VALUES, as_series, compile_expr, diff
from fxtgen.numeric.series import Series, branch, numpy_div, plain
from fxtgen.reference.step import StepInput

# ---------------------------------------------------------------------------------------------
# The reference
# ---------------------------------------------------------------------------------------------


def clipped_error(z: Series, kb: float, delta: float | None) -> Series:
    """z_i, or the constant (1 - delta) kb_i sign(z_i) where |z_i| >= (1 - delta) kb_i (the
    fallback of docs/control-law.md section 4: the law stays finite). delta None: z_i."""
    if delta is None:
        return z
    edge = (1.0 - delta) * kb
    z0 = z.co[0]
    return branch(abs(z0) < edge, lambda: z, lambda: Series.constant(np.copysign(edge, z0), len(z)))


@dataclass
class Evaluation:
    """The law at one sample. ``alpha_derivs[i-1]`` holds alpha_i, alpha_i', ..., i.e. actual
    time derivatives (NOT normalised Taylor coefficients) along the nominal closed loop:
    N - i + 1 entries under compensation `model`, only the value otherwise."""

    status: int
    complete: bool  # the outputs hold: OK, or CONSTRAINT with a fallback output
    control: float  # alpha_N: u (modes affine/invert) or v (extend)
    alpha: np.ndarray  # (N,) alpha_1..alpha_N
    z: np.ndarray  # (N,)
    zeta: np.ndarray  # (N,)
    theta_dot: np.ndarray  # (N,)
    filter_dot: np.ndarray  # (2(N-1),) ordered af_2', afd_2', af_3', ... or empty
    a: np.ndarray  # Newton solutions, one per implicit step
    residual: float  # max |G| over the Newton solves (0 if none)
    alpha_derivs: list[np.ndarray]
    # extras (not part of the contract of the C side):
    r: np.ndarray = field(default_factory=lambda: np.zeros(0))  # robust terms r_i
    c: np.ndarray = field(default_factory=lambda: np.zeros(0))  # coupling terms c_i
    nu: np.ndarray = field(default_factory=lambda: np.zeros(0))  # nu_i
    w: np.ndarray = field(default_factory=lambda: np.zeros(0))  # w_i (NaN for `none`)
    newton_iters: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))


@dataclass
class _Pass:
    """One pass of steps 1..N (:meth:`Reference._steps`): per step, in step order."""

    status: int
    alphas: list[Series] = field(default_factory=list)
    z: list[float] = field(default_factory=list)
    zeta: list[float] = field(default_factory=list)
    theta_dot: list[float] = field(default_factory=list)
    r: list[float] = field(default_factory=list)
    c: list[float] = field(default_factory=list)
    nu: list[float] = field(default_factory=list)
    w: list[float] = field(default_factory=list)  # NaN for `none`
    a: list[float] = field(default_factory=list)  # Newton solutions, one per implicit step
    residuals: list[float] = field(default_factory=list)
    iters: list[int] = field(default_factory=list)
    newton_ok: bool = True
    #: the steps' estimates of the model's error (`flow: compensated`), None where there is none
    estimates: list[Series | None] = field(default_factory=list)


def _row(p: _Pass, b: int) -> _Pass:
    """Sample b of a pass over a batch (the samples the last axis of every value)."""

    def at(x):
        return float(x[..., b]) if np.ndim(x) else x

    numbers = ("z", "zeta", "theta_dot", "r", "c", "nu", "w", "a", "residuals")
    return _Pass(
        status=int(at(p.status)),
        alphas=[Series._of([at(x) for x in al.co]) for al in p.alphas],
        iters=[int(at(x)) for x in p.iters],
        newton_ok=bool(at(p.newton_ok)),
        **{k: [at(x) for x in getattr(p, k)] for k in numbers},
    )


def _finite(*values) -> bool:
    """Every entry of every value (numbers, arrays, lists) is finite."""
    return all(
        map(math.isfinite, [x for v in values for x in np.asarray(v, dtype=float).ravel().tolist()])
    )


def _finite_rows(B: int, *values) -> np.ndarray:
    """Per sample of a batch: every entry of every value (arrays, the samples last) finite."""
    ok = np.ones(B, dtype=bool)
    for v in values:
        ok &= np.isfinite(np.asarray(v, dtype=float).reshape(-1, B)).all(axis=0)
    return ok


def _flag(status, cond, code: int):
    """``code`` where the status is still OK and ``cond`` holds (a number, or per row)."""
    if np.ndim(status) == 0 and np.ndim(cond) == 0:
        return code if status == STATUS_OK and cond else status
    return np.where((status == STATUS_OK) & cond, code, status)


def _value(x):
    """A computed value as a float, or as a float array over the batch."""
    return float(x) if np.ndim(x) == 0 else np.asarray(x, dtype=float)


class Reference:
    """Numpy evaluation of the law of docs/control-law.md for one resolved :class:`Chain`."""

    def __init__(self, chain: Chain) -> None:
        self.chain = chain
        self.N = chain.N
        self.names = tuple(chain.chain_states)
        self.implicit = tuple(chain.implicit_steps)
        self.model = chain.compensation == "model"
        # f_i with the run-time model parameters (`tunable:`) at the chain's values
        fs = [chain.fold(st.f) for st in chain.steps]
        # d f_i / d next_i, symbolic (affine closed form, Newton slope, gbar of step i+1)
        self._dfdnext = [diff(f, st.next) for f, st in zip(fs, chain.steps, strict=True)]
        # every expression compiled once: over Series (Taylor) and over numbers (Newton)
        self._f = [compile_expr(f) for f in fs]
        self._g = [compile_expr(d) for d in self._dfdnext]
        self._f_value = [compile_expr(f, VALUES) for f in fs]
        self._g_value = [compile_expr(d, VALUES) for d in self._dfdnext]
        self._yd = None if chain.reference is None else compile_expr(chain.fold(chain.reference))
        s, w = np.polynomial.legendre.leggauss(chain.quad_nodes)
        self._quad = ((s + 1.0) / 2.0, w / 2.0)  # Gauss-Legendre on [0, 1]
        #: the law family's step terms (fxtgen.laws): nu_i, zeta_i, theta_i', ...
        self.terms = reference_terms(chain.law)(chain)

    # reference ---------------------------------------------------------------------------------
    def start(self, start: ArrayLike | None) -> tuple:
        """The smooth start (t0, c_0..c_(K-1), r): given, or the spec's (t0 = 0); r = 1 / T when
        K = 1 (no terms k >= 1). A batch of starts has the samples on its last axis."""
        if start is None:
            start = (0.0, *self.chain.transition_offset)
        v = np.asarray(start, dtype=float)
        v = v.reshape((self.chain.start_size,) + v.shape[1:])
        K = self.chain.start_order
        return plain(v[0]), v[1 : K + 1], plain(v[K + 1]) if K > 1 else 1.0 / self.chain.transition

    def start_at(self, t: float, X: ArrayLike) -> np.ndarray | None:
        """(t0, c[, r]) with t0 = t, c_k the k-th Taylor coefficient of x_1 - y_d at t (x_1's along
        x_j' = f_j, a function of X) and r = 1 / T_d the rate at which the terms k >= 1 fade:
        T_d the largest in [T / START_MAX_RATE, T] with sum_k m_k |c_k| T_d^k <= A, m_k =
        fade_peak(k) (max of tau^k (1 - R(tau))), A = START_SHARE max(kb_1 - |c_0|, START_FLOOR
        kb_1), by bisection of log T_d (docs section 2): what the first step after a reset
        captures; None without a smooth start."""
        ch, K = self.chain, self.chain.start_order
        if K == 0:
            return None
        x1 = self._state_series(np.asarray(X, dtype=float).reshape(self.N))[0]
        env = {"t": Series.variable(t, K)}
        assert self._yd is not None  # a smooth start needs y_d(t) (docs section 2)
        yd = as_series(self._yd(env), env)
        yd = yd if len(yd) == K else Series.constant(float(yd.co[0]), K)
        c = [float(x1.co[k]) - float(yd.co[k]) for k in range(K)]
        if K == 1:
            return np.array([float(t), *c])
        kb, T = ch.steps[0].kb, ch.transition
        room = START_SHARE * max(kb - abs(c[0]), START_FLOOR * kb)

        def excess(span: float) -> float:
            return sum(fade_peak(k) * abs(c[k]) * span**k for k in range(1, K)) - room

        lo, hi = math.log(T / START_MAX_RATE), math.log(T)
        for _ in range(START_BISECTIONS):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if excess(math.exp(mid)) <= 0.0 else (lo, mid)
        span = T if excess(T) <= 0.0 else math.exp(lo)
        return np.array([float(t), *c, 1.0 / span])

    def _yd_series(self, t: float, yd: ArrayLike | None, start: ArrayLike | None = None) -> Series:
        n = self.N + 1
        if self.chain.reference is None:
            if yd is None:
                raise ValueError("reference: `reference: input` needs yd = (y_d, .., y_d^(N))")
            yd = np.asarray(yd, dtype=float)
            yd = yd.reshape(yd.shape[:-1] + (n,) if yd.ndim > 1 else n)  # a batch: (B, N + 1)
            return Series(yd / np.array([math.factorial(k) for k in range(n)], dtype=float))
        env = {"t": Series.variable(t, n)}
        assert self._yd is not None  # chain.reference is not None here
        out = as_series(self._yd(env), env)
        out = out if len(out) == n else Series.constant(float(out.co[0]), n)
        ch = self.chain
        if ch.transition > 0.0:  # smooth start: y_d + (1 - R((t - t0)/T)) c_0
            #                      + (1 - R(r (t - t0))) sum_k>=1 c_k (t - t0)^k
            from fxtgen.laws.fxt.reference import ramp_series

            t0, c, r = self.start(start)
            tau = env["t"] - t0
            out = out + (1.0 - ramp_series(tau, ch.transition)) * plain(c[0])
            power, poly = tau, Series.constant(0.0, n)
            for k in range(1, len(c)):
                poly = poly + power * plain(c[k])
                power = power * tau
            out = out + (1.0 - ramp_series(tau, 1.0 / r)) * poly
        return out

    def yd_derivatives(self, t: float, start: ArrayLike | None = None) -> np.ndarray:
        """y_d(t), y_d'(t), .., y_d^(N)(t) of the reference the chain tracks (the expression,
        blended from x_1(t0) over the transition of ``start``, by default the spec's)."""
        if self.chain.reference is None:
            raise ValueError("reference: the chain has `reference: input`")
        with np.errstate(all="ignore"):
            return self._yd_series(t, None, start).derivatives()

    def _state_series(self, X: np.ndarray, estimates: list | None = None) -> list[Series]:
        """x_1..x_N along x_j' = f_j(x_1..x_{j+1}) (Taylor method; x_j gets N - j + 1
        coefficients under `model`, only its value otherwise); with ``estimates`` (one Series
        or None per step, `flow: compensated`) along x_j' = f_j + estimate_j."""
        N = self.N
        xs = [[plain(X[j])] for j in range(N)]
        if self.model:
            for k in range(1, N):  # order k
                for j in range(N - k):  # x_{j+1} (1-based) needs x_{j+2} up to order k-1
                    env = {self.names[m]: Series._of(xs[m][:k]) for m in range(j + 2)}
                    rhs = _value(as_series(self._f[j](env), env).co[k - 1])
                    if estimates is not None and estimates[j] is not None:
                        rhs = rhs + _value(estimates[j].co[k - 1])
                    xs[j].append(rhs / k)
        return [Series._of(c) for c in xs]

    def _gbar(
        self, i: int, env: dict[str, Series], alpha_prev: Series, z: Series
    ) -> Series | float:
        """Secant slope of f_{i-1} in its last argument between alpha_{i-1} and x_i
        (exact coupling): gbar = sum_q w_q df_{i-1}/dnext (.., alpha_{i-1} + s_q z_i), with the
        Gauss-Legendre nodes s_q, weights w_q on [0, 1]. df/dnext is evaluated once, on a batch
        of series over the nodes; the weighted sum runs node by node. A number if df/dnext is
        constant. Over a batch of samples the nodes are the first axis, the samples the last."""
        s_q, w_q = self._quad
        nd = np.ndim(z.co[0])  # 1 over a batch of samples
        s_q = s_q.reshape(s_q.shape + (1,) * nd)
        nodes = alpha_prev + Series._of([s_q * x for x in z.co])  # alpha_{i-1} + s_q z_i
        g = self._g[i - 1]({**env, self.chain.steps[i - 1].next: nodes})
        gbar: Series | float | None = None
        for q, wq in enumerate(w_q.tolist()):
            gq = (
                Series._of([x[q] if np.ndim(x) > nd else x for x in g.co])
                if isinstance(g, Series)
                else g
            )  # g at node q
            gbar = gq * wq if gbar is None else gbar + gq * wq
        assert gbar is not None  # quad_nodes >= 1
        return gbar

    # Newton and the implicit function theorem ---------------------------------------------------
    def _newton(self, i: int, env0: dict, w, a):
        """Solve G(a) = f_i(x_1..x_i, a) - w = 0 (docs section 4). Returns (a, |G|, ok, iters).

        On numbers, or on a batch (one w, start and env0 value per row): each row takes the
        steps it would take alone and stops where it would stop alone."""
        ch, st = self.chain, self.chain.steps[i]
        f, g = self._f_value[i], self._g_value[i]  # on numbers (env0: numpy floats)
        w, a = np.asarray(w, dtype=float), np.asarray(a, dtype=float)

        def G(a):
            return np.asarray(f({**env0, st.next: a}), dtype=float) - w

        tol = ch.newton_tol * (1.0 + np.abs(w))
        done = np.zeros(w.shape, dtype=bool)
        ok, res, iters = done.copy(), np.zeros(w.shape), np.zeros(w.shape, dtype=int)
        for _ in range(ch.newton_max_iter):
            r = G(a)
            converged = ~done & (np.abs(r) <= tol)
            stop = converged | (~done & ~np.isfinite(r))
            ok, res, done = ok | converged, np.where(stop, np.abs(r), res), done | stop
            if done.all():
                break
            slope = np.asarray(g({**env0, st.next: a}), dtype=float)
            stop = ~done & ((slope == 0.0) | ~np.isfinite(slope))
            res, done = np.where(stop, np.abs(r), res), done | stop
            limit = 10.0 * (1.0 + np.abs(a))
            a = np.where(done, a, a - np.minimum(np.maximum(r / slope, -limit), limit))
            iters = iters + ~done
        if not done.all():  # out of iterations
            r = G(a)
            last = np.isfinite(r) & np.isfinite(a) & (np.abs(r) <= 1e-8 * (1.0 + np.abs(w)))
            ok, res = np.where(done, ok, last), np.where(done, res, np.abs(r))
        if a.ndim == 0:
            return float(a), float(res), bool(ok), int(iters)
        return a, res, ok, iters

    def _implicit_series(self, i: int, env: dict[str, Series], w: Series, a0: float) -> Series:
        """Taylor coefficients of a(t) with f_i(x_1(t)..x_i(t), a(t)) = w(t) + const, a(0) = a0.

        Coefficient k of f_i(x, a) is linear in a_k with slope df_i/da at the base point (the
        implicit function theorem, order by order): a_k = (w_k - [f_i(x, a with a_k = 0)]_k) / g.
        """
        st = self.chain.steps[i]
        own = self.names[: i + 1]  # x_1..x_i
        n = min([len(w)] + [len(env[nm]) for nm in own])
        base = {nm: np.float64(env[nm].co[0]) for nm in own}
        slope = _value(self._g_value[i]({**base, st.next: np.float64(a0)}))
        a = [a0]
        for k in range(1, n):
            env_k = {nm: env[nm].truncate(k + 1) for nm in own}
            env_k[st.next] = Series._of(a + [0.0])
            F = as_series(self._f[i](env_k), env_k)
            a.append(_value(numpy_div(w.co[k] - F.co[k], slope)))
        return Series._of(a)

    # the law --------------------------------------------------------------------------------
    def evaluate(
        self,
        t: float,
        X: ArrayLike,
        theta: ArrayLike,
        *,
        yd: ArrayLike | None = None,
        filt: ArrayLike | None = None,
        warm: ArrayLike | None = None,
        start: ArrayLike | None = None,
    ) -> Evaluation:
        """The law at (t, X, theta): docs sections 2 and 3.

        X: chain states x_1..x_N (plant states, plus u under extend); theta: (N,);
        yd: (y_d, .., y_d^(N)) for `reference: input`; filt: (af_2, afd_2, af_3, ..) for
        compensation `filter` (default zeros); warm: Newton starts, one per implicit step (default
        the chain's newton_start, the centres of the unknowns' boxes); start: the smooth start's
        (t0, c) (default: the spec's). Computes everything it can;
        status is the first failure in step order (CONSTRAINT when |z_i| >= kb_i, checked before the
        Newton solve of step i; NEWTON),
        NONFINITE for non-finite inputs or results.
        """
        ch, N = self.chain, self.N
        X = np.asarray(X, dtype=float).reshape(N)
        theta = np.asarray(theta, dtype=float).reshape(N)
        nf = 2 * (N - 1) if ch.compensation == "filter" else 0
        filt = np.zeros(nf) if filt is None or nf == 0 else np.asarray(filt, float).reshape(nf)
        nimp = len(self.implicit)
        warm = np.asarray(ch.newton_start if warm is None else warm, float).reshape(nimp)
        status = STATUS_OK
        if not _finite(t, X, theta, filt, warm, [] if yd is None else yd):
            status = STATUS_NONFINITE
        with np.errstate(all="ignore"):
            return self._evaluation(self._pass(t, X, theta, yd, filt, warm, status, start), filt)

    def evaluate_batch(
        self, t: ArrayLike, X: ArrayLike, theta: ArrayLike, **rows
    ) -> list[Evaluation]:
        """:meth:`evaluate` at B samples at once: row b of t (B,), X (B, N), theta (B, N), yd
        (B, N + 1), filt (B, 2(N - 1)), warm (B, one per implicit step) and start (B, its size;
        or None, the spec's). The same Evaluations, bit for bit, as B calls of :meth:`evaluate`
        (tests/derive/test_reference.py): the same arithmetic runs on numpy arrays over the
        samples, and every choice the law makes on a value (a branch of S_a, the ramp, the
        fallback, Newton's stop) is made per row. ``rows``: yd, filt, warm, start (each None or
        one row per sample), as the keywords of :meth:`evaluate`."""
        unknown = set(rows) - {"yd", "filt", "warm", "start"}
        if unknown:
            raise TypeError(f"evaluate_batch: unknown keywords {sorted(unknown)}")
        yd, filt, warm, start = (rows.get(k) for k in ("yd", "filt", "warm", "start"))
        ch, N = self.chain, self.N
        t = np.asarray(t, dtype=float).reshape(-1)
        B = t.size
        X = np.asarray(X, dtype=float).reshape(B, N).T  # the samples last
        theta = np.asarray(theta, dtype=float).reshape(B, N).T
        nf = 2 * (N - 1) if ch.compensation == "filter" else 0
        filt = np.zeros((nf, B)) if filt is None else np.asarray(filt, float).reshape(B, nf).T
        nimp = len(self.implicit)
        warm = np.broadcast_to(
            np.asarray(ch.newton_start if warm is None else warm, float), (B, nimp)
        ).T
        if yd is not None:
            yd = np.asarray(yd, dtype=float).reshape(B, N + 1)
        if start is not None:
            start = np.asarray(start, dtype=float).reshape(B, ch.start_size).T
        finite = _finite_rows(B, t, X, theta, filt, warm, *([] if yd is None else [yd.T]))
        status = np.where(finite, STATUS_OK, STATUS_NONFINITE)
        with np.errstate(all="ignore"):
            p = self._pass(t, X, theta, yd, filt, warm, status, start)
            return [self._evaluation(_row(p, b), filt[:, b]) for b in range(B)]

    def _pass(self, t, X, theta, yd, filt, warm, status, start) -> _Pass:
        """The final pass of steps 1..N at (t, X, theta) (numbers, or the samples of a batch)."""
        ch, N = self.chain, self.N
        yds = self._yd_series(t, yd, start)
        step_terms = self.terms.sample(t)
        xs = self._state_series(X)
        # flow: compensated: x_j' = f_j + estimate_j, and estimate_j depends on the series of
        # x_1..x_j. Coefficient k of estimate_j needs estimates of a lower index + order, so
        # each pass of the chain makes one more index + order exact: N - 1 passes (docs
        # section 3), then the final one.
        for _ in range(N - 1 if self.model and ch.flow == "compensated" else 0):
            xs = self._state_series(
                X, self._steps(yds, step_terms, xs, theta, filt, warm, status).estimates
            )
        return self._steps(yds, step_terms, xs, theta, filt, warm, status)

    def _steps(self, yds: Series, step_terms, xs: list[Series], theta, filt, warm, status) -> _Pass:
        """Steps 1..N along the state series ``xs``."""
        ch, steps = self.chain, self.chain.steps
        env = dict(zip(self.names, xs, strict=True))
        features = dict(env, yd=yds)

        out = _Pass(status)
        alpha_prev = yds  # alpha_0 = y_d
        carry = None
        for i, st in enumerate(steps):
            z = xs[i] - alpha_prev  # eq. 4, 24, 44
            out.status = _flag(out.status, np.logical_not(abs(z.co[0]) < st.kb), STATUS_CONSTRAINT)
            gbar = None if i == 0 else functools.partial(self._gbar, i, env, alpha_prev, z)
            zc = clipped_error(z, st.kb, ch.fallback)  # = z inside the margin
            terms = step_terms(StepInput(st, zc, features, plain(theta[i]), gbar, carry))
            out.theta_dot.append(terms.theta_dot)
            out.estimates.append(terms.estimate)
            zeta, carry = terms.zeta, terms.carry

            # virtual control alpha_i by the compensation option
            if ch.compensation == "none":
                alpha = terms.v
                w = None
            else:
                if ch.compensation == "model" or i == 0:
                    w = alpha_prev.deriv() + terms.v  # alpha_{i-1}' + v_i
                elif ch.compensation == "filter":
                    w = Series._of([plain(filt[2 * (i - 1) + 1])]) + terms.v  # afd_i + v_i
                else:
                    raise ValueError(f"reference: unknown compensation {ch.compensation!r}")
                if st.affine:  # alpha = (w - f|next=0) / (df/dnext)
                    env0 = {**env, st.next: Series.constant(0.0, len(w))}
                    alpha = (w - self._f[i](env0)) / self._g[i](env0)  # (numbers if constant)
                else:
                    j = self.implicit.index(st.index)
                    base = {nm: np.float64(env[nm].co[0]) for nm in self.names[: i + 1]}
                    a, res, ok, it = self._newton(i, base, w.co[0], warm[j])
                    out.a.append(a)
                    out.residuals.append(res)
                    out.iters.append(it)
                    out.status = _flag(out.status, np.logical_not(ok), STATUS_NEWTON)
                    out.newton_ok = out.newton_ok & ok
                    alpha = self._implicit_series(i, env, w, a)

            out.alphas.append(alpha)
            out.z.append(_value(z.co[0]))
            out.zeta.append(_value(zeta.co[0]))
            out.r.append(terms.r)
            out.c.append(terms.c)
            out.nu.append(terms.nu)
            out.w.append(np.nan if w is None else _value(w.co[0]))
            alpha_prev = alpha
        return out

    def _evaluation(self, p: _Pass, filt: np.ndarray) -> Evaluation:
        """The Evaluation of the final pass (filter derivatives, finiteness, completeness)."""
        ch, N = self.chain, self.N
        alpha_values = np.array([float(al.co[0]) for al in p.alphas])
        filter_dot = np.zeros(len(filt))
        # af_i' = afd_i, afd_i' = omega^2 (alpha_{i-1} - af_i) - 2 damping omega afd_i
        for i in range(2, N + 1 if len(filt) else 2):
            af, afd = filt[2 * (i - 2)], filt[2 * (i - 2) + 1]
            om, dz = ch.filter_omega, ch.filter_damping
            filter_dot[2 * (i - 2)] = afd
            filter_dot[2 * (i - 2) + 1] = om**2 * (alpha_values[i - 2] - af) - 2 * dz * om * afd
        alpha_derivs = [al.derivatives() for al in p.alphas]
        thdots = np.array(p.theta_dot)
        finite = _finite(alpha_values, thdots, filter_dot, *alpha_derivs)
        status = int(p.status)
        if status == STATUS_OK and not finite:
            status = STATUS_NONFINITE
        complete = status == STATUS_OK or (
            status == STATUS_CONSTRAINT
            and ch.fallback is not None
            and finite
            and len(p.a) == len(self.implicit)
            and bool(p.newton_ok)
        )
        return Evaluation(
            status=status,
            complete=complete,
            control=float(alpha_values[-1]),
            alpha=alpha_values,
            z=np.array(p.z),
            zeta=np.array(p.zeta),
            theta_dot=thdots,
            filter_dot=filter_dot,
            a=np.array(p.a, dtype=float),
            residual=float(max(p.residuals, default=0.0)),
            alpha_derivs=alpha_derivs,
            r=np.array(p.r),
            c=np.array(p.c),
            nu=np.array(p.nu),
            w=np.array(p.w),
            newton_iters=np.array(p.iters, dtype=int),
        )


# ---------------------------------------------------------------------------------------------
# Discrete-time controller (docs section 4)
# ---------------------------------------------------------------------------------------------


class ReferenceController:
    """The step semantics of docs/control-law.md section 4, in numpy."""

    def __init__(self, chain: Chain) -> None:
        self.chain = chain
        self.reference = Reference(chain)
        self.last_evaluation: Evaluation | None = None
        self.reset()

    def reset(self) -> None:
        ch = self.chain
        self.theta = np.array([st.theta0 for st in ch.steps], dtype=float)
        self.u_ext = float(ch.u0) if ch.extended else 0.0
        self.warm = np.array(ch.newton_start, dtype=float)
        self.filt = np.zeros(2 * (ch.N - 1) if ch.compensation == "filter" else 0)
        self.primed = False
        self.start: np.ndarray | None = None  # smooth start (t0, c), captured when primed
        self.last_u = float(ch.u0) if ch.extended else 0.0
        self.applied_u = self.last_u
        self.status = STATUS_OK

    # internal state vector (theta, [u], [filter]) for continuous-time simulation ----------------
    def internal_state(self) -> np.ndarray:
        return np.concatenate([self.theta, [self.u_ext] if self.chain.extended else [], self.filt])

    def set_internal_state(self, s: ArrayLike) -> None:
        s = np.asarray(s, dtype=float)
        N = self.chain.N
        self.theta = s[:N].copy()
        k = N
        if self.chain.extended:
            self.u_ext = float(s[k])
            k += 1
        self.filt = s[k:].copy()

    def _chain_state(self, x: ArrayLike) -> np.ndarray:
        x = np.asarray(x, dtype=float).reshape(self.chain.n)
        return np.append(x, self.u_ext) if self.chain.extended else x

    def _primed_filter(self, t, X, yd) -> tuple[np.ndarray, Evaluation | None]:
        """Filter states to use at this sample: primed (af_i = alpha_{i-1}, afd_i = 0) on the
        first sample after a reset. alpha does not depend on af, so one evaluation with af = 0
        gives the alpha_{i-1}."""
        if self.chain.compensation != "filter" or self.primed:
            return self.filt, None
        probe = self.reference.evaluate(
            t,
            X,
            self.theta,
            yd=yd,
            filt=np.zeros(len(self.filt)),
            warm=self.warm,
            start=self._start(t, X),
        )
        filt = np.zeros(len(self.filt))
        filt[0::2] = probe.alpha[:-1]
        return filt, probe

    def _start(self, t: float, X: np.ndarray) -> np.ndarray | None:
        """The smooth start at this sample: captured from (t, X) until primed."""
        return self.start if self.primed else self.reference.start_at(t, X)

    def step(self, t: float, x: ArrayLike, yd: ArrayLike | None = None) -> float:
        """One sample: returns the applied input u (docs section 4, items 1-5)."""
        x = np.asarray(x, dtype=float)
        if not _finite(t, x, [] if yd is None else yd):  # 1.
            self.status = STATUS_NONFINITE
            return self.last_u
        if not self.primed and self.chain.outside_first(x):  # nothing anchored outside
            self.status = STATUS_CONSTRAINT
            return self.last_u
        X = self._chain_state(x)  # 2.
        filt, probe = self._primed_filter(t, X, yd)
        if probe is not None and not probe.complete:
            self.status = probe.status
            return self.last_u
        start = self._start(t, X)
        ev = self.reference.evaluate(
            t,
            X,
            self.theta,
            yd=yd,
            filt=filt,
            warm=self.warm,  # 3.
            start=start,
        )
        self.last_evaluation = ev
        self.status = ev.status
        if not ev.complete:
            return self.last_u
        ch, h = self.chain, self.chain.sample_time
        if ch.extended:  # 4. (limits)
            out = actuator.applied(ch, self.u_ext)
            self.u_ext, saturated = actuator.sampled_input_state(ch, self.u_ext, ev.control)
        else:
            out, saturated = actuator.sampled_output(ch, ev.control, self.last_u)
        if ev.status == STATUS_OK and not saturated:  # 5. anti-windup; fallback holds theta
            self.theta = capped_update(ch.steps, self.theta, h * ev.theta_dot)
        self.filt = filt + h * ev.filter_dot
        self.warm = ev.a.copy()
        self.primed, self.start = True, start
        self.last_u = float(out)
        return self.last_u

    def internal_derivative(
        self, t: float, x: ArrayLike, yd: ArrayLike | None = None
    ) -> np.ndarray:
        """d/dt of (theta, [u], [filter]) at the current internal state, for continuous-time
        simulation. Primes the filter on first use; updates the warm starts when Newton
        succeeded. ``status`` and ``last_evaluation`` tell how it went; the applied input is
        ``applied_u`` (``last_evaluation.control`` or ``u_ext`` within the actuator limits;
        while a limit is active theta' is 0, the anti-windup of docs section 4)."""
        if not self.primed and self.chain.outside_first(np.asarray(x, dtype=float)):
            self.status, self.applied_u = STATUS_CONSTRAINT, self.last_u
            return np.zeros(self.internal_state().size)
        X = self._chain_state(x)
        filt, _ = self._primed_filter(t, X, yd)
        if not self.primed and self.chain.compensation == "filter":
            self.filt = filt
        self.start = self._start(t, X)
        self.primed = True
        ev = self.reference.evaluate(
            t, X, self.theta, yd=yd, filt=self.filt, warm=self.warm, start=self.start
        )
        self.last_evaluation = ev
        self.status = ev.status
        if ev.complete:
            self.warm = ev.a.copy()
        ch = self.chain
        if ch.extended:
            rate, saturated = actuator.continuous_input_rate(ch, self.u_ext, ev.control)
            self.applied_u = actuator.applied(ch, self.u_ext)
        else:
            self.applied_u, saturated = actuator.continuous_output(ch, ev.control)
        adapt = ev.status == STATUS_OK and not saturated
        theta_dot = capped_rate(ch.steps, self.theta, ev.theta_dot) if adapt else np.zeros(ch.N)
        return np.concatenate([theta_dot, [rate] if ch.extended else [], ev.filter_dot])
