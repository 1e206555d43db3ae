"""Closed-loop simulation of the true plant with the derived controller (contract section 6).

``sampled``: the controller's discrete step semantics (docs/control-law.md section 4), the plant
integrated by RK4 over each sample with the input held. ``continuous``: plant and controller
states integrated together by RK4 (the ideal against which the sample time is judged).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from fxtgen import progress
from fxtgen.derive.law import Law
from fxtgen.derive.symbolic import to_sx
from fxtgen.errors import FxtError
from fxtgen.laws.fxt.gains import capped_rate, capped_update
from fxtgen.model import actuator
from fxtgen.model.problem import Chain
from fxtgen.model.status import (
    STATUS_CONSTRAINT,
    STATUS_NEWTON,
    STATUS_NONFINITE,
    STATUS_OK,
    STATUS_TEXT,
)
from fxtgen.model.trajectory import RunContext, Trajectory
from fxtgen.spec import limits


class LawController:
    """The controller of section 4 evaluated through the CasADi kernels (Python driver)."""

    def __init__(self, law: Law):
        self.law = law
        self.chain: Chain = law.chain
        self.reset()

    @property
    def warm_start(self) -> np.ndarray:
        """Newton's start: the last two solutions extrapolated, 2 a_k - a_(k-1) (as the C)."""
        return self.warm + (self.warm - self.warm_prev)

    def reset(self) -> None:
        ch = self.chain
        self.theta = np.array([s.theta0 for s in ch.steps])
        self.u_ext = ch.u0
        self.warm = np.array(ch.newton_start, dtype=float)  # Newton solutions of the last step
        self.warm_prev = self.warm.copy()  # .. of the step before (2 warm - warm_prev)
        self.filt = np.zeros(2 * (ch.N - 1) if ch.compensation == "filter" else 0)
        self.primed = False
        self.start = None  # smooth start (t0, c), captured by the first step with an output
        self.last_u = ch.u0 if ch.extended else 0.0
        self.status = STATUS_OK
        self.last: dict = {}

    def chain_state(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return np.append(x, self.u_ext) if self.chain.extended else x

    def evaluate(self, t: float, x, yd=None) -> dict:
        """Evaluate the law at (t, x) with the current internal states (priming the filter and
        capturing the smooth start until primed)."""
        if not self.primed and self.chain.outside_first(x):  # nothing anchored outside
            return {"status": STATUS_CONSTRAINT, "complete": False}
        X = self.chain_state(x)
        filt = self.filt
        start = self.start if self.primed else self.law.start_at(t, X)
        if self.chain.compensation == "filter" and not self.primed:
            first = self.law.evaluate(
                t, X, self.theta, yd=yd, filt=filt, warm=self.warm_start, start=start
            )
            if not first["complete"]:
                return first
            filt = np.zeros_like(filt)
            filt[0::2] = first["alpha"][:-1]
        ev = self.law.evaluate(
            t, X, self.theta, yd=yd, filt=filt, warm=self.warm_start, start=start
        )
        ev["filt"], ev["start"] = filt, start
        return ev

    @property
    def z(self) -> np.ndarray:
        return self.last["z"]

    @property
    def zeta(self) -> np.ndarray:
        return self.last["zeta"]

    def internal_state(self) -> np.ndarray:
        """The integrated internal states (theta[, u][, filter]) as one vector."""
        return np.concatenate([self.theta, [self.u_ext] if self.chain.extended else [], self.filt])

    def set_internal_state(self, values) -> None:
        v = np.asarray(values, dtype=float)
        N = self.chain.N
        self.theta = v[:N].copy()
        if self.chain.extended:
            self.u_ext = float(v[N])
        self.filt = v[N + (1 if self.chain.extended else 0) :].copy()

    def derivative(self, t: float, x, yd=None) -> tuple[np.ndarray, float]:
        """(d/dt of the internal states, applied input); updates only the warm starts."""
        ev = self.evaluate(t, x, yd)
        self.status, self.last = ev["status"], ev
        if not ev["complete"]:
            return np.zeros(0), self.last_u
        self.warm = self.warm_prev = ev["a"]  # no extrapolation between these calls
        ch = self.chain
        if not self.primed:
            self.filt, self.start, self.primed = ev["filt"], ev["start"], True
        if ch.extended:
            u = actuator.applied(ch, self.u_ext)
            rate, saturated = actuator.continuous_input_rate(ch, self.u_ext, ev["control"])
        else:
            u, saturated = actuator.continuous_output(ch, ev["control"])
        adapt = self.status == STATUS_OK and not saturated
        theta_dot = capped_rate(ch.steps, self.theta, ev["theta_dot"]) if adapt else np.zeros(ch.N)
        d = np.concatenate([theta_dot, [rate] if ch.extended else [], ev["filter_dot"]])
        return d, u

    def step(self, t: float, x, yd=None) -> float:
        """One sample: the applied input; internal states advanced by forward Euler."""
        ev: dict[str, Any] = (
            self.evaluate(t, x, yd)
            if np.all(np.isfinite(x)) and math.isfinite(t)
            else {"status": STATUS_NONFINITE, "complete": False}
        )
        self.status = ev["status"]
        self.last = ev
        if not ev["complete"]:
            return self.last_u
        ch, h = self.chain, self.chain.sample_time
        if ch.extended:
            u = actuator.applied(ch, self.u_ext)
            self.u_ext, saturated = actuator.sampled_input_state(ch, self.u_ext, ev["control"])
        else:
            u, saturated = actuator.sampled_output(ch, ev["control"], self.last_u)
        if self.status == STATUS_OK and not saturated:  # anti-windup; the fallback holds theta
            self.theta = capped_update(ch.steps, self.theta, h * ev["theta_dot"])
        self.filt = ev["filt"] + h * ev["filter_dot"]
        self.warm_prev, self.warm = self.warm, ev["a"]
        self.primed, self.start = True, ev["start"]
        self.last_u = u
        return u


def newton_failure(law: Law, ctrl, t: float, x) -> str | None:
    """Why ``ctrl`` (a :class:`LawController` or the generated C's binding, its states as they
    were before the failing sample: a fault leaves them untouched) fails Newton at (t, x): the
    first failing implicit step, from where, why (:meth:`fxtgen.derive.law.Law.newton_failure`).
    None where that cannot be told (a controller without these states, or no failure)."""
    ch = law.chain
    try:
        X = np.asarray(x, dtype=float)
        if ch.extended:
            X = np.append(X, float(ctrl.u_ext))
        warm = np.asarray(ctrl.warm, dtype=float)
        warm = warm + (warm - np.asarray(ctrl.warm_prev, dtype=float))
        filt = getattr(ctrl, "filt", None) if ch.compensation == "filter" else None
        start = getattr(ctrl, "start", None)
        if start is None and law.start is not None:
            start = law.start_at(t, X)
        with np.errstate(all="ignore"):
            found = law.newton_failure(law.state_vector(t, X, ctrl.theta, None, filt, start), warm)
    except AttributeError:  # a controller that does not expose its states
        return None
    return None if found is None else found.text


def plant_rhs(chain: Chain) -> ca.Function:
    """The true plant's right-hand side (t, x, u) -> x'."""
    x = ca.SX.sym("x", chain.n)
    u = ca.SX.sym("u")
    t = ca.SX.sym("t")
    env = {name: x[j] for j, name in enumerate(chain.plant_states)}
    env.update({chain.input: u, "t": t})
    return ca.Function("plant", [t, x, u], [ca.vertcat(*[to_sx(f, env) for f in chain.plant])])


def plant_rk4(chain: Chain, h: float | None = None, substeps: int = 1) -> ca.Function:
    """``substeps`` RK4 steps of the true plant over h with the input held: (t, x, u) -> x+,
    or (t, x, u, h) -> x+ when ``h`` is None (the step size a run-time input)."""
    f = plant_rhs(chain)
    x0 = ca.SX.sym("x", chain.n)
    u = ca.SX.sym("u")
    t0 = ca.SX.sym("t")
    args = [t0, x0, u]
    step: ca.SX | float
    if h is None:
        step = ca.SX.sym("h")
        args.append(step)
    else:
        step = h
    x, d = x0, step / substeps
    for j in range(substeps):
        t = t0 + j * d
        k1 = f(t, x, u)
        k2 = f(t + d / 2, x + d / 2 * k1, u)
        k3 = f(t + d / 2, x + d / 2 * k2, u)
        k4 = f(t + d, x + d * k3, u)
        x = x + d / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("plant_rk4", args, [x])


def buffered(fn: ca.Function):
    """``fn`` (scalar/vector inputs, one vector output) as a plain Python callable through
    CasADi's buffer interface: ~2 us per call instead of ~60 us for ``fn(...)``."""
    args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
    res = np.zeros(fn.nnz_out(0))
    buf, trigger = fn.buffer()
    for i, a in enumerate(args):
        # the stub's size argument is the buffer typemap's own (a size given is refused)
        buf.set_arg(i, memoryview(a))  # type: ignore[call-arg, arg-type]
    buf.set_res(0, memoryview(res))  # type: ignore[call-arg, arg-type]
    keep = (fn, buf, trigger)  # the buffer points into these arrays: keep all alive

    def call(*values) -> np.ndarray:
        for a, v in zip(args, values, strict=True):
            a[:] = v
        keep[2]()
        return res.copy()

    return call


def yd_value(chain: Chain) -> ca.Function:
    """y_d(t) of a chain with a reference (not `reference: input`)."""
    if chain.reference is None:
        raise ValueError("the chain has `reference: input`: no y_d(t) to evaluate")
    t = ca.SX.sym("t")
    return ca.Function("yd", [t], [to_sx(chain.fold(chain.reference), {"t": t})])


@dataclass(frozen=True)
class Conditions:
    """How a sampled loop departs from the ideal one (the robustness battery, docs/robustness.md).

    ``noise``: sensor noise, standard deviation per plant state (absolute), drawn from a
    generator seeded with ``seed``; the controller sees x + noise, the plant keeps x.
    ``u_limit``: the applied input is clipped to [-u_limit, u_limit]. ``substeps``: RK4 steps
    of the plant per sample. ``hold``: on a controller fault keep going with the output the
    controller returns (its last good u, as the generated C does) instead of stopping.
    ``escape``: stop (diverged) once some |x_j| exceeds escape[j].
    """

    noise: tuple[float, ...] | None = None
    seed: int = 0
    u_limit: float | None = None
    substeps: int = 1
    hold: bool = False
    escape: tuple[float, ...] | None = None


IDEAL = Conditions()


def sample_count(chain: Chain, t_final: float) -> int:
    """Samples after t = 0 of a closed loop over ``t_final`` (at least 1, at most
    :data:`limits.SAMPLES`), or FxtError."""
    steps = round(t_final / chain.sample_time) if math.isfinite(t_final) and t_final > 0 else 0
    if not 1 <= steps <= limits.SAMPLES:
        raise FxtError(
            f"a closed loop over {t_final:g} s with sample time "
            f"{chain.sample_time:g} s has {steps:g} samples; it needs 1.."
            f"{limits.SAMPLES:g} (docs/spec.md, Limits)"
        )
    return int(steps)


def simulate(
    law: Law,
    t_final: float | None = None,
    mode: str = "sampled",
    bounds: dict[str, float] | None = None,
    controller=None,
    conditions: Conditions = IDEAL,
) -> Trajectory:
    """Run the closed loop of the true plant from the spec's initial state.

    ``controller`` is anything with the step/derivative protocol of :class:`LawController`
    (the generated C binding has it too); default: the CasADi kernels. Stops early, keeping
    what it has, on a fault (unless ``conditions.hold``) or a non-finite or escaped plant
    state. ``conditions`` apply to the sampled mode only. One loop on purpose: the sampled
    and continuous modes, the conditions (noise, delay, saturation, plant substeps) and the
    recording share every sample's state, so the loop reads top to bottom as one sample.
    """
    ch = law.chain
    if ch.reference is None:
        raise FxtError(
            "simulation needs a reference expression (`reference: input` "
            "supplies y_d only at run time)"
        )
    if mode == "continuous" and conditions != IDEAL:
        raise ValueError("conditions apply to the sampled loop only")
    cond = conditions
    ctrl = controller if controller is not None else LawController(law)
    ctrl.reset()
    h = ch.sample_time
    steps = sample_count(ch, t_final if t_final is not None else ch.t_final)
    rk4 = buffered(plant_rk4(ch, h, cond.substeps))
    plant_f = plant_rhs(ch)
    times = np.arange(steps + 1) * h
    yd = np.asarray(yd_value(ch).map(steps + 1)(times), dtype=float).ravel()
    noise = (
        np.random.default_rng(cond.seed).standard_normal((steps + 1, ch.n))
        * np.asarray(cond.noise, dtype=float)
        if cond.noise is not None
        else None
    )
    escape = np.asarray(
        cond.escape if cond.escape is not None else np.finfo(float).max, dtype=float
    )  # |x| <= escape fails for inf and NaN
    rows: list[tuple] = []
    x = np.array(ch.initial_state, dtype=float)
    message = None
    for k in progress.bar(range(steps + 1), f"simulate {ch.name}", unit="sample"):
        t = float(times[k])
        theta_k = np.array(ctrl.theta, dtype=float)
        if mode == "continuous":
            _, u = ctrl.derivative(t, x)
        else:
            u = ctrl.step(t, x if noise is None else x + noise[k])
        if (
            ctrl.status == STATUS_CONSTRAINT
            and ch.fallback is not None
            and mode == "sampled"
            and not cond.hold
        ):
            if message is None:  # the fallback output keeps the loop going (section 8)
                message = (
                    f"constraint violated at t = {t:.4f} s ({_violation(ch, ctrl.z)}): "
                    f"fallback output while outside"
                )
        elif ctrl.status != STATUS_OK and not (cond.hold and mode == "sampled"):
            message = f"stopped at t = {t:.4f} s: {STATUS_TEXT[ctrl.status]}"
            if ctrl.status == STATUS_CONSTRAINT:
                message += f" ({_violation(ch, ctrl.z)})"
            if ctrl.status == STATUS_NEWTON and (text := newton_failure(law, ctrl, t, x)):
                message += f" ({text})"
            break
        if cond.u_limit is not None:
            u = min(max(u, -cond.u_limit), cond.u_limit)
        rows.append((t, x, u, yd[k], np.array(ctrl.z), np.array(ctrl.zeta), theta_k, ctrl.status))
        if k == steps:
            break
        if mode == "continuous":
            x = _continuous_advance(ctrl, plant_f, t, x, h)
        else:
            x = rk4(t, x, u)
        if not (np.abs(x) <= escape).all():  # also False for NaN
            message = f"stopped at t = {t + h:.4f} s: " + _escaped(ch, x, escape)
            break
    cols: list[tuple] = list(zip(*rows, strict=True)) if rows else [()] * 8
    N, n = ch.N, ch.n
    return Trajectory(
        box={k: (v[0], v[1]) for k, v in ch.box.items() if k in ch.plant_states},
        name=ch.name,
        state_names=ch.plant_states,
        t=np.array(cols[0]),
        x=np.array(cols[1]).reshape(-1, n),
        u=np.array(cols[2]),
        yd=np.array(cols[3]),
        z=np.array(cols[4]).reshape(-1, N),
        zeta=np.array(cols[5]).reshape(-1, N),
        theta=np.array(cols[6]).reshape(-1, N),
        kb=np.array([s.kb for s in ch.steps]),
        settle_eps=ch.nonsingular_eps or 0.05,
        bounds=dict(bounds or {}),
        message=message,
        status=np.array(cols[7], dtype=int),
        context=run_context(ch),
    )


def run_context(ch: Chain) -> RunContext:
    """What the figures say about a run of ``ch``: the law, the plant simulated (the nominal
    model when the chain's plant is its model: ``--nominal``, or a spec without `plant:`),
    the spec's units, the smooth start, the caps of theta_i (the smaller of `gains: auto`'s
    clip and `theta_max`) and `actuator.max`."""
    caps = tuple(
        min(math.inf if v is None else v for v in (s.theta_cap, s.theta_max)) for s in ch.steps
    )
    return RunContext(
        law=ch.law,
        plant="nominal model" if ch.plant == ch.nominal else "true plant",
        units=dict(ch.units),
        input=ch.input,
        transition=ch.transition,
        theta_cap=caps,
        u_max=ch.u_max,
    )


def _violation(ch: Chain, z) -> str:
    """Which |z_i| >= kb_i (eq. 4), from the controller's z of this sample, if it has them."""
    z = np.asarray(z, dtype=float).ravel()
    kb = np.array([s.kb for s in ch.steps])
    over = np.flatnonzero(~(np.abs(z) < kb)) if z.size == kb.size else np.zeros(0, int)
    if over.size == 0:
        return "z_i not reported by the controller"
    i = int(over[0])
    return (
        f"step {i + 1} ({ch.steps[i].state}): |z_{i + 1}| = {abs(z[i]):.6g} >= kb_{i + 1} = "
        f"{kb[i]:.6g}"
    )


def _escaped(ch: Chain, x: np.ndarray, escape: np.ndarray) -> str:
    if not np.all(np.isfinite(x)):
        return "the plant state became non-finite"
    j = int(np.argmax(np.abs(x) > escape))
    return f"diverged, |{ch.plant_states[j]}| > {escape[j]:.4g}"


def _continuous_advance(ctrl, plant_f: ca.Function, t: float, x, h: float) -> np.ndarray:
    """One RK4 step of (plant, controller internal states) together."""
    n = x.size

    def rhs(tt, w):
        ctrl.set_internal_state(w[n:])
        d, u = ctrl.derivative(tt, w[:n])
        if ctrl.status != STATUS_OK:
            raise FloatingPointError
        return np.concatenate([np.asarray(plant_f(tt, w[:n], u), dtype=float).ravel(), d])

    w0 = np.concatenate([x, ctrl.internal_state()])
    try:
        k1 = rhs(t, w0)
        k2 = rhs(t + h / 2, w0 + h / 2 * k1)
        k3 = rhs(t + h / 2, w0 + h / 2 * k2)
        k4 = rhs(t + h, w0 + h * k3)
    except FloatingPointError:
        ctrl.set_internal_state(w0[n:])
        return np.full(n, np.nan)
    w1 = w0 + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    ctrl.set_internal_state(w1[n:])
    return w1[:n]
