"""The reference path of a chain (docs/control-law.md section 2): the plant with every z_i = 0
and theta = 0, x_1 = y_r and x_i = alpha_{i-1} in turn, and the input it needs; and the smooth
start of the spec's own x(0) that the path starts from."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from fxtgen.model.problem import Chain


def with_spec_start(chain: Chain) -> Chain:
    """``chain`` with the smooth start of its own x(0) at t0 = 0 (the start `check` judges and
    point evaluations use by default)."""
    from fxtgen.reference import Reference

    if chain.start_order == 0:
        return chain
    X0 = np.array(chain.initial_state + ((chain.u0,) if chain.extended else ()), dtype=float)
    with np.errstate(all="ignore"):
        start = Reference(chain).start_at(0.0, X0)
    assert start is not None  # the chain has a smooth start (start_order > 0)
    return replace(chain, transition_offset=tuple(float(c) for c in start[1:]))


def steady_state_need(law, count: int = 401, t_end: float | None = None) -> float | None:
    """max |u| the plant needs to follow the chain's reference exactly (every z_i = 0, theta =
    0) over [0, t_end] (default t_final), along :func:`steady_state_path` (u = alpha_N, the
    state X_N = alpha_{N-1} under extend). None where that path is not defined."""
    profile = need_profile(law, count, t_end)
    return None if profile is None else float(profile[1].max())


def need_profile(
    law, count: int = 401, t_end: float | None = None
) -> tuple[np.ndarray, np.ndarray] | None:
    """(times, |u| needed at each) of :func:`steady_state_need`; None where it is not defined."""
    times = need_times(law, count, t_end)
    path = steady_state_path(law, times)
    if path is None:
        return None
    need = [abs(X[-1] if law.chain.extended else control) for X, control in path]
    return times, np.array(need, dtype=float)


def need_times(law, count: int = 401, t_end: float | None = None) -> np.ndarray:
    """The times :func:`steady_state_need` evaluates: ``count`` over [0, t_end] (t_final)."""
    return np.linspace(0.0, law.chain.t_final if t_end is None else t_end, count)


def steady_state_path(law, times) -> list[tuple[np.ndarray, float]] | None:
    """(X, control) at each t of ``times`` along the chain's reference with every z_i = 0 and
    theta = 0: X_1 = y_r, X_i = alpha_{i-1} in turn, control = alpha_N; y_r the smooth start's
    blend from the spec's x(0). None where that is not defined (`reference: input`,
    compensation other than `model`: alpha_{i-1}' then is not the exact derivative; a point
    where some alpha_i is not: :func:`path_failure` says which and why)."""
    path, _ = _walk(law, times)
    return path


def path_failure(law, times) -> str | None:
    """Why :func:`steady_state_path` at ``times`` is not defined: where along the reference
    the first alpha_i fails (its Newton step's own diagnosis, or the value that is not
    finite); None where it is defined or the chain has no such path."""
    return _walk(law, times)[1]


def _walk(law, times) -> tuple[list[tuple[np.ndarray, float]] | None, str | None]:
    """The path of :func:`steady_state_path` and, where it stops, why (:func:`path_failure`)."""
    from fxtgen.reference import Reference

    ch = law.chain
    if ch.reference is None or ch.compensation != "model":
        return None, None
    ref = Reference(ch)
    theta = np.zeros(ch.N)
    warm = np.array(ch.newton_start, dtype=float)  # then each point's solutions, as at run time
    path = []
    for t in times:
        X = np.zeros(ch.N)
        X[0] = ref.yd_derivatives(float(t))[0]
        for i in range(2, ch.N + 2):
            before = warm.copy()
            alpha = law.alpha_before(float(t), X, theta, None, None, i, warm=warm)
            if alpha is None:
                return None, _failure(law, float(t), X, i, before)
            if i <= ch.N:
                X[i - 1] = alpha
        path.append((X, alpha))
    return path, None


def _failure(law, t: float, X: np.ndarray, i: int, warm: np.ndarray) -> str:
    """One line on why alpha_(i-1) is not defined at (t, X) of the reference path."""
    ch = law.chain
    known = ", ".join(f"{n} = {v:.4g}" for n, v in zip(ch.chain_states[: i - 1], X, strict=False))
    where = f"along the reference at t = {t:.4g} s ({known}, every z_j = 0)"
    with np.errstate(all="ignore"):
        newton = law.newton_failure(law.state_vector(t, X, np.zeros(ch.N), None, None), warm)
    if newton is not None and newton.step < i:
        return f"{where}: {newton.text}"
    name = "the control u" if i == ch.N + 1 else f"alpha_{i - 1}"
    return (
        f"{where}: {name} is not finite (the law's terms at a point where f_1..f_{i - 1} are "
        "finite: see check's warnings on the RBF width, nn.width)"
    )


def input_limit(chain: Chain) -> float | None:
    """The |u| the law must stay within: actuator.max, else the box of u, else None."""
    if chain.u_max is not None:
        return chain.u_max
    if chain.input in chain.box:
        return max(abs(v) for v in chain.box[chain.input])
    return None
