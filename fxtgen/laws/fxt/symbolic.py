"""The fixed-time NN step terms, CasADi side (docs/control-law.md section 2).

The per-step hook of the `fxt` family on the chain of :mod:`fxtgen.derive.law`: the homeomorphism
zeta_i = atanh(z_i/kb_i) (eq. 5), nu_i with the fixed-time powers, the coupling c_i and the NN
robust term r_i, and the adaptive law theta_i' (eq. 19, 39, 58).
"""

from __future__ import annotations

import math
from fractions import Fraction
from functools import cache

import casadi as ca
import numpy as np

from fxtgen.derive import jets as J
from fxtgen.derive.jets import Series, ramp
from fxtgen.derive.law import PatchSwitch, StepInput, StepTerms, zeta_patch_width
from fxtgen.model.problem import Chain, Step

TANH_RATIO_SWITCH = 0.5  # |zeta| below which tanh(zeta)/zeta uses its power series


PROJECTION_BAND = 0.1  # the projection's fade-out band, as a fraction of theta_max


def patch_coefficients(a: float, n: int) -> np.ndarray:
    """b_0..b_{n-1} of the odd polynomial of degree 2n-1 matching s^a at s = eps (section 4)."""

    def ff(x: float, j: int) -> float:
        return math.prod(x - r for r in range(j))

    mat = np.array([[ff(2 * m + 1, j) for m in range(n)] for j in range(n)])
    return np.linalg.solve(mat, np.array([ff(a, j) for j in range(n)]))


def spow(s: Series, a: float, eps, n: int, on=1.0) -> Series:
    """S_a(s) = sign(s)|s|^a, patched by the odd polynomial inside |s| < eps when eps is set
    and ``on`` is 1 (a number, or the last step's traced switch: derive.law.PatchSwitch);
    |s|^a as exp(a log|s|), so that S_p(s) and S_q(s) share the log."""
    if eps is None:
        return J.step_const(ca.sign, s) * J.powc(J.fabs(s), a, by_log=True)
    small = J.step_const(lambda v: on * (ca.fabs(v) < eps), s)
    safe = J.select(small, J.constant(eps), s)
    raw = J.step_const(ca.sign, safe) * J.powc(J.fabs(safe), a, by_log=True)
    u = s * (1.0 / eps)
    u2 = u * u
    b = patch_coefficients(a, n)
    poly: Series = J.constant(float(b[-1]))
    for bm in b[-2::-1]:
        poly = poly * u2 + float(bm)
    return J.select(small, (eps**a) * (poly * u), raw)


@cache
def _tanh_ratio_coefficients(terms: int) -> list[float]:
    """Power series of tanh(x)/x = sum_n c_n x^(2n): c_n = 4^(n+1)(4^(n+1)-1) B_(2n+2)/(2n+2)!."""
    bern = [Fraction(0)] * (2 * terms + 3)
    a = [Fraction(0)] * (2 * terms + 3)
    for m in range(2 * terms + 3):  # Akiyama-Tanigawa: B_m (B_1 = +1/2)
        a[m] = Fraction(1, m + 1)
        for j in range(m, 0, -1):
            a[j - 1] = j * (a[j - 1] - a[j])
        bern[m] = a[0]
    return [
        float(4 ** (n + 1) * (4 ** (n + 1) - 1) * bern[2 * n + 2] / math.factorial(2 * n + 2))
        for n in range(terms)
    ]


def tanh_ratio(zeta: Series, n: int) -> Series:
    """T(zeta) = tanh(zeta)/zeta, smooth through 0 (coupling term, section 2)."""
    small = J.step_const(lambda v: ca.fabs(v) < TANH_RATIO_SWITCH, zeta)
    safe = J.select(small, J.constant(TANH_RATIO_SWITCH), zeta)
    z2 = zeta * zeta
    coefs = _tanh_ratio_coefficients(16 + 2 * n)
    poly: Series = J.constant(coefs[-1])
    for c in coefs[-2::-1]:
        poly = poly * z2 + c
    return J.select(small, poly, J.tanh(safe) / safe)


#: |g| d^2 beyond which exp(g d^2) is 0 in float (and negligible in double).
NEGLIGIBLE = 106.0
#: |g| d^2 below which a Gaussian counts (exp(-40) = 4e-18).
SIGNIFICANT = 40.0
#: -log of float's smallest normal number (1.2e-38).
FLOAT_NORMAL = 87.0
#: Largest exponent of the grid recurrence's ratio exp(-2 g h d) (float's exp overflows at 88.7).
RATIO_MAX = 80.0


def grid_gaussians(zd: Series, nodes: tuple[float, ...], g: float) -> list[Series]:
    """exp(g (zd - c)^2) for every node c of one feature's grid (section 2).

    On an equally spaced grid (spacing h), two exponentials instead of one per node: from the
    middle node c_m, with d = zd - c_m, E_m = exp(g d^2) and the neighbour ratios
    E_{m+j+1} = E_{m+j} exp(-2 g h d) exp(g h^2 (2j + 1)),
    E_{m-j-1} = E_{m-j} exp(2 g h d) exp(g h^2 (2j + 1)).
    d is clamped to the radius beyond which every E_k is 0 in float (negligible in double), so
    the ratio stays finite. The grid must be narrow enough for its width that, in float too,
    the ratio does not overflow and E_m is a normal number wherever some node's Gaussian counts
    (> exp(-SIGNIFICANT)): else one exp per node. The chosen form depends only on the grid."""
    n = len(nodes)
    span = nodes[-1] - nodes[0]
    h = span / (n - 1) if n > 1 else 0.0
    reach = span / 2 + math.sqrt(NEGLIGIBLE / -g)
    even = n >= 3 and all(abs(nodes[k + 1] - nodes[k] - h) <= 1e-12 * span for k in range(n - 1))
    narrow = -2.0 * g * h * reach <= RATIO_MAX and math.sqrt(-g) * span / 2 + math.sqrt(
        SIGNIFICANT
    ) <= math.sqrt(FLOAT_NORMAL)
    if not (even and narrow):
        out = []
        for c in nodes:
            d = zd - c
            out.append(J.exp(g * (d * d)))
        return out
    m = (n - 1) // 2
    d = zd - nodes[m]
    near = J.step_const(lambda v: ca.fabs(v) < reach, d)
    d = J.select(near, d, J.step_const(lambda v: reach * ca.sign(v), d))
    up = J.exp((-2.0 * g * h) * d)
    down = 1.0 / up
    out = [J.exp(g * (d * d))] * n
    for j in range(n - 1 - m):
        out[m + j + 1] = out[m + j] * (up * math.exp(g * h * h * (2 * j + 1)))
    for j in range(m):
        out[m - j - 1] = out[m - j] * (down * math.exp(g * h * h * (2 * j + 1)))
    return out


def rbf_energy(step: Step, features: list[Series], shared: dict | None = None) -> Series:
    """P_i = ||Psi_i||^2 = sum_c exp(-2 |Z_i - c|^2 / b^2), factorised on a tensor grid; the
    Gaussians of a (feature, grid, width) are computed once for all steps through ``shared``."""
    g = -2.0 / step.width**2
    if step.grid is not None:
        shared = {} if shared is None else shared
        total: Series | None = None
        for zd, nodes in zip(features, step.grid, strict=True):
            key = (id(zd), nodes, g)
            if key not in shared:
                shared[key] = (zd, grid_gaussians(zd, nodes, g))  # zd kept: its id stays
            dim: Series = J.constant(0.0)
            for e in shared[key][1]:
                dim = dim + e
            total = dim if total is None else total * dim  # in this order: the memo order
        assert total is not None  # Z_i has at least one feature
        return total
    assert step.centres is not None  # no grid: explicit centres
    total = J.constant(0.0)
    for centre in step.centres:
        dist: Series = J.constant(0.0)
        for zd, c in zip(features, centre, strict=True):
            d = zd - c
            dist = dist + d * d
        total = total + J.exp(g * dist)
    return total


def rbf_norm(energy: Series) -> Series:
    """||Psi_i|| = sqrt(P_i) (section 2), 0 to every order where P_i is exactly 0: there every
    Gaussian has underflowed (a width far too narrow for its grid) and so has every derivative
    of P_i, where sqrt's series would divide 0 by 0. Exact wherever P_i is not 0."""
    live = J.step_const(lambda v: v != 0, energy)  # NaN passes: a non-finite input stays so
    return J.select(live, J.sqrt(J.select(live, energy, J.constant(1.0))), J.constant(0.0))


def robust_terms(step: Step, zeta: Series, theta: Series, energy: Series):
    """(r_i, phi_i) of the robust option (section 2)."""
    if step.robust == "young":
        c = 1.0 / (2.0 * step.a**2)
        return zeta * theta * energy * c, zeta * zeta * energy * c
    norm = rbf_norm(energy)
    if step.robust == "sign":
        return J.step_const(ca.sign, zeta) * theta * norm, J.fabs(zeta) * norm
    th = J.tanh(zeta * norm * (1.0 / step.eps))
    return theta * norm * th, zeta * norm * th


def dead_zone(z: Series, delta: float | None) -> Series | float:
    """D(z_i) = R((z_i^2 / delta_i^2 - 1) / 3) (section 4, sensor noise): 0 for |z_i| <= delta_i,
    1 for |z_i| >= 2 delta_i, C-infinity in z_i (R the ramp, on z_i^2: no |z_i|); 1 when off."""
    if delta is None:
        return 1.0
    return ramp(z * z * (1.0 / delta**2) - 1.0, 3.0)


def project(tau: Series, theta: Series, theta_max: float | None) -> Series:
    """Smooth projection of theta_i onto [0, theta_max] (contract section 8): an increasing
    update is scaled by 1 - R((theta - theta_max + w) / w), w = theta_max / 10 (R the ramp), so
    it fades out C-infinity over the top band; decreasing updates pass unchanged."""
    if theta_max is None:
        return tau
    band = PROJECTION_BAND * theta_max
    up = J.step_const(lambda v: v > 0, tau)
    return J.select(up, tau * (1.0 - ramp(theta - (theta_max - band), band)), tau)


def zeta_patch(chain: Chain, step: Step) -> tuple:
    """(switch, width) of the patch of S_p, S_q of zeta_i: the last step's traced numbers while
    it is derived (PatchSwitch), else 1 and derive.law.zeta_patch_width (None: unpatched)."""
    if isinstance(step.patch_eps, PatchSwitch):
        return step.patch_eps.on, step.patch_eps.width
    return 1.0, zeta_patch_width(chain, step)


class Terms:
    """nu_i, zeta_i and theta_i' of step i (section 2); one instance per derivation."""

    def __init__(self, chain: Chain, ts: Series) -> None:
        self.chain = chain
        self.mu_ramp = ramp(ts, chain.ramp)
        self.gaussians: dict = {}  # shared by the steps' RBF sums

    def step(self, inp: StepInput) -> StepTerms:
        """v_i = nu_i / m_i with m_i = d zeta_i / d z_i; sets theta_i' on ``inp.theta``."""
        ch, step = self.chain, inp.step
        N, i, z = ch.N, step.index, inp.z
        eps_s = ch.nonsingular_eps if step.patched else None  # S_p, S_q of theta_i
        on, eps_z = zeta_patch(ch, step)  # ... of zeta_i
        n_patch = N if step.patched or eps_z is not None else 0
        zeta = J.atanh(z * (1.0 / step.kb))
        m_inv = (step.kb**2 - z * z) * (1.0 / step.kb)
        features = [inp.xs[j] for j in range(min(i, ch.n))] + [inp.yd]
        r, phi = robust_terms(step, zeta, inp.theta, rbf_energy(step, features, self.gaussians))
        if i == 1:
            c: Series | float = 0.0
        else:
            zeta_prev, m_inv_prev = inp.prev
            if ch.coupling == "paper":
                c = zeta_prev
            else:
                assert inp.gbar is not None  # i > 1
                c = inp.gbar() * zeta_prev / m_inv_prev * (step.kb * tanh_ratio(zeta, N))
        nu = (
            -step.k * zeta
            - step.kp * spow(zeta, ch.p, eps_z, n_patch, on)
            - step.kq * spow(zeta, ch.q, eps_z, n_patch, on)
            - c
            - r
        )
        th = inp.theta
        tau = (step.mu * self.mu_ramp) * (
            dead_zone(z, step.dead_zone) * phi
            - step.rho_p * spow(th, ch.p, eps_s, n_patch)
            - step.rho_q * spow(th, ch.q, eps_s, n_patch)
        )
        th.rhs = project(tau, th, step.theta_max)
        # flow: compensated: r_i / m_i is what the robust term cancels, the estimate of the
        # model's error in x_i' (section 3)
        estimate = r * m_inv if ch.flow == "compensated" and i < N else None
        return StepTerms(nu * m_inv, zeta, (zeta, m_inv), estimate)
