"""Plant analysis: from a :class:`Spec` to a resolved :class:`Chain` (contract section 1).

Checks (A1) pure-feedback structure, (A2) controllability on the operating box, (A3)
smoothness of what gets differentiated, the gain ranges, the robust option, the feasibility
of the initial state (|z_i(0)| < kb_i, with ``kb: auto``), and computes both settling-time
bounds (section 5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from fxtgen import progress
from fxtgen.analysis import constraints
from fxtgen.analysis import definedness as domain
from fxtgen.derive.law import Law, ParametricLaw, derive_parametric, numeric
from fxtgen.derive.symbolic import to_sx
from fxtgen.errors import SpecError
from fxtgen.laws import FAMILIES
from fxtgen.laws.fxt.gains import auto_k, auto_steps, coupling_rates
from fxtgen.model import scale, tunable
from fxtgen.model.expr import NONSMOOTH, Expr, Num, Var, calls, names, substitute
from fxtgen.model.problem import PER_STEP_KEYS, Budget, Chain, Spec, Step, Where
from fxtgen.model.scale import DEFAULT_INPUT_RANGE
from fxtgen.model.tunable import Tunable
from fxtgen.spec import limits

#: `gains: auto`: the reference path's points for the coupling rates, and the one-point
#: test's margin (docs/spec.md)
PATH_POINTS = 41
#: points of the reference path over [0, t_final] that `constraints:` intervals are sized on
CONSTRAINT_POINTS = 401
AUTO_GATE = 4.0
G_MIN = 1e-6  # |g_i| below this share of its largest |g_i| on the box: controllability lost
BOX_SAMPLES = 4096
WIDTH_WIDTHS = 10.0  # an RBF width beyond this many box widths of a feature: warned as flat
KB_WIDTHS = 100.0  # kb_i beyond this many box widths of x_i: warned as meaningless
#: the default loop-gain budget's sensor resolution: the box of each state at this many bits
DEFAULT_BITS = 16
#: the patch width that sizes the fixed-time terms' slope at rest under `nonsingular: none`
PATCH_DEFAULT = 0.05


@dataclass
class Analysis:
    """What `fxtgen check` reports."""

    chain: Chain
    slopes: list[tuple[float, float]]  # (min, max) of g_i over the sampled box
    z0: np.ndarray  # z_i(0) at the initial state
    bounds: dict[str, float]  # settling-time bounds (section 5); {} for an
    #                                           asymptotic law family (blf)
    law: Law  # the derived kernels of ``chain``
    warnings: list[str] = field(default_factory=list)
    transition: str = ""  # how `transition: auto` chose T ("": not auto)
    constraints: list[str] = field(default_factory=list)  # what `constraints:` became, why


def _where(spec: Spec, key: str) -> Where:
    return spec.where.get(key, Where(spec.source, key=key))


def inline_parameters(e: Expr, params: dict[str, float]) -> Expr:
    """``e`` with every parameter name replaced by its value (the model's or the true plant's)."""
    return substitute(e, {k: Num(float(v)) for k, v in params.items()})


def settling_bounds(p: float, q: float, kp: float, kq: float, n_steps: int) -> dict[str, float]:
    """T_max of the paper (eq. 63) and of the exact-coupling Lyapunov function (section 5)."""
    paper = 2 ** ((3 - p) / 2) / (kp * (1 - p)) + 2 / (kq * (q - 1))
    exact = 2 ** ((1 - p) / 2) / (kp * (1 - p)) + n_steps ** ((q - 1) / 2) * 2 ** ((1 - q) / 2) / (
        kq * (q - 1)
    )
    return {"paper": paper, "exact": exact}


def _open_loop_rates(sx: list[ca.SX], syms: dict[str, ca.SX], states: list[str]) -> list[float]:
    """|d f_i / d x_i| of the model where it is a constant (a linear time constant of step i,
    such as R/L of a current loop), else 0 (i = 1..n): the floor of k_i under `k_rate`
    (docs/control-law.md section 6)."""
    rates = []
    for f, s in zip(sx, states, strict=True):
        d = ca.jacobian(f, syms[s])
        rates.append(abs(float(ca.evalf(d))) if d.is_constant() else 0.0)
    return rates


def _per_step(spec: Spec, key: str, n_steps: int) -> list:
    value = getattr(spec.controller, key)
    if isinstance(value, (list, tuple)):
        if len(value) != n_steps:
            raise SpecError(
                _where(spec, f"controller.{key}"),
                f"{len(value)} values given but the chain has N = {n_steps} steps "
                f"(give one value, or exactly {n_steps})",
            )
        return list(value)
    return [value] * n_steps


def _sample_box(lo: np.ndarray, hi: np.ndarray, count: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    pts = lo + (hi - lo) * rng.random((count, lo.size))
    corners = np.array(np.meshgrid(*[[a, b] for a, b in zip(lo, hi, strict=True)]))
    return np.vstack([pts, corners.reshape(lo.size, -1).T])


def analyze(spec: Spec) -> Analysis:
    """Resolve ``spec`` into a chain, checking everything the contract asks for."""
    ctl = spec.controller
    states, u = list(spec.states), spec.input
    n = len(states)
    nominal = [inline_parameters(f, spec.parameters) for f in spec.dynamics]
    plant_params = {**spec.parameters, **spec.plant_parameters}
    plant = [inline_parameters(f, plant_params) for f in (spec.plant or spec.dynamics)]
    warnings: list[str] = []

    # (A1) structure ------------------------------------------------------------------------
    for i, f in enumerate(nominal, start=1):
        allowed = set(states[: i + 1]) | ({u} if i == n else set())
        bad = sorted(names(f) - allowed)
        if bad:
            raise SpecError(
                _where(spec, f"dynamics.{states[i - 1]}"),
                f"f_{i} depends on {', '.join(bad)}; in pure-feedback form "
                f"d{states[i - 1]}/dt may depend only on "
                f"{', '.join(states[: i + 1] + ([u] if i == n else []))}",
            )
    # (A0) where the model is defined: the parsed trees on the whole box, and at x(0)
    u_max = spec.actuator.max
    spec_box = dict(spec.box)
    if u not in spec_box and u_max is not None:  # the input's box follows its limit
        spec_box[u] = (-float(u_max), float(u_max))
    box = {s: spec_box[s] for s in states} | {u: spec_box.get(u, DEFAULT_INPUT_RANGE)}
    x0 = dict(zip(states, spec.initial_state, strict=True)) | {u: float(ctl.u0)}
    for j, s in enumerate(states):
        lo, hi = box[s]
        if not lo <= x0[s] <= hi:
            warnings.append(
                f"{_where(spec, f'initial_state[{j + 1}]')}: x(0) has {s} = "
                f"{x0[s]:g}, outside its box [{lo:g}, {hi:g}]: the checks on the box "
                "do not cover where the loop starts"
            )
    env = domain.box_points(box, x0)
    domain.check_model(
        [
            (_where(spec, f"dynamics.{s}"), f"f_{i}", f)
            for i, (s, f) in enumerate(zip(states, nominal, strict=True), 1)
        ],
        env,
    )
    if spec.plant is not None:
        env["t"] = np.linspace(0.0, float(spec.simulation.t_final), env[u].size)
        domain.check_model(
            [
                (
                    _where(spec, f"plant.{s}" if f"plant.{s}" in spec.where else "plant"),
                    f"the true plant's f_{i}",
                    f,
                )
                for i, (s, f) in enumerate(zip(states, plant, strict=True), 1)
            ],
            env,
        )
    syms = {name: ca.SX.sym(name) for name in states + [u]}
    sx = [to_sx(f, syms) for f in nominal]
    nexts = states[1:] + [u]
    affine = [
        not ca.depends_on(ca.jacobian(f, syms[nx]), syms[nx])
        for f, nx in zip(sx, nexts, strict=True)
    ]

    mode = ctl.input_mode
    if mode == "auto":
        mode = "affine" if affine[-1] else "extend"
    chain_states = tuple(states + ([u] if mode == "extend" else []))
    N = len(chain_states)

    # (A2) controllability on the box ---------------------------------------------------------
    ranges = [spec_box[s] for s in states] + [spec_box.get(u, DEFAULT_INPUT_RANGE)]
    slopes: list[tuple[float, float]] = []
    for i, (f_sx, nx) in enumerate(zip(sx, nexts, strict=True), start=1):
        g = ca.jacobian(f_sx, syms[nx])
        key = f"dynamics.{states[i - 1]}"
        if g.is_zero():
            raise SpecError(
                _where(spec, key),
                f"g_{i} = d f_{i}/d {nx} is identically zero: "
                f"{nx} does not enter d{states[i - 1]}/dt, so the chain breaks",
            )
        args = states[:i] + [nx]
        arg_box = np.array([ranges[states.index(a)] if a in states else ranges[-1] for a in args])
        pts = _sample_box(arg_box[:, 0], arg_box[:, 1], BOX_SAMPLES)
        gf = ca.Function("g", [ca.vertcat(*[syms[a] for a in args])], [g])
        vals = np.asarray(gf.map(pts.shape[0])(pts.T)).ravel()
        lo_k, hi_k = int(np.argmin(vals)), int(np.argmax(vals))

        def at(k: int, args=args, pts=pts) -> str:
            return "(" + ", ".join(f"{a}={v:.3g}" for a, v in zip(args, pts[k], strict=True)) + ")"

        if not np.all(np.isfinite(vals)):
            k = int(np.argmax(~np.isfinite(vals)))
            raise SpecError(_where(spec, key), f"g_{i} = d f_{i}/d {nx} is not finite at {at(k)}")
        if vals[lo_k] < 0 < vals[hi_k]:
            raise SpecError(
                _where(spec, key),
                f"g_{i} = d f_{i}/d {nx} changes sign on the box: {vals[lo_k]:.3g} "
                f"at {at(lo_k)} and {vals[hi_k]:.3g} at {at(hi_k)}; the contract "
                "needs one sign (shrink the box or change the model)",
            )
        k_min = int(np.argmin(np.abs(vals)))
        g_scale = float(np.max(np.abs(vals)))  # g_i has units: f_i's over x_(i+1)'s
        if abs(vals[k_min]) < G_MIN * g_scale:
            raise SpecError(
                _where(spec, key),
                f"|g_{i}| = |d f_{i}/d {nx}| = {abs(vals[k_min]):.3g} < {G_MIN:g} x its "
                f"largest {g_scale:.3g} on the box, at "
                f"{at(k_min)}: controllability is lost there",
            )
        slopes.append((float(vals[lo_k]), float(vals[hi_k])))

    # steps -------------------------------------------------------------------------------------
    per = {key: _per_step(spec, key, N) for key in PER_STEP_KEYS}
    family = FAMILIES[ctl.law]
    per["k"] = [
        family.k_auto[min(i, len(family.k_auto) - 1)] if k == "auto" else k
        for i, k in enumerate(per[family.k_setting])
    ]
    if family.fixed_time:  # k_i >= k_rate |df_i/dx_i| at x(0) (section 6)
        rates = _open_loop_rates(sx, syms, states) + [0.0] * (N - n)
        per["k"] = [
            max(float(k), float(ctl.k_rate) * r) for k, r in zip(per["k"], rates, strict=True)
        ]
    comp = ctl.compensation
    if ctl.robust == "sign" and comp == "model" and N > 1:
        raise SpecError(
            _where(spec, "controller.robust"),
            "'sign' is discontinuous, and with compensation 'model' steps 1.."
            f"{N - 1} are differentiated to form alpha'; use robust 'tanh' or "
            "'young', or compensation 'none' or 'filter'",
        )
    for i, f in enumerate(nominal[: N - 1], start=1):
        bad = sorted(calls(f) & NONSMOOTH)
        if bad and comp == "model":
            warnings.append(
                f"{_where(spec, f'dynamics.{states[i - 1]}')}: f_{i} uses "
                f"{', '.join(bad)}, which is not smooth, and is differentiated "
                "along the closed loop (A3)"
            )
    yd_box = spec.box.get("yd", spec.box[states[0]])
    feature_box = [spec.box[s] for s in states] + [yd_box]
    centres = ctl.centres
    steps = []
    for i in range(1, N + 1):
        dim = min(i, n)
        feats = tuple(chain_states[:dim]) + ("yd",)
        cols = list(range(dim)) + [n]
        if centres is not None:
            if len(centres) > limits.CENTRES:
                raise SpecError(
                    _where(spec, "controller.nn.centres"),
                    f"{len(centres)} centres, beyond the limit of {limits.CENTRES} "
                    "(docs/spec.md, Limits); a grid (nn.nodes) costs nodes x "
                    "features, not one term per centre",
                )
            for c in centres:
                if len(c) != n + 1:
                    raise SpecError(
                        _where(spec, "controller.nn.centres"),
                        f"each centre needs {n + 1} coordinates "
                        f"({', '.join(states)}, yd); got {len(c)}",
                    )
            grid, cen = None, tuple(tuple(float(c[j]) for j in cols) for c in centres)
        else:
            nodes = int(per["nodes"][i - 1])
            grid = tuple(tuple(float(v) for v in np.linspace(*feature_box[j], nodes)) for j in cols)
            cen = None
        if i <= n:
            f_i, nxt = nominal[i - 1], nexts[i - 1]
        else:
            f_i, nxt = Var("v"), "v"
        steps.append(
            Step(
                index=i,
                state=chain_states[i - 1],
                next=nxt,
                f=f_i,
                affine=affine[i - 1] if i <= n else True,
                **{
                    key: float(per[key][i - 1]) if per[key][i - 1] != "auto" else math.nan
                    for key in (
                        "k",
                        "kp",
                        "kq",
                        "kb",
                        "mu",
                        "rho_p",
                        "rho_q",
                        "eps",
                        "a",
                        "theta0",
                        "width",
                    )
                },
                theta_max=None
                if per["theta_max"][i - 1] == "none"
                else float(per["theta_max"][i - 1]),
                features=feats,
                grid=grid,
                centres=cen,
                robust=ctl.robust,
                patched=ctl.nonsingular_eps is not None and comp == "model" and i < N,
            )
        )
    gains_auto: list[str] = []
    flow = ctl.flow if comp == "model" and FAMILIES[ctl.law].adaptive else "nominal"
    budget = loop_budget(spec, float(ctl.sample_time))
    shape = auto_shape(ctl.p, ctl.q, ctl.nonsingular_eps)
    spec_steps = tuple(steps)

    def retune(current: tuple[Step, ...], ks) -> tuple[tuple[Step, ...], list[str]]:
        """auto_steps again for raised k_i, from the spec's eps, rho and theta cap."""
        base = tuple(
            replace(s, k=k, eps=o.eps, rho_p=o.rho_p, rho_q=o.rho_q, theta_cap=o.theta_cap)
            for s, o, k in zip(current, spec_steps, ks, strict=True)
        )
        return auto_steps(base, float(ctl.sample_time), budget, shape, flow == "compensated")

    if ctl.gains == "auto" and FAMILIES[ctl.law].adaptive:
        capped, gains_auto = auto_steps(
            spec_steps, float(ctl.sample_time), budget, shape, flow == "compensated"
        )
        steps = list(capped)
    chain = Chain(
        name=spec.name,
        source=spec.source,
        spec_hash=spec.text_hash,
        plant_states=tuple(states),
        input=u,
        chain_states=chain_states,
        mode=mode,
        steps=tuple(steps),
        p=float(ctl.p),
        q=float(ctl.q),
        coupling=ctl.coupling,
        compensation=comp,
        nonsingular_eps=ctl.nonsingular_eps,
        quad_nodes=int(ctl.quad_nodes),
        ramp=float(ctl.ramp),
        reference=spec.reference,
        nominal=tuple(nominal),
        plant=tuple(plant),
        initial_state=tuple(float(v) for v in spec.initial_state),
        u0=float(ctl.u0),
        sample_time=float(ctl.sample_time),
        t_final=float(spec.simulation.t_final),
        newton_max_iter=int(ctl.newton_max_iter),
        newton_tol=float(ctl.newton_tol),
        filter_omega=float(ctl.filter_omega),
        filter_damping=float(ctl.filter_damping),
        box=spec_box,
        law=ctl.law,
        fallback=None if ctl.fallback == "hold" else float(ctl.fallback),
        u_max=spec.actuator.max,
        u_rate=spec.actuator.rate,
        flow=flow,
        gains_auto=tuple(gains_auto),
        units=dict(spec.units),
        budget=budget,
        tunables=_tunables(spec, N),
        **_transition(spec, ctl.transition),
    )
    chain = with_spec_start(chain)
    if chain.u_max is not None and chain.extended and not abs(chain.u0) <= chain.u_max:
        raise SpecError(
            _where(spec, "controller.u0"),
            f"u0 = {chain.u0:g} is outside the actuator limit |u| <= {chain.u_max:g}",
        )

    if spec.reference is not None:
        domain.check_reference(
            inline_parameters(spec.reference, spec.parameters),
            chain.t_final,
            N,
            _where(spec, "reference"),
        )
    floor = None if ctl.kb_floor == "auto" else float(ctl.kb_floor)
    rule = KbRule(floor, float(ctl.kb_box), float(ctl.kb_ratio))
    unresolved = constraints.with_band(spec, chain)
    chain, z0, parametric = _resolve_with_gains(spec, unresolved, rule, retune)
    times = np.linspace(0.0, chain.t_final, CONSTRAINT_POINTS)
    if constraints.intervals(spec):  # kb_i from the reference path, then kb: auto again
        path = steady_state_path(parametric.evaluator(chain), times)
        if path is None:
            raise SpecError(
                _where(spec, "constraints"),
                "an interval needs the reference path (every z_i = 0), not defined for this "
                "chain (reference: input, compensation other than model, or a step failing "
                "along it)",
            )
        unresolved = constraints.with_intervals(spec, unresolved, times, path)
        chain, z0, parametric = _resolve_with_gains(spec, unresolved, rule, retune)
    choice = ""
    if ctl.transition == "auto" and chain.transition > 0.0:
        chain, choice, parametric = auto_transition(parametric, chain)
    _check_defaults(spec, chain)
    law = parametric.bind(chain)
    if spec.sensors.noise and FAMILIES[chain.law].adaptive:
        chain, z0, law = _with_noise(spec, chain, law)
    for st in chain.steps:
        lo, hi = box[st.state]
        if st.kb > KB_WIDTHS * (hi - lo):
            warnings.append(
                f"{_where(spec, 'controller.kb')}: kb_{st.index} = {st.kb:.3g} is "
                f"more than {KB_WIDTHS:g} times the width of the box of {st.state} "
                f"([{lo:g}, {hi:g}]): |z_{st.index}| < kb_{st.index} constrains "
                "nothing there; the chain is badly scaled (check the model, the box "
                "and x(0))"
            )
    warnings += _width_warnings(spec, chain)
    explained: list[str] = []
    if spec.constraints:
        path = steady_state_path(law, times) or []
        explained, more = constraints.explain(spec, chain, times, path)
        warnings += more
    bounds = (
        settling_bounds(
            chain.p, chain.q, min(s.kp for s in chain.steps), min(s.kq for s in chain.steps), N
        )
        if FAMILIES[chain.law].fixed_time
        else {}
    )
    return Analysis(chain, slopes, z0, bounds, law, warnings, choice, explained)


def _tunables(spec: Spec, N: int) -> tuple[Tunable, ...]:
    """The run-time parameters of `tunable:` (docs/spec.md): one per step of a gain, in the
    order of the section; a gain the law family does not have is an error."""
    excluded = FAMILIES[spec.controller.law].excluded
    out: list[Tunable] = []
    for key, rng in spec.tunable.items():
        if key in excluded:
            raise SpecError(
                _where(spec, f"tunable.{key}" if f"tunable.{key}" in spec.where else "tunable"),
                f"{key} cannot be tunable under law {spec.controller.law}: {excluded[key]}",
            )
        steps = (0,) if key in tunable.ACTUATOR else range(1, N + 1)
        out += [Tunable(key, i, rng) for i in steps]
    return tuple(out)


def _check_defaults(spec: Spec, chain: Chain) -> None:
    """Each run-time parameter's default (the spec's value, or what `gains: auto` or `kb: auto`
    chose) within the range its setter accepts."""
    for t in chain.tunables:
        value = chain.parameter_value(t)
        if not t.range.holds(value):
            raise SpecError(
                _where(spec, f"tunable.{t.key}" if f"tunable.{t.key}" in spec.where else "tunable"),
                f"{t.name}'s default {value:.6g} (the value the chain uses) is outside the "
                f"range {t.range} given for it",
            )


def _width_warnings(spec: Spec, chain: Chain) -> list[str]:
    """The RBF width b_i against the box of each feature (one width serves every feature, in
    each one's units): more than :data:`WIDTH_WIDTHS` box widths, the features are flat in it."""
    flat = []
    for feature in chain.plant_states + ("yd",):
        width = scale.of(
            chain.box, feature if feature in chain.box else chain.plant_states[0]
        ).width
        b = max((st.width for st in chain.steps if feature in st.features), default=0.0)
        if b > WIDTH_WIDTHS * width:
            flat.append(f"{feature} ({b / width:.3g} x its box width {width:g})")
    if not flat:
        return []
    given = spec.where.get("controller.width")
    where = replace(given, key="controller.nn.width") if given else Where(spec.source)
    return [
        f"{where}: the RBF width b = {max(st.width for st in chain.steps):g} is more than "
        f"{WIDTH_WIDTHS:g} box widths of {', '.join(flat)}: the NN features are flat there, so "
        "the NN cannot learn how the model's error depends on those states; write them in units "
        "where their box is of order 1 (mm, not m), or list nn.centres (docs/spec.md, Units and "
        "scaling)"
    ]


def _resolve_with_gains(
    spec: Spec, unresolved: Chain, rule: KbRule, retune=None
) -> tuple[Chain, np.ndarray, ParametricLaw]:
    """`kb: auto` (:func:`_resolve_kb`) and, under `gains: auto`, kb chosen again with the k_i
    the coupling rates raise (``retune(steps, ks)``: the loop-gain budget's caps, widths and
    leakage for those k_i, fxtgen.laws.fxt.gains.auto_steps)."""
    ctl = spec.controller
    chain, z0, parametric = _resolve_kb(spec, unresolved, rule)
    raised = (
        _auto_k(parametric.evaluator(chain))
        if ctl.gains == "auto" and FAMILIES[ctl.law].adaptive
        else None
    )
    if raised is None:
        return chain, z0, parametric
    ks, notes = raised
    steps, tuned = retune(unresolved.steps, ks)
    return _resolve_kb(
        spec, replace(unresolved, steps=steps, gains_auto=tuple(tuned) + tuple(notes)), rule
    )


def check_chain(spec: Spec, law) -> None:
    """The derived chain finite on the box (:func:`fxtgen.analysis.definedness.check_chain`),
    blamed on the
    dynamics of the step where it first is not."""
    ch = law.chain
    ranges = {s: ch.box.get(s, DEFAULT_INPUT_RANGE) for s in ch.chain_states}
    states = ch.plant_states
    domain.check_chain(
        law, ranges, lambda i: _where(spec, f"dynamics.{states[min(i, len(states)) - 1]}")
    )


def initial_point(chain: Chain) -> dict:
    """The augmented state at t = 0 (reference input: y_d and its derivatives taken as 0)."""
    X = list(chain.initial_state) + ([chain.u0] if chain.extended else [])
    return {
        "t": 0.0,
        "X": X,
        "theta": [s.theta0 for s in chain.steps],
        "yd": np.zeros(chain.N + 1) if chain.reference is None else None,
        "filt": np.zeros(2 * (chain.N - 1)) if chain.compensation == "filter" else None,
    }


def initial_errors(law: Law, upto: int | None = None, start=None) -> np.ndarray:
    """z_1(0)..z_upto(0) of ``law`` (Newton included), at the smooth start ``start`` (default:
    the spec's)."""
    pt = initial_point(law.chain)
    s = law.state_vector(pt["t"], pt["X"], pt["theta"], pt["yd"], pt["filt"], start)
    upto = law.N if upto is None else upto
    with np.errstate(all="ignore"):
        # stages give z before each Newton solve; the output kernel gives all z at the end
        z = _z_sequence(law, s)
    return z[:upto]


def _z_sequence(law, s: np.ndarray) -> np.ndarray:
    """All z_i at s, computing through infeasible steps (kb temporarily relaxed)."""
    status, a, _, zpart, m = law.solve(s, None)
    if status != 0:
        return np.concatenate([zpart, np.full(law.N - zpart.size, np.nan)])
    return law.split_output(numeric(law.output)(s, a, m)[0])["z"]


#: `transition: auto`: the durations tried, shortest first (2 s: the measured default of
#: docs/control-law.md section 6), for runs up to LADDER_HORIZON; a longer simulation.t_final
#: (a slower plant) stretches them in proportion (docs/spec.md, "Units and scaling"); and the
#: share of the actuator limit the predicted need may take
TRANSITION_LADDER = (2.0, 3.0, 4.0, 6.0, 8.0)
LADDER_HORIZON = 20.0
NEED_SHARE = 0.5
#: samples per second of the predicted need over [0, T + 1 s] (the blend varies on ~T/10)
NEED_RATE = 50


def _transition(spec: Spec, duration: float | str) -> dict[str, Any]:
    """The smooth start's duration (docs/control-law.md section 2): the chain tracks
    y_d + (1 - R((t - t0)/T)) P(t - t0), P the Taylor polynomial of x_1 - y_d at t0 captured
    by the controller's first step, so z_i(t0) = 0 from any start. Off for `reference: input`;
    `auto` starts from the shortest duration of :data:`TRANSITION_LADDER`."""
    if spec.reference is None:
        return {"transition": 0.0}
    first = transition_ladder(float(spec.simulation.t_final))[0]
    return {
        "transition": first if duration == "auto" else float(duration),
        "transition_match": str(spec.controller.transition_match),
    }


def transition_ladder(t_final: float) -> tuple[float, ...]:
    """The durations `transition: auto` tries: :data:`TRANSITION_LADDER`, stretched by
    t_final / LADDER_HORIZON where the run is longer (a 200 s run: 20 .. 80 s)."""
    stretch = max(1.0, t_final / LADDER_HORIZON)
    return tuple(stretch * T for T in TRANSITION_LADDER)


def input_limit(chain: Chain) -> float | None:
    """The |u| the law must stay within: actuator.max, else the box of u, else None."""
    if chain.u_max is not None:
        return chain.u_max
    if chain.input in chain.box:
        return max(abs(v) for v in chain.box[chain.input])
    return None


def auto_transition(parametric: ParametricLaw, chain: Chain) -> tuple[Chain, str, ParametricLaw]:
    """`transition: auto`: the shortest T of :data:`TRANSITION_LADDER` whose predicted peak need
    (:func:`steady_state_need` along the blend from the spec's x(0), over [0, T + 1 s]) is at most
    NEED_SHARE x the input limit; without a limit the first T; when none fits, the T of the
    smallest need. One derivation per T beyond the first (the chain's own)."""
    limit = input_limit(chain)
    if limit is None or chain.compensation != "model":
        why = (
            f"transition: auto = {chain.transition:g} s (no actuator.max or box of "
            f"{chain.input} to fit the start under)"
            if limit is None
            else ""
        )
        return chain, why, parametric
    needs, laws = {}, {chain.transition: parametric}
    for T in transition_ladder(chain.t_final):
        trial = with_spec_start(replace(chain, transition=T))
        end = min(chain.t_final, T + 1.0)
        if T not in laws:  # T is a constant of the kernels
            laws[T] = derive_parametric(trial)
        need = steady_state_need(laws[T].evaluator(trial), int(NEED_RATE * end) + 1, end)
        needs[T] = need
        if need is not None and need <= NEED_SHARE * limit:
            break
    finite = {T: v for T, v in needs.items() if v is not None}
    if not finite:
        return (
            chain,
            f"transition: auto: the predicted need is not defined; T = {chain.transition:g} s kept",
            parametric,
        )
    fits = [T for T, v in finite.items() if v <= NEED_SHARE * limit]
    best = (
        fits[0] if fits else min(finite, key=lambda T: (finite[T] > 1.01 * min(finite.values()), T))
    )
    tried = ", ".join(f"T = {T:g} s: {v:.3g}" for T, v in finite.items())
    verdict = "fits" if fits else "none fits; the smallest need"
    return (
        with_spec_start(replace(chain, transition=best)),
        f"transition: auto = {best:g} s (predicted peak need |u| {tried}; limit "
        f"{limit:g}, share {NEED_SHARE:g}: {verdict})",
        laws[best],
    )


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
    end = law.chain.t_final if t_end is None else t_end
    path = steady_state_path(law, np.linspace(0.0, end, count))
    if path is None:
        return None
    return max(abs(X[-1] if law.chain.extended else control) for X, control in path)


def steady_state_path(law, times) -> list[tuple[np.ndarray, float]] | None:
    """(X, control) at each t of ``times`` along the chain's reference with every z_i = 0 and
    theta = 0: X_1 = y_r, X_i = alpha_{i-1} in turn, control = alpha_N; y_r the smooth start's
    blend from the spec's x(0). None where that is not defined (`reference: input`,
    compensation other than `model`: alpha_{i-1}' then is not the exact derivative)."""
    from fxtgen.reference import Reference

    ch = law.chain
    if ch.reference is None or ch.compensation != "model":
        return None
    ref = Reference(ch)
    theta = np.zeros(ch.N)
    warm = np.array(ch.newton_start, dtype=float)  # then each point's solutions, as at run time
    path = []
    for t in times:
        X = np.zeros(ch.N)
        X[0] = ref.yd_derivatives(float(t))[0]
        for i in range(2, ch.N + 2):
            alpha = law.alpha_before(float(t), X, theta, None, None, i, warm=warm)
            if alpha is None:
                return None
            if i <= ch.N:
                X[i - 1] = alpha
        path.append((X, alpha))
    return path


def auto_shape(p, q, eps) -> tuple[float, float, float]:
    """(p, q, patch width) that size the fixed-time terms' slope at rest (gains: auto)."""
    return (float(p), float(q), float(eps or PATCH_DEFAULT))


def loop_budget(spec: Spec, h: float) -> Budget:
    """The loop-gain budget (docs/spec.md, `actuator`, `sensors`): the dead time
    actuator.delay + sensors.delay (one sample h when neither is given), the lag actuator.lag
    (h when not given), the resolution sensors.resolution (each state's box over
    2^DEFAULT_BITS when not given) and how much finer than that default it is."""
    act, sen = spec.actuator, spec.sensors
    delays = [v for v in (act.delay, sen.delay) if v is not None]
    width = tuple((hi - lo) / 2.0**DEFAULT_BITS for lo, hi in (spec.box[x] for x in spec.states))
    given = (
        ("actuator.delay", act.delay),
        ("sensors.delay", sen.delay),
        ("actuator.lag", act.lag),
        ("sensors.resolution", sen.resolution),
    )
    resolution = width if sen.resolution is None else tuple(float(q) for q in sen.resolution)
    return Budget(
        delay=float(sum(delays)) if delays else h,
        lag=h if act.lag is None else float(act.lag),
        resolution=resolution,
        declared=tuple(k for k, v in given if v is not None),
        fineness=min(w / q for w, q in zip(width, resolution, strict=True)),
    )


def _auto_k(law: Law) -> tuple[tuple[float, ...], list[str]] | None:
    """`gains: auto`, the coupling part (fxtgen.laws.fxt.gains.auto_k): k_i for the coupling
    rates along the reference (None: no k_i changes). A one-point test at t = 0 with
    AUTO_GATE times the sample time and the rates spares the path where no k_i is near a
    bound."""
    chain = law.chain
    h = chain.sample_time
    first = steady_state_path(law, [0.0])
    if first is None:
        return None
    rates = [AUTO_GATE * w for w in coupling_rates(chain, first[0][0])]
    assert chain.budget is not None  # the chain of a spec: analyze sets its budget
    tau, shape = chain.budget.tau(h), auto_shape(chain.p, chain.q, chain.nonsingular_eps)
    _, notes = auto_k(chain.steps, rates, AUTO_GATE * h, tau, shape)
    if not notes:
        return None
    path = steady_state_path(law, np.linspace(0.0, chain.t_final, PATH_POINTS))
    if path is None:  # no reference path to take the coupling rates along
        return None
    rates = np.max([coupling_rates(chain, X) for X, _ in path], axis=0).tolist()
    steps, notes = auto_k(chain.steps, rates, h, tau, shape)
    return (tuple(s.k for s in steps), notes) if notes else None


@dataclass(frozen=True)
class KbRule:
    """`kb: auto` (docs/control-law.md section 6): kb_i = max(floor, box x width of the box of
    the step's state, ratio x |z_i(0)|); floor None (`kb_floor: auto`, the default): the share
    scale.KB_FLOOR_SHARE of that width (docs/spec.md, "Units and scaling")."""

    floor: float | None
    box: float
    ratio: float

    def kb(self, chain: Chain, i: int, z0: float) -> float:
        width = scale.of(chain.box, chain.chain_states[i]).width
        floor = scale.KB_FLOOR_SHARE * width if self.floor is None else self.floor
        return max(floor, self.box * width, self.ratio * abs(z0))


def _resolve_kb(spec: Spec, chain: Chain, rule: KbRule) -> tuple[Chain, np.ndarray, ParametricLaw]:
    """Pick kb_i for `kb: auto` in turn (z_i(0) depends only on kb_<i); check feasibility.

    One derivation with kb as parameters serves every trial and the final kernels."""
    parametric = derive_parametric(chain)
    steps = list(chain.steps)
    # z_i(0) sized by the blend of the value only (c_1.. = 0): the derivative-matched start
    # has z_i(0) = 0, the mismatch of the derivatives is the scale kb must leave room for
    K = chain.start_order
    value_start = (
        None
        if K == 0
        else (
            0.0,
            chain.transition_offset[0],
            *[0.0] * (K - 1),
            *[1.0 / chain.transition] * (K > 1),
        )
    )
    for i, st in enumerate(progress.bar(steps, "kb: auto", unit="step")):
        if math.isnan(st.kb):
            trial = [replace(s, kb=1e6 if math.isnan(s.kb) else s.kb) for s in steps]
            z = initial_errors(
                parametric.evaluator(replace(chain, steps=tuple(trial))), i + 1, value_start
            )
            steps[i] = replace(st, kb=rule.kb(chain, i, float(z[i])))
    chain = with_spec_start(replace(chain, steps=tuple(steps)))  # its rates read kb_1
    law = parametric.evaluator(chain)
    z0 = initial_errors(law)
    _check_start(spec, law, z0)
    return chain, z0, parametric


def _with_noise(spec: Spec, chain: Chain, law: Law) -> tuple[Chain, np.ndarray, Law]:
    """The chain with the noise bands of `sensors.noise` (fxtgen.analysis.noise, docs/control-law.md
    section 4), derived again; the start checked again (the bands change alpha)."""
    from fxtgen.analysis.noise import with_noise

    assert spec.sensors.noise is not None  # called for a spec with sensor noise
    chain = with_noise(replace(chain, noise=tuple(spec.sensors.noise)), law)
    law = derive_parametric(chain).bind(chain)
    z0 = initial_errors(law)
    _check_start(spec, law, z0)
    return chain, z0, law


def _check_start(spec: Spec, law: Law, z0: np.ndarray) -> None:
    """|z_i(0)| < kb_i at the spec's start, else a spec error: at the dynamics of the step whose
    Newton solve fails there (which step, from where, why), else at controller.kb."""
    chain = law.chain
    if not np.all(np.isfinite(z0)):
        pt = initial_point(chain)
        with np.errstate(all="ignore"):
            why = law.newton_failure(
                law.state_vector(pt["t"], pt["X"], pt["theta"], pt["yd"], pt["filt"])
            )
        if why is not None:
            at = ", ".join(
                f"{name} = {v:.4g}" for name, v in zip(chain.chain_states, pt["X"], strict=True)
            )
            raise SpecError(
                _where(spec, f"dynamics.{chain.plant_states[min(why.step, chain.n) - 1]}"),
                f"at the spec's start (t = 0, {at}): {why.text}",
            )
    for i, st in enumerate(chain.steps):
        if not abs(z0[i]) < st.kb:
            zi = "undefined (an earlier step failed)" if math.isnan(z0[i]) else f"{abs(z0[i]):.6g}"
            hint = (
                f"; kb_{i + 1} = {2 * abs(z0[i]):.3g} would do (or kb: auto)"
                if math.isfinite(z0[i])
                else ""
            )
            raise SpecError(
                _where(spec, "controller.kb"),
                f"infeasible start: |z_{i + 1}(0)| = {zi} is not < kb_{i + 1} = {st.kb:.6g}{hint}",
            )
