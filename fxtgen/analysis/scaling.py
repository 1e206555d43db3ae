"""Warnings on a badly scaled chain (docs/spec.md, "Units and scaling"): kb_i or the RBF width
b_i many box widths wide, where they constrain or resolve nothing."""

from __future__ import annotations

from dataclasses import replace

from fxtgen.model import scale
from fxtgen.model.problem import Chain, Spec, Where

WIDTH_WIDTHS = 10.0  # an RBF width beyond this many box widths of a feature: warned as flat
KB_WIDTHS = 100.0  # kb_i beyond this many box widths of x_i: warned as meaningless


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
    given = spec.where.get("controller.width")
    where = replace(given, key="controller.nn.width") if given else Where(spec.source)
    return [
        f"{where}: the RBF width b = {max(st.width for st in chain.steps):g} is more than "
        f"{WIDTH_WIDTHS:g} box widths of {', '.join(flat)}: the NN features are flat there, so "
        "the NN cannot learn how the model's error depends on those states; write them in units "
        "where their box is of order 1 (mm, not m), or list nn.centres (docs/spec.md, Units and "
        "scaling)"
    ]
