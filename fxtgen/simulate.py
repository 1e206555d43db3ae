"""Closed-loop simulation of the true plant with the derived controller (contract section 6).

``sampled``: the controller's discrete step semantics (docs/control-law.md section 4), the plant
integrated by RK4 over each sample with the input held. ``continuous``: plant and controller
states integrated together by RK4 (the ideal against which the sample time is judged).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .law import STATUS_CONSTRAINT, STATUS_NONFINITE, STATUS_OK, Law
from .problem import Chain
from .symbolic import to_sx
from .trajectory import Trajectory

STATUS_TEXT = {STATUS_NONFINITE: "non-finite state", STATUS_CONSTRAINT:
               "state constraint |z_i| < kb_i violated", 3: "Newton solve failed"}


class LawController:
    """The controller of section 4 evaluated through the CasADi kernels (Python driver)."""

    def __init__(self, law: Law):
        self.law = law
        self.chain: Chain = law.chain
        self.reset()

    def reset(self) -> None:
        ch = self.chain
        self.theta = np.array([s.theta0 for s in ch.steps])
        self.u_ext = ch.u0
        self.warm = np.zeros(self.law.na)
        self.filt = np.zeros(2 * (ch.N - 1) if ch.compensation == "filter" else 0)
        self.primed = False
        self.last_u = ch.u0 if ch.extended else 0.0
        self.status = STATUS_OK
        self.last: dict = {}

    def chain_state(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return np.append(x, self.u_ext) if self.chain.extended else x

    def evaluate(self, t: float, x, yd=None) -> dict:
        """Evaluate the law at (t, x) with the current internal states (priming the filter)."""
        X = self.chain_state(x)
        filt = self.filt
        if self.chain.compensation == "filter" and not self.primed:
            first = self.law.evaluate(t, X, self.theta, yd=yd, filt=filt, warm=self.warm)
            if first["status"] != STATUS_OK:
                return first
            filt = np.zeros_like(filt)
            filt[0::2] = first["alpha"][:-1]
        ev = self.law.evaluate(t, X, self.theta, yd=yd, filt=filt, warm=self.warm)
        ev["filt"] = filt
        return ev

    def step(self, t: float, x, yd=None) -> float:
        """One sample: the applied input; internal states advanced by forward Euler."""
        ev = self.evaluate(t, x, yd) if np.all(np.isfinite(x)) and math.isfinite(t) else {
            "status": STATUS_NONFINITE}
        self.status = ev["status"]
        self.last = ev
        if self.status != STATUS_OK:
            return self.last_u
        h = self.chain.sample_time
        if self.chain.extended:
            u = self.u_ext
            self.u_ext += h * ev["control"]
        else:
            u = ev["control"]
        self.theta = self.theta + h * ev["theta_dot"]
        self.filt = ev["filt"] + h * ev["filter_dot"]
        self.warm = ev["a"]
        self.primed = True
        self.last_u = u
        return u


def plant_rhs(chain: Chain) -> ca.Function:
    """The true plant's right-hand side (t, x, u) -> x'."""
    x = ca.SX.sym("x", chain.n)
    u = ca.SX.sym("u")
    t = ca.SX.sym("t")
    env = {name: x[j] for j, name in enumerate(chain.plant_states)}
    env.update({chain.input: u, "t": t})
    return ca.Function("plant", [t, x, u], [ca.vertcat(*[to_sx(f, env) for f in chain.plant])])


def plant_rk4(chain: Chain, h: float) -> ca.Function:
    """One RK4 step of the true plant over h with the input held: (t, x, u) -> x+."""
    f = plant_rhs(chain)
    x = ca.SX.sym("x", chain.n)
    u = ca.SX.sym("u")
    t = ca.SX.sym("t")
    k1 = f(t, x, u)
    k2 = f(t + h / 2, x + h / 2 * k1, u)
    k3 = f(t + h / 2, x + h / 2 * k2, u)
    k4 = f(t + h, x + h * k3, u)
    return ca.Function("plant_rk4", [t, x, u], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])


def yd_value(chain: Chain) -> ca.Function:
    t = ca.SX.sym("t")
    return ca.Function("yd", [t], [to_sx(chain.reference, {"t": t})])


def simulate(law: Law, t_final: float | None = None, mode: str = "sampled",
             bounds: dict[str, float] | None = None) -> Trajectory:
    """Run the closed loop from the spec's initial state; stops early on a fault."""
    ch = law.chain
    if ch.reference is None:
        raise ValueError("simulation needs a reference expression (`reference: input` "
                         "supplies y_d only at run time)")
    h = ch.sample_time
    steps = int(round((t_final if t_final is not None else ch.t_final) / h))
    rk4 = plant_rk4(ch, h)
    plant_f = plant_rhs(ch)
    ydf = yd_value(ch)
    ctrl = LawController(law)
    N, n = ch.N, ch.n
    T = np.zeros(steps + 1)
    Xs = np.zeros((steps + 1, n))
    U = np.zeros(steps + 1)
    YD = np.zeros(steps + 1)
    Z = np.zeros((steps + 1, N))
    ZE = np.zeros((steps + 1, N))
    TH = np.zeros((steps + 1, N))
    x = np.array(ch.initial_state, dtype=float)
    message = None
    k_end = steps
    for k in range(steps + 1):
        t = k * h
        theta_k = ctrl.theta.copy()
        if mode == "continuous":
            u = _continuous_input(ctrl, t, x)
        else:
            u = ctrl.step(t, x)
        if ctrl.status != STATUS_OK:
            message = f"stopped at t = {t:.4f} s: {STATUS_TEXT[ctrl.status]}"
            k_end = k - 1
            break
        T[k], Xs[k], U[k], YD[k] = t, x, u, float(ydf(t))
        Z[k], ZE[k], TH[k] = ctrl.last["z"], ctrl.last["zeta"], theta_k
        if k == steps:
            break
        if mode == "continuous":
            x = _continuous_advance(ctrl, plant_f, t, x, h)
        else:
            x = np.asarray(rk4(t, x, u), dtype=float).ravel()
        if not np.all(np.isfinite(x)):
            message = f"stopped at t = {t + h:.4f} s: the plant state became non-finite"
            k_end = k
            break
    sl = slice(0, k_end + 1)
    return Trajectory(name=ch.name, state_names=ch.plant_states, t=T[sl], x=Xs[sl], u=U[sl],
                      yd=YD[sl], z=Z[sl], zeta=ZE[sl], theta=TH[sl],
                      kb=np.array([s.kb for s in ch.steps]),
                      settle_eps=ch.nonsingular_eps or 0.05, bounds=dict(bounds or {}),
                      message=message)


def _continuous_input(ctrl: LawController, t: float, x) -> float:
    ev = ctrl.evaluate(t, x)
    ctrl.status, ctrl.last = ev["status"], ev
    if ev["status"] != STATUS_OK:
        return ctrl.last_u
    ctrl.warm, ctrl.filt, ctrl.primed = ev["a"], ev["filt"], True
    return ctrl.u_ext if ctrl.chain.extended else ev["control"]


def _continuous_advance(ctrl: LawController, plant_f: ca.Function, t: float, x, h: float):
    """RK4 on (plant, theta, u, filter) jointly."""
    ch = ctrl.chain

    def rhs(tt, z):
        xx, th = z[:ch.n], z[ch.n:ch.n + ch.N]
        rest = z[ch.n + ch.N:]
        u_ext = rest[0] if ch.extended else 0.0
        filt = rest[1:] if ch.extended else rest
        X = np.append(xx, u_ext) if ch.extended else xx
        ev = ctrl.law.evaluate(tt, X, th, filt=filt if filt.size else None, warm=ctrl.warm)
        if ev["status"] != STATUS_OK:
            raise FloatingPointError(STATUS_TEXT[ev["status"]])
        ctrl.warm = ev["a"]
        u = u_ext if ch.extended else ev["control"]
        parts = [np.asarray(plant_f(tt, xx, u)).ravel(), ev["theta_dot"]]
        if ch.extended:
            parts.append([ev["control"]])
        parts.append(ev["filter_dot"])
        return np.concatenate(parts)

    z0 = np.concatenate([x, ctrl.theta, [ctrl.u_ext] if ch.extended else [], ctrl.filt])
    try:
        k1 = rhs(t, z0)
        k2 = rhs(t + h / 2, z0 + h / 2 * k1)
        k3 = rhs(t + h / 2, z0 + h / 2 * k2)
        k4 = rhs(t + h, z0 + h * k3)
    except FloatingPointError:
        return np.full_like(x, np.nan)
    z1 = z0 + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    ctrl.theta = z1[ch.n:ch.n + ch.N]
    rest = z1[ch.n + ch.N:]
    if ch.extended:
        ctrl.u_ext, rest = rest[0], rest[1:]
    ctrl.filt = rest
    return z1[:ch.n]
