"""The actuator limits of a chain (docs/control-law.md section 4, `actuator:` in docs/spec.md).

Plain arithmetic on floats, shared by the Python step semantics (the numpy reference's
controller and the CasADi-kernel driver); the generated C implements the same rules itself and
is compared against them. Each function returns the limited value and whether a limit was
active (then the step does not adapt: the anti-windup of section 4).
"""

from __future__ import annotations

from fxtgen.model.problem import Chain


def _clip(v: float, bound: float | None) -> float:
    return v if bound is None else min(max(v, -bound), bound)


def sampled_output(chain: Chain, command: float, last_u: float) -> tuple[float, bool]:
    """Modes affine/invert, one sample: |u| <= u_max and |u - last_u| <= u_rate h."""
    u = _clip(command, chain.u_max)
    if chain.u_rate is not None:
        step = chain.u_rate * chain.sample_time
        u = min(max(u, last_u - step), last_u + step)
    return u, u != command


def sampled_input_state(chain: Chain, u: float, v: float) -> tuple[float, bool]:
    """Under extend, one sample: u+ = u + h v with |v| <= u_rate, then |u+| <= u_max."""
    vl = _clip(v, chain.u_rate)
    free = u + chain.sample_time * vl
    nxt = _clip(free, chain.u_max)
    return nxt, vl != v or nxt != free


def continuous_output(chain: Chain, command: float) -> tuple[float, bool]:
    """Modes affine/invert, continuous time: |u| <= u_max (no rate limit)."""
    u = _clip(command, chain.u_max)
    return u, u != command


def continuous_input_rate(chain: Chain, u: float, v: float) -> tuple[float, bool]:
    """Under extend, continuous time: |v| <= u_rate, and v = 0 where u sits on a bound and v
    would push it out."""
    vl = _clip(v, chain.u_rate)
    if chain.u_max is not None and (
        (u >= chain.u_max and vl > 0) or (u <= -chain.u_max and vl < 0)
    ):
        vl = 0.0
    return vl, vl != v


def applied(chain: Chain, u: float) -> float:
    """The output under extend: the input state, within |u| <= u_max."""
    return _clip(u, chain.u_max)
