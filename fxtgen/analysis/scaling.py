"""Warnings on a badly scaled chain (docs/spec.md, "Units and scaling"): kb_i or the RBF width
b_i many box widths wide, where they constrain or resolve nothing."""

from __future__ import annotations

from dataclasses import replace

from fxtgen.model import scale
from fxtgen.model.problem import Chain, Spec, Where

WIDTH_WIDTHS = 10.0  # an RBF width beyond this many box widths of a feature: warned as flat
KB_WIDTHS = 100.0  # kb_i beyond this many box widths of x_i: warned as meaningless
#: a declared delay or lag beyond this many samples h: warned as a likely slip of units
BUDGET_SAMPLES = 100.0
#: a declared sensor quantum beyond the box width / this: warned as coarser than any sensor
COARSEST = 16.0
#: -log of the smallest exp(-a) whose jets a double still holds: beyond it ||Psi_i||^2
#: underflows between the nodes (or its derivatives overflow) and the law is 0/0 there
DOUBLE_EXP = 700.0


def kb_warnings(spec: Spec, chain: Chain, operating: dict[str, tuple[float, float]]) -> list[str]:
    """kb_i against the box of x_i: beyond :data:`KB_WIDTHS` widths |z_i| < kb_i constrains
    nothing."""
    warnings = []
    for st in chain.steps:
        lo, hi = operating[st.state]
        if st.kb > KB_WIDTHS * (hi - lo):
            warnings.append(
                f"{spec.place('controller.kb')}: kb_{st.index} = {st.kb:.3g} is "
                f"more than {KB_WIDTHS:g} times the width of the box of {st.state} "
                f"([{lo:g}, {hi:g}]): |z_{st.index}| < kb_{st.index} constrains "
                "nothing there; the chain is badly scaled (check the model, the box "
                "and x(0))"
            )
    return warnings


def narrow_warnings(spec: Spec, chain: Chain) -> list[str]:
    """The RBF width b_i against the node spacing s_f of each feature of a step i < N (whose
    terms the later steps differentiate): midway between the nodes ||Psi_i||^2 =
    exp(-a_i), a_i = sum_f s_f^2 / (2 b_i^2) (section 2), and the k = N - i derivatives of
    its square root carry exp(a_i (k - 1/2)): beyond :data:`DOUBLE_EXP` a double holds
    neither, and the NN of step i is blind there (||Psi_i|| = 0 where P_i underflows:
    laws/fxt/symbolic.rbf_norm)."""
    for st in chain.steps[:-1]:
        if st.grid is None or st.mu == 0.0:
            continue
        spacing = {
            f: (nodes[-1] - nodes[0]) / (len(nodes) - 1)
            for f, nodes in zip(st.features, st.grid, strict=True)
            if len(nodes) > 1
        }
        a = sum(s**2 for s in spacing.values()) / (2.0 * st.width**2)
        if a * max(1.0, chain.N - st.index - 0.5) <= DOUBLE_EXP:
            continue
        widest = max(spacing, key=spacing.__getitem__)
        where = _width_place(spec)
        return [
            f"{where}: the RBF width b = {st.width:g} is narrow for the node spacing of "
            f"{widest} ({spacing[widest]:.4g} = {spacing[widest] / st.width:.3g} b; "
            f"{', '.join(f'{f}: {v:.4g}' for f, v in spacing.items())}): midway between the "
            f"nodes the features of step {st.index} fall to exp(-{a:.4g}), which a double does "
            "not hold with its derivatives: the NN term and its adaptation signal are 0 there (the "
            f"law stays finite, the NN blind between its nodes); write {widest} in units where "
            "its box is of order 1 (one width serves "
            "every feature: docs/spec.md, Units and scaling), or give more nodes, or nn: "
            f"{{width: {spacing[widest]:.3g}}} where no feature's box is then much narrower"
        ]
    return []


def _width_place(spec: Spec) -> Where:
    """Where a warning on the RBF width points: the spec's `nn.width`, else the spec file."""
    given = spec.where.get("controller.width")
    return replace(given, key="controller.nn.width") if given else Where(spec.source)


def width_warnings(spec: Spec, chain: Chain) -> list[str]:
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
    where = _width_place(spec)
    return [
        f"{where}: the RBF width b = {max(st.width for st in chain.steps):g} is more than "
        f"{WIDTH_WIDTHS:g} box widths of {', '.join(flat)}: the NN features are flat there, so "
        "the NN cannot learn how the model's error depends on those states; write them in units "
        "where their box is of order 1 (mm, not m), or list nn.centres (docs/spec.md, Units and "
        "scaling)"
    ]


def budget_warnings(spec: Spec, h: float) -> list[str]:
    """The declared loop (`actuator: {delay, lag}`, `sensors: {delay, resolution}`) against
    the sample time and the boxes: a dead time or lag of more than :data:`BUDGET_SAMPLES`
    samples (`delay: 1` meant as one sample is one second), a quantum coarser than the box
    over :data:`COARSEST` (`resolution: 12` meant as 12 bits); `gains: auto` designs the law
    for what is written, so a slip makes it needlessly soft."""
    warnings = []
    for key, value in (
        ("actuator.delay", spec.actuator.delay),
        ("actuator.lag", spec.actuator.lag),
        ("sensors.delay", spec.sensors.delay),
    ):
        if value is not None and value > BUDGET_SAMPLES * h:
            warnings.append(
                f"{spec.place(key)}: {value:g} s is {value / h:.4g} samples of h = "
                f"{h * 1e3:g} ms: gains: auto designs the law for that dead time or lag (times "
                f"are in seconds: one sample is {h:g})"
            )
    if spec.sensors.resolution is not None:
        coarse = [
            f"{x}: {q:g} against its box width {hi - lo:g}"
            for x, q, (lo, hi) in zip(
                spec.states,
                spec.sensors.resolution,
                (spec.box[x] for x in spec.states),
                strict=True,
            )
            if q > (hi - lo) / COARSEST
        ]
        if coarse:
            warnings.append(
                f"{spec.place('sensors.resolution')}: a quantum coarser than the box / "
                f"{COARSEST:g} ({'; '.join(coarse)}): the resolution is the sensor's step in "
                "the state's units, not a number of bits (12 bits over the box: its width / "
                "4096)"
            )
    return warnings
