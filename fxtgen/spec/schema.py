"""The schema of a spec (docs/spec.md): every key, its default and its admissible values.

A numeric leaf (:class:`NumLeaf`) carries its range, the limits of docs/spec.md and the words
it accepts instead of a number; a word leaf (:class:`ChoiceLeaf`) its options. The controller
schema maps each written key (``nn.nodes``) to its flattened name (``nodes``, a field of
:class:`~fxtgen.model.settings.ControllerSettings`). Pure Python: no CasADi.
"""

from __future__ import annotations

import keyword
import re
from dataclasses import dataclass, fields
from typing import TypeAlias

from fxtgen.laws import FAMILIES
from fxtgen.model.expr import FUNCTIONS
from fxtgen.model.settings import ControllerSettings
from fxtgen.spec import limits

IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
C_KEYWORDS = frozenset(
    """
    auto break case char const continue default do double else enum extern float for goto if
    inline int long register restrict return short signed sizeof static struct switch typedef
    union unsigned void volatile while _Alignas _Alignof _Atomic _Bool _Complex _Generic
    _Imaginary _Noreturn _Static_assert _Thread_local alignas alignof bool constexpr false
    nullptr static_assert thread_local true typeof typeof_unqual
""".split()
)
RESERVED = {"t": "time", "v": "the derivative of an extended input", "yd": "the reference"}
TOP_KEYS = (
    "name",
    "states",
    "input",
    "parameters",
    "dynamics",
    "plant",
    "reference",
    "initial_state",
    "box",
    "controller",
    "simulation",
    "robustness",
    "campaign",
    "actuator",
    "sensors",
    "units",
    "constraints",
    "tunable",
)
#: longest text of one unit in `units:`
UNIT_LENGTH = 32
REQUIRED = ("name", "states", "input", "dynamics", "reference", "initial_state", "box")


@dataclass(frozen=True)
class NumLeaf:
    """A numeric leaf of the schema: default and admissible range."""

    default: object
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = True
    hi_open: bool = True
    integer: bool = False
    why: str = ""  # reason quoted by range errors (default: the range)
    lo_text: str = ""  # how to print lo ("1/2")
    words: tuple[str, ...] = ()  # words accepted instead of a number
    floor: float | None = None  # smallest admissible |value| (docs/spec.md, Limits)
    cap: float | None = None  # largest admissible |value| (docs/spec.md, Limits)

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a number"
        if self.lo is not None and self.hi is not None:
            if self.integer:
                return f"{kind} in {self.lo:g}..{self.hi:g}"
            return (
                f"{kind} in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}"
                f"{')' if self.hi_open else ']'}"
            )
        if self.lo is not None:
            return f"{kind} {'>' if self.lo_open else '>='} {self.lo_text or f'{self.lo:g}'}"
        return kind


@dataclass(frozen=True)
class ChoiceLeaf:
    """A word leaf of the schema."""

    default: str
    options: tuple[str, ...]


def positive(
    default: object,
    words: tuple[str, ...] = (),
    cap: float = limits.GAIN,
    floor: float | None = None,
) -> NumLeaf:
    """A leaf that must be > 0 (and at most ``cap``, at least ``floor``: the limits)."""
    return NumLeaf(default, lo=0.0, words=words, cap=cap, floor=floor)


SIZE = NumLeaf(None, cap=limits.MAGNITUDE)  # box bounds, x(0), centre coordinates


Leaf: TypeAlias = "NumLeaf | ChoiceLeaf"
#: a schema entry: (flattened key, leaf), a nested section, or None (checked by a method of
#: :class:`fxtgen.spec.settings.SettingsChecker` named after the key)
Entry: TypeAlias = "tuple[str, Leaf] | dict[str, Entry] | None"

#: controller schema: key -> (flattened key, leaf) or a nested mapping of the same.
CONTROLLER: dict[str, Entry] = {
    "law": ("law", ChoiceLeaf("fxt", tuple(FAMILIES))),
    "p": ("p", NumLeaf(0.6, lo=0.0, hi=1.0, why="need 0 < p < 1 < q")),
    "q": ("q", NumLeaf(5 / 3, lo=1.0, why="need 0 < p < 1 < q", cap=limits.Q_MAX)),
    "k": (
        "k",
        NumLeaf(1.0, lo=0.5, lo_text="1/2", why="the contract requires k_i > 1/2", cap=limits.GAIN),
    ),
    "kp": ("kp", positive(1.0)),
    "k_rate": ("k_rate", NumLeaf(1.0, lo=0.0, lo_open=False, cap=limits.GAIN)),
    "kq": ("kq", positive(1.0)),
    "gains": ("gains", ChoiceLeaf("auto", ("auto", "spec"))),
    "kb": ("kb", positive("auto", words=("auto",), cap=limits.MAGNITUDE)),
    "kb_floor": ("kb_floor", positive("auto", words=("auto",), cap=limits.MAGNITUDE)),
    "kb_box": ("kb_box", NumLeaf(1.0, lo=0.0, lo_open=False, cap=limits.GAIN)),
    "kb_ratio": (
        "kb_ratio",
        NumLeaf(4.0, lo=1.0, why="kb_i must exceed |z_i(0)|", cap=limits.GAIN),
    ),
    "coupling": ("coupling", ChoiceLeaf("exact", ("exact", "paper"))),
    "compensation": ("compensation", ChoiceLeaf("model", ("model", "none", "filter"))),
    "robust": ("robust", ChoiceLeaf("tanh", ("tanh", "young", "sign"))),
    "nonsingular": None,  # {eps: e} or the word none: handled by _Checker._nonsingular
    "nn": {
        "nodes": ("nodes", NumLeaf(5, lo=2.0, lo_open=False, integer=True, cap=limits.NODES)),
        "width": ("width", positive(1.0, floor=limits.WIDTH_MIN)),
        "centres": None,  # list of lists: handled by _Checker._centres
    },
    "adaptation": {
        "mu": ("mu", positive(10.0)),
        "rho_p": ("rho_p", positive(0.003)),
        "rho_q": ("rho_q", positive(0.003)),
        "eps": ("eps", positive(0.01)),
        "a": ("a", positive(1.0)),
        "ramp": ("ramp", NumLeaf(2.0, lo=0.0, lo_open=False, cap=limits.GAIN)),
        "theta0": ("theta0", NumLeaf(0.0, lo=0.0, lo_open=False, cap=limits.GAIN)),
        "theta_max": ("theta_max", positive("none", words=("none",))),
    },
    "input": ("input_mode", ChoiceLeaf("auto", ("auto", "extend", "invert"))),
    "sample_time": ("sample_time", positive(0.001, floor=limits.SAMPLE_TIME_MIN)),
    "u0": ("u0", NumLeaf(0.0, cap=limits.MAGNITUDE)),
    "newton": {
        "max_iter": (
            "newton_max_iter",
            NumLeaf(20, lo=1.0, lo_open=False, integer=True, cap=limits.NEWTON_ITER),
        ),
        "tol": ("newton_tol", positive(1e-12, floor=limits.NEWTON_TOL_MIN)),
    },
    "filter": {
        "omega": ("filter_omega", positive(50.0)),
        "damping": ("filter_damping", positive(0.9)),
    },
    "fallback": (
        "fallback",
        NumLeaf(0.1, lo=0.0, hi=1.0, words=("hold",), floor=limits.FALLBACK_MIN),
    ),
    "transition": (
        "transition",
        NumLeaf("auto", lo=0.0, lo_open=False, words=("auto",), cap=limits.GAIN),
    ),
    "transition_match": (
        "transition_match",
        ChoiceLeaf("derivatives", ("derivatives", "value")),
    ),
    "flow": ("flow", ChoiceLeaf("compensated", ("compensated", "nominal"))),
    "quad_nodes": (
        "quad_nodes",
        NumLeaf(4, lo=1.0, hi=10.0, lo_open=False, hi_open=False, integer=True),
    ),
    "blf": {  # the gains of law blf (kept apart from fxt's, so one spec serves both laws)
        "k": ("blf_k", positive("auto", words=("auto",), cap=limits.GAIN)),
    },
}
#: The flattened controller keys, in the order of :class:`ControllerSettings`.
CONTROLLER_KEYS = tuple(f.name for f in fields(ControllerSettings))
#: actuator: section (docs/spec.md): magnitude and rate limits known to the law
ACTUATOR = {
    "max": positive(None, floor=limits.ACTUATOR_MIN),
    "rate": positive(None, floor=limits.ACTUATOR_MIN),
    "lag": NumLeaf(None, lo=0.0, lo_open=False, cap=limits.GAIN),
    "delay": NumLeaf(None, lo=0.0, lo_open=False, cap=limits.GAIN),
}
SIMULATION = {"t_final": positive(20.0), "mode": ChoiceLeaf("sampled", ("sampled", "continuous"))}
#: robustness: section (docs/spec.md, docs/robustness.md): settings and case keys
ROBUSTNESS = {
    "window": NumLeaf(10.0, lo=0.0, lo_open=False),
    "plant_step": positive(None),
    "seed": NumLeaf(0, lo=0.0, lo_open=False, integer=True),
    "t_final": positive(None),
}
CASE = {
    "sample_time": positive(None, floor=limits.SAMPLE_TIME_MIN),
    "saturation": positive(None),
    "saturation_factor": positive(None),
    "actuator_factor": positive(None),
    "params": positive(None),
    "noise_box": NumLeaf(None, lo=0.0, lo_open=False),
    "noise_hz": positive(None),
    "delay": NumLeaf(None, lo=0.0, hi=64.0, lo_open=False, hi_open=False, integer=True),
    "lag": NumLeaf(None, lo=0.0, lo_open=False),
    "adc_bits": NumLeaf(None, lo=1.0, hi=52.0, lo_open=False, hi_open=False, integer=True),
    "bias": NumLeaf(None, cap=limits.MAGNITUDE),
    "gain_drift": NumLeaf(None, lo=-1.0, cap=limits.MAGNITUDE),
    "gain_step": NumLeaf(None, lo=-1.0, cap=limits.MAGNITUDE),
    "gain_step_at": NumLeaf(None, lo=0.0, lo_open=False),
    "jitter": NumLeaf(None, lo=0.0, hi=1.0, lo_open=False),
}
NOISE = NumLeaf(None, lo=0.0, lo_open=False, cap=limits.MAGNITUDE)
RESOLUTION = positive(None)  # sensors.resolution: the quantum of a measured state
DELAY = NumLeaf(None, lo=0.0, lo_open=False, cap=limits.GAIN)  # sensors.delay (s)
SWEEP = {
    "count": NumLeaf(13, lo=1.0, lo_open=False, integer=True, cap=limits.SWEEP_COUNT),
    "span": NumLeaf(0.95, lo=0.0, hi=1.0, hi_open=False),
}
CAMPAIGN = {
    "samples": NumLeaf(100, lo=1.0, lo_open=False, integer=True, cap=limits.CAMPAIGN_SAMPLES),
    "seed": NumLeaf(0, lo=0.0, lo_open=False, integer=True),
    "t_final": positive(None),
    "model": ChoiceLeaf("true", ("true", "nominal")),
    "substeps": NumLeaf(1, lo=1.0, lo_open=False, integer=True, cap=limits.SUBSTEPS),
    "chunk": NumLeaf(None, lo=1.0, lo_open=False, integer=True),
}


def name_problem(name: str, c_only: bool) -> str | None:
    """Why ``name`` cannot name a state, input or parameter (or the problem: ``c_only``)."""
    if not IDENT.match(name):
        return f"'{name}' is not a valid name (letters, digits and _, not starting with a digit)"
    if name in C_KEYWORDS or keyword.iskeyword(name) or keyword.issoftkeyword(name):
        return f"'{name}' is a reserved word of C or Python"
    if c_only:
        return None
    if name in FUNCTIONS:
        return f"'{name}' is the name of a function"
    if name in RESERVED:
        return f"'{name}' is reserved ({RESERVED[name]})"
    return None
