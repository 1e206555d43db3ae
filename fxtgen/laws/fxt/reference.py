"""The fixed-time NN step terms, numpy reference side (docs/control-law.md section 2).

The `fxt` family's hook on the chain of :class:`fxtgen.reference.Reference`, written against
the docs independently of :mod:`fxtgen.laws.fxt.symbolic` (no CasADi): zeta_i = atanh(z_i/kb_i)
(eq. 5), nu_i with the fixed-time powers S_p, S_q (patched near 0), the coupling c_i, the RBF
robust term r_i and the adaptive law theta_i' (eq. 19, 39, 58), on Taylor series.
"""

from __future__ import annotations

import functools
import math
import operator
from fractions import Fraction

import numpy as np

from fxtgen.model.problem import Chain, Step
from fxtgen.numeric.series import (
    Series,
    abs_,
    atanh,
    branch,
    cauchy,
    constant_rows,
    exp,
    horner,
    plain,
    sign,
    sqrt,
    tanh,
)
from fxtgen.reference.step import StepInput, StepTerms

#: A grid with more centres than this uses the factorised RBF sum (docs section 2).
PLAIN_RBF_LIMIT = 20000


def _falling(x: float, j: int) -> float:
    """ff(x, j) = x (x-1) .. (x-j+1), ff(x, 0) = 1."""
    out = 1.0
    for m in range(j):
        out *= x - m
    return out


def patch_coefficients(a: float, N: int) -> np.ndarray:
    """b_0..b_{N-1} of P_a(s) = e^a sum_m b_m (s/e)^(2m+1) (docs section 2, "Fractional powers"):
    sum_m b_m ff(2m+1, j) = ff(a, j), j = 0..N-1."""
    A = np.array([[_falling(2 * m + 1, j) for m in range(N)] for j in range(N)])
    rhs = np.array([_falling(a, j) for j in range(N)])
    return np.linalg.solve(A, rhs)


def spow(s: Series, a: float) -> Series:
    """S_a(s) = sign(s) |s|^a, raw. At s_0 = 0 the value is 0 and the derivatives are NaN
    (undefined) unless s is constant."""
    s0 = s.co[0]

    def at_zero() -> Series:
        undefined = np.where(constant_rows(s), 0.0, np.nan)
        return Series._of([0.0] + [plain(undefined)] * (len(s) - 1))

    return branch(s0 > 0.0, lambda: s**a, lambda: branch(s0 < 0.0, lambda: -((-s) ** a), at_zero))


def patched_spow(s: Series, a: float, e: float, b: np.ndarray) -> Series:
    """S_a with the odd polynomial P_a inside |s| < e (raw branch at |s| = e)."""

    def inside() -> Series:
        u = s / e
        return u * horner(b, u * u) * (e**a)  # polynomial in u^2

    return branch(abs(s.co[0]) < e, inside, lambda: spow(s, a))


def _bernoulli_numbers(n: int) -> list[Fraction]:
    """B_0..B_n from sum_{k=0..m} C(m+1, k) B_k = 0 (m >= 1), B_0 = 1."""
    B = [Fraction(1)]
    for m in range(1, n + 1):
        B.append(-sum((math.comb(m + 1, k) * B[k] for k in range(m)), Fraction(0)) / (m + 1))
    return B


#: T(s) = tanh(s)/s = sum_j T_j s^(2j),  T_j = 2^(2n) (2^(2n) - 1) B_(2n) / (2n)!,  n = j + 1.
_B = _bernoulli_numbers(60)
_T_COEFFS = [
    float(2 ** (2 * n) * (2 ** (2 * n) - 1) * _B[2 * n] / math.factorial(2 * n))
    for n in range(1, 31)
]
#: Below this |s| the series of T is used: tanh(s)/s by series division would lose ~|s|^-k
#: relative accuracy in the k-th coefficient. Truncation error at 0.5 is below 1e-16.
_T_SERIES_BELOW = 0.5


def tanh_over(s: Series) -> Series:
    """T(s) = tanh(s)/s, T(0) = 1 (the z_i/zeta_i factor of the exact coupling, / kb_i)."""
    return branch(
        abs(s.co[0]) >= _T_SERIES_BELOW,
        lambda: tanh(s) / s,
        lambda: horner(_T_COEFFS, s * s),  # series in s^2
    )


def ramp_series(t: Series, ramp) -> Series:
    """R(t) (docs section 2, "Ramp"): 1 if ramp = 0, else E(tau)/(E(tau) + E(1-tau)),
    tau = t/ramp, E(x) = exp(-1/x), flat 0 for tau <= 0 and 1 for tau >= 1 (``ramp`` a number,
    or one per row of a batch)."""
    n = len(t)

    def one() -> Series:
        return Series.constant(1.0, n)

    def ramped() -> Series:
        tau = t / ramp
        tau0 = tau.co[0]

        def blend() -> Series:
            e1 = exp(-1.0 / tau)
            e2 = exp(-1.0 / (1.0 - tau))
            return e1 / (e1 + e2)

        return branch(
            tau0 <= 0.0,
            lambda: Series.constant(0.0, n),
            lambda: branch(tau0 >= 1.0, one, blend),
        )

    return branch(np.equal(ramp, 0.0), one, ramped)


def rbf_norm(P: Series) -> Series:
    """||Psi_i|| = sqrt(P_i) (docs section 2); 0 to every order where P_i is exactly 0 (every
    Gaussian underflowed, and with it every derivative of P_i: sqrt's series would divide 0 by
    0 there). NaN counts as live, so a non-finite input stays non-finite."""
    live = P.co[0] != 0

    def root() -> Series:  # over a batch, the rows at 0 take sqrt(1): no 0/0 computed
        return sqrt(branch(live, lambda: P, lambda: Series.constant(1.0, len(P))))

    return branch(live, root, lambda: Series.constant(0.0, len(P)))


class Terms:
    """nu_i, zeta_i and theta_i' of step i (docs section 2); one instance per chain."""

    def __init__(self, chain: Chain) -> None:
        self.chain = chain
        self.N = chain.N
        self._patch = {
            chain.p: patch_coefficients(chain.p, self.N),
            chain.q: patch_coefficients(chain.q, self.N),
        }
        self._rbf = [self._rbf_setup(st) for st in chain.steps]

    def sample(self, t: float):
        """The step hook at time t: StepInput -> StepTerms (R(t) computed once)."""
        return functools.partial(
            self.step, ramp_series(Series.variable(t, self.N + 1), self.chain.ramp)
        )

    def step(self, R: Series, inp: StepInput) -> StepTerms:
        """v_i = nu_i / m_i with m_i = d zeta_i / d z_i (docs section 2)."""
        ch, st, z = self.chain, inp.step, inp.z
        i = st.index - 1
        zeta = atanh(z / st.kb)  # eq. 5, 25, 46
        m = st.kb / (st.kb**2 - z * z)  # d zeta / d z
        P = self._rbf_P(i, [inp.features[name] for name in st.features])
        psi = None if P is None else rbf_norm(P)  # ||Psi_i||

        # adaptive law first: r_i needs the series of theta_i
        phi, r_of = self._robust(st, zeta, psi)
        if st.dead_zone is not None:  # phi_i weighted by D(z_i): 0 inside the noise band
            phi = phi * ramp_series(z * z / st.dead_zone**2 - 1.0, 3.0)
        th, theta_dot = self._theta_series(st, inp.theta, phi, R)
        r = r_of(th)

        # coupling c_i
        if i == 0:
            c = Series.constant(0.0, len(z))
        else:
            zeta_prev, m_prev = inp.prev
            if ch.coupling == "paper":  # eq. 31, 52
                c = zeta_prev
            elif ch.coupling == "exact":
                assert inp.gbar is not None  # i > 1
                c = m_prev * inp.gbar() * zeta_prev * (st.kb * tanh_over(zeta))
            else:
                raise ValueError(f"reference: unknown coupling {ch.coupling!r}")

        e = st.patch_eps if st.patch_eps is not None else self._width(st)  # patch of zeta_i
        nu = -st.k * zeta - st.kp * self._S(zeta, ch.p, e) - st.kq * self._S(zeta, ch.q, e) - c - r
        # flow: compensated: r_i / m_i, what the robust term cancels, estimates the model's
        # error in x_i' (docs section 3); step N is never differentiated
        estimate = r / m if ch.flow == "compensated" and st.index < self.N else None
        return StepTerms(
            nu / m,
            zeta,
            theta_dot,
            plain(r.co[0]),
            plain(c.co[0]),
            plain(nu.co[0]),
            (zeta, m),
            estimate,
        )

    # RBF -----------------------------------------------------------------------------------------
    @staticmethod
    def _rbf_setup(st: Step):
        """("plain", per feature: its distinct centre coordinates and, per centre, which one)
        or ("factorised", the grid's coordinates per feature); None without centres."""
        if st.centres is not None:
            centres = np.array(st.centres, dtype=float).reshape(len(st.centres), -1)
        elif st.grid is not None:
            count = int(np.prod([len(g) for g in st.grid]))
            if count > PLAIN_RBF_LIMIT:
                return ("factorised", [(np.asarray(g, dtype=float), None) for g in st.grid])
            mesh = np.meshgrid(*[np.asarray(g, dtype=float) for g in st.grid], indexing="ij")
            centres = np.stack([m.ravel() for m in mesh], axis=1)
        else:
            return None
        return ("plain", [np.unique(col, return_inverse=True) for col in centres.T])

    def _rbf_P(self, i: int, Z: list[Series]) -> Series | None:
        """P_i = sum over centres c of exp(-2 |Z_i - c|^2 / b_i^2) (= ||Psi_i||^2)."""
        setup = self._rbf[i]
        if setup is None:
            return None
        kind, data = setup
        scale = -2.0 / self.chain.steps[i].width ** 2
        n = min(len(z) for z in Z)

        def squared_offsets(z: Series, nodes: np.ndarray, which: np.ndarray | None) -> list:
            """(z - node)^2 order by order, batch over the distinct nodes (only c_0 of z - node
            depends on the node), then per centre (``which``: its node; None: the nodes)."""
            dz = z.co[:n]
            nd = np.ndim(dz[0])  # 1 over a batch of samples (the last axis)
            dz[0] = dz[0] - nodes.reshape(nodes.shape + (1,) * nd)
            sq = cauchy(dz, dz, n)
            return sq if which is None else [x[which] if np.ndim(x) > nd else x for x in sq]

        def summed_exp(sq: list) -> Series:  # sum over the centres of exp(scale sq)
            c = exp(Series._of([x * scale for x in sq])).c
            # summed along a contiguous last axis: the same order for every sample of a batch
            return Series(np.ascontiguousarray(np.moveaxis(c, 0, -1)).sum(axis=-1))

        if kind == "plain":  # the plain sum over all centres
            sq = functools.reduce(
                lambda s, dz2: [a + b for a, b in zip(s, dz2, strict=True)],
                (squared_offsets(z, *data[d]) for d, z in enumerate(Z)),
            )
            return summed_exp(sq)
        # factorised: prod_d sum_j exp(-2 (Z_d - g_dj)^2 / b^2)
        return functools.reduce(
            operator.mul, (summed_exp(squared_offsets(z, *data[d])) for d, z in enumerate(Z))
        )

    # small pieces ------------------------------------------------------------------------------
    def _width(self, st: Step) -> float | None:
        """The chain's patch width at step st: `nonsingular.eps` at patched steps, else None."""
        return self.chain.nonsingular_eps if st.patched else None

    def _S(self, s: Series, a: float, e: float | None) -> Series:
        """S_a patched inside |s| < e (docs section 2), raw when e is None."""
        return spow(s, a) if e is None else patched_spow(s, a, e, self._patch[a])

    def _robust(self, st: Step, zeta: Series, psi: Series | None):
        """(phi_i, theta_i -> r_i) by the robust option (docs section 2). phi_i does not
        depend on theta_i (whose adaptive law it drives); r_i does."""
        if psi is None:  # no centres: no NN term
            zero = Series.constant(0.0, len(zeta))
            return zero, lambda theta: zero
        if st.robust == "tanh":
            th = tanh(zeta * psi / st.eps)
            return zeta * psi * th, lambda theta: theta * psi * th
        if st.robust == "young":
            P = psi * psi
            return (
                zeta * zeta * P / (2.0 * st.a**2),
                lambda theta: zeta * theta * P / (2.0 * st.a**2),
            )
        if st.robust == "sign":
            return abs_(zeta) * psi, lambda theta: sign(zeta) * theta * psi
        raise ValueError(f"reference: unknown robust option {st.robust!r}")

    def _theta_rhs(self, st: Step, theta: Series, phi: Series, R: Series) -> Series:
        """theta_i' = mu_i R(t) (phi_i - rho_p,i S_p(theta_i) - rho_q,i S_q(theta_i))
        (eq. 19, 39, 58)."""
        ch = self.chain
        e = self._width(st)
        tau = (
            st.mu
            * R
            * (phi - st.rho_p * self._S(theta, ch.p, e) - st.rho_q * self._S(theta, ch.q, e))
        )
        if st.theta_max is None:
            return tau
        # smooth projection: an increasing update fades out over [0.9, 1] theta_max
        band, cap = 0.1 * st.theta_max, st.theta_max
        return branch(
            tau.co[0] > 0.0,
            lambda: tau * (1.0 - ramp_series(theta - (cap - band), band)),
            lambda: tau,
        )

    def _theta_series(
        self, st: Step, theta0: float, phi: Series, R: Series
    ) -> tuple[Series, float]:
        """theta_i(t0 + tau) by the Taylor method on its adaptive law, with as many
        coefficients as phi_i (what r_i needs), and theta_i'(t0) (the value of the first
        right-hand side)."""
        th = Series._of([plain(theta0)])
        rhs = self._theta_rhs(st, th, phi.truncate(1), R)
        theta_dot = plain(rhs.co[0])
        for k in range(1, len(phi)):  # coefficient k = (rhs)_{k-1} / k, needs th up to k-1
            if k > 1:
                rhs = self._theta_rhs(st, th, phi.truncate(k), R)
            th = Series._of(th.co + [rhs.co[k - 1] / k])
        return th, theta_dot
