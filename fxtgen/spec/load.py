"""Reading and validating a problem spec (YAML file or Python dict) into a :class:`Spec`.

Every value is checked against the schema below and every mistake is reported at its place,
``file:line:col: key: message``; all problems found in one pass are reported together.
``Spec.where`` maps each validated key path to its place: ``dynamics.x2``, ``box.x1``,
``initial_state[1]`` (list elements are 1-based, like the chain's steps), ``controller.kb``,
``controller.kb[2]``, ``controller.nn.nodes``. Every flattened controller key also has the
alias ``controller.<flat key>`` (``controller.nodes``, ``controller.newton_tol``), present even
for defaults (then without a line). Pure Python: no CasADi.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import keyword
import math
import numbers
import re
from collections.abc import Iterable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import yaml
from yaml.constructor import SafeConstructor

from fxtgen.errors import SpecError
from fxtgen.laws import FAMILIES
from fxtgen.model.cases import CASE_KEYS, PRESETS, REFERENCE_SHAPES, Case, Settings
from fxtgen.model.expr import FUNCTIONS, Expr, Num, names, to_text
from fxtgen.model.problem import PER_STEP_KEYS, Spec, Where
from fxtgen.model.settings import (
    ActuatorSettings,
    CampaignSettings,
    ControllerSettings,
    Distribution,
    SensorSettings,
    SimulationSettings,
)
from fxtgen.spec import limits
from fxtgen.spec.names import controller_name_problem
from fxtgen.spec.parser import constant_value, parse_expr

_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_C_KEYWORDS = frozenset(
    """
    auto break case char const continue default do double else enum extern float for goto if
    inline int long register restrict return short signed sizeof static struct switch typedef
    union unsigned void volatile while _Alignas _Alignof _Atomic _Bool _Complex _Generic
    _Imaginary _Noreturn _Static_assert _Thread_local alignas alignof bool constexpr false
    nullptr static_assert thread_local true typeof typeof_unqual
""".split()
)
_RESERVED = {"t": "time", "v": "the derivative of an extended input", "yd": "the reference"}
_TOP_KEYS = (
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
)
_REQUIRED = ("name", "states", "input", "dynamics", "reference", "initial_state", "box")


@dataclass(frozen=True)
class _Num:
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
class _Choice:
    """A word leaf of the schema."""

    default: str
    options: tuple[str, ...]


def _pos(
    default: object,
    words: tuple[str, ...] = (),
    cap: float = limits.GAIN,
    floor: float | None = None,
) -> _Num:
    """A leaf that must be > 0 (and at most ``cap``, at least ``floor``: the limits)."""
    return _Num(default, lo=0.0, words=words, cap=cap, floor=floor)


_SIZE = _Num(None, cap=limits.MAGNITUDE)  # box bounds, x(0), centre coordinates


#: controller schema: key -> (flattened key, leaf) or a nested mapping of the same.
_CONTROLLER: dict[str, object] = {
    "law": ("law", _Choice("fxt", tuple(FAMILIES))),
    "p": ("p", _Num(0.6, lo=0.0, hi=1.0, why="need 0 < p < 1 < q")),
    "q": ("q", _Num(5 / 3, lo=1.0, why="need 0 < p < 1 < q", cap=limits.Q_MAX)),
    "k": (
        "k",
        _Num(1.0, lo=0.5, lo_text="1/2", why="the contract requires k_i > 1/2", cap=limits.GAIN),
    ),
    "kp": ("kp", _pos(1.0)),
    "k_rate": ("k_rate", _Num(1.0, lo=0.0, lo_open=False, cap=limits.GAIN)),
    "kq": ("kq", _pos(1.0)),
    "gains": ("gains", _Choice("auto", ("auto", "spec"))),
    "kb": ("kb", _pos("auto", words=("auto",), cap=limits.MAGNITUDE)),
    "kb_floor": ("kb_floor", _pos(0.1, cap=limits.MAGNITUDE)),
    "kb_box": ("kb_box", _Num(1.0, lo=0.0, lo_open=False, cap=limits.GAIN)),
    "kb_ratio": ("kb_ratio", _Num(4.0, lo=1.0, why="kb_i must exceed |z_i(0)|", cap=limits.GAIN)),
    "coupling": ("coupling", _Choice("exact", ("exact", "paper"))),
    "compensation": ("compensation", _Choice("model", ("model", "none", "filter"))),
    "robust": ("robust", _Choice("tanh", ("tanh", "young", "sign"))),
    "nonsingular": None,  # {eps: e} or the word none: handled by _Checker._nonsingular
    "nn": {
        "nodes": ("nodes", _Num(5, lo=2.0, lo_open=False, integer=True, cap=limits.NODES)),
        "width": ("width", _pos(1.0, floor=limits.WIDTH_MIN)),
        "centres": None,  # list of lists: handled by _Checker._centres
    },
    "adaptation": {
        "mu": ("mu", _pos(10.0)),
        "rho_p": ("rho_p", _pos(0.003)),
        "rho_q": ("rho_q", _pos(0.003)),
        "eps": ("eps", _pos(0.01)),
        "a": ("a", _pos(1.0)),
        "ramp": ("ramp", _Num(2.0, lo=0.0, lo_open=False, cap=limits.GAIN)),
        "theta0": ("theta0", _Num(0.0, lo=0.0, lo_open=False, cap=limits.GAIN)),
        "theta_max": ("theta_max", _pos("none", words=("none",))),
    },
    "input": ("input_mode", _Choice("auto", ("auto", "extend", "invert"))),
    "sample_time": ("sample_time", _pos(0.001, floor=limits.SAMPLE_TIME_MIN)),
    "u0": ("u0", _Num(0.0, cap=limits.MAGNITUDE)),
    "newton": {
        "max_iter": (
            "newton_max_iter",
            _Num(20, lo=1.0, lo_open=False, integer=True, cap=limits.NEWTON_ITER),
        ),
        "tol": ("newton_tol", _pos(1e-12, floor=limits.NEWTON_TOL_MIN)),
    },
    "filter": {
        "omega": ("filter_omega", _pos(50.0)),
        "damping": ("filter_damping", _pos(0.9)),
    },
    "fallback": ("fallback", _Num(0.1, lo=0.0, hi=1.0, words=("hold",))),
    "transition": ("transition", _Num("auto", lo=0.0, lo_open=False, words=("auto",))),
    "flow": ("flow", _Choice("compensated", ("compensated", "nominal"))),
    "quad_nodes": (
        "quad_nodes",
        _Num(4, lo=1.0, hi=10.0, lo_open=False, hi_open=False, integer=True),
    ),
    "blf": {  # the gains of law blf (kept apart from fxt's, so one spec serves both laws)
        "k": ("blf_k", _pos("auto", words=("auto",), cap=limits.GAIN)),
    },
}
#: The flattened controller keys, in the order of :class:`ControllerSettings`.
CONTROLLER_KEYS = tuple(f.name for f in fields(ControllerSettings))
#: actuator: section (docs/spec.md): magnitude and rate limits known to the law
_ACTUATOR = {"max": _pos(None), "rate": _pos(None)}
_SIMULATION = {"t_final": _pos(20.0), "mode": _Choice("sampled", ("sampled", "continuous"))}
#: robustness: section (docs/spec.md, docs/robustness.md): settings and case keys
_ROBUSTNESS = {
    "window": _Num(10.0, lo=0.0, lo_open=False),
    "plant_step": _pos(None),
    "seed": _Num(0, lo=0.0, lo_open=False, integer=True),
    "t_final": _pos(None),
}
_CASE = {
    "sample_time": _pos(None),
    "saturation": _pos(None),
    "saturation_factor": _pos(None),
    "actuator_factor": _pos(None),
    "params": _pos(None),
    "noise_box": _Num(None, lo=0.0, lo_open=False),
    "noise_hz": _pos(None),
    "delay": _Num(None, lo=0.0, hi=64.0, lo_open=False, hi_open=False, integer=True),
    "lag": _Num(None, lo=0.0, lo_open=False),
    "adc_bits": _Num(None, lo=1.0, hi=52.0, lo_open=False, hi_open=False, integer=True),
    "bias": _Num(None, cap=limits.MAGNITUDE),
    "gain_drift": _Num(None, lo=-1.0, cap=limits.MAGNITUDE),
    "gain_step": _Num(None, lo=-1.0, cap=limits.MAGNITUDE),
    "gain_step_at": _Num(None, lo=0.0, lo_open=False),
    "jitter": _Num(None, lo=0.0, hi=1.0, lo_open=False),
}
_NOISE = _Num(None, lo=0.0, lo_open=False)
_SWEEP = {
    "count": _Num(13, lo=1.0, lo_open=False, integer=True),
    "span": _Num(0.95, lo=0.0, hi=1.0, hi_open=False),
}
_CAMPAIGN = {
    "samples": _Num(100, lo=1.0, lo_open=False, integer=True),
    "seed": _Num(0, lo=0.0, lo_open=False, integer=True),
    "t_final": _pos(None),
    "model": _Choice("true", ("true", "nominal")),
    "substeps": _Num(1, lo=1.0, lo_open=False, integer=True),
    "chunk": _Num(None, lo=1.0, lo_open=False, integer=True),
}


@dataclass
class _Item:
    """A value of the spec tree with its place.

    ``value`` is a scalar, a list of items or a dict of items; ``raw`` the scalar as written
    (None for non-text Python values); ``text``/``text_where`` the expression text and the
    file position of its first character.
    """

    value: object
    where: Where
    raw: str | None = None
    text: str | None = None
    text_where: Where | None = None
    key_where: Where | None = None


# -- building the located tree --------------------------------------------------------------


class _YamlTree:
    """Turns composed YAML nodes into :class:`_Item` trees (problems go to ``problems``)."""

    def __init__(self, text: str, file: str, problems: list[tuple[Where, str]]) -> None:
        self.text = text
        self.file = file
        self.problems = problems
        self.constructor = SafeConstructor()

    def _at(self, mark: yaml.Mark, key: str) -> Where:
        return Where(self.file, mark.line + 1, mark.column + 1, key)

    def item(self, node: yaml.Node, path: str, key_where: Where | None = None) -> _Item:
        where = self._at(node.start_mark, path)
        if isinstance(node, yaml.MappingNode):
            children: dict[str, _Item] = {}
            for knode, vnode in node.value:
                if not isinstance(knode, yaml.ScalarNode):
                    self.problems.append(
                        (self._at(knode.start_mark, path), "a key must be a plain name")
                    )
                    continue
                key = knode.value
                child = f"{path}.{key}" if path else key
                kw = self._at(knode.start_mark, child)
                if key in children:
                    first = children[key].key_where
                    self.problems.append(
                        (
                            kw,
                            f"duplicate key '{key}' (first given at line "
                            f"{first.line if first else '?'})",
                        )
                    )
                    continue
                children[key] = self.item(vnode, child, kw)
            return _Item(children, where, key_where=key_where)
        if isinstance(node, yaml.SequenceNode):
            return _Item(
                [self.item(v, f"{path}[{i}]") for i, v in enumerate(node.value, 1)],
                where,
                key_where=key_where,
            )
        try:
            value = self.constructor.construct_object(node)
        except yaml.YAMLError as exc:
            self.problems.append((where, f"unsupported YAML value: {exc}"))
            value = node.value
        text, text_where = self._source_text(node, path)
        return _Item(value, where, node.value, text, text_where, key_where)

    def _source_text(self, node: yaml.ScalarNode, path: str) -> tuple[str, Where]:
        """The scalar as laid out in the file (so that token positions are exact).

        Quotes and block indicators are blanked and the text is padded to its start column;
        if that changes the scalar's content (escapes), the YAML value is used instead.
        """
        start, end = node.start_mark, node.end_mark
        if start.line == end.line and node.style is None:
            return node.value, self._at(start, path)
        chunk = list(self.text[start.index : end.index])
        if node.style in ('"', "'") and chunk:
            chunk[0] = " "
            if chunk[-1] == node.style:
                chunk[-1] = " "
        elif node.style in ("|", ">"):
            for i, ch in enumerate(chunk):
                if ch == "\n":
                    break
                chunk[i] = " "
        laid_out = " " * start.column + "".join(chunk)
        if "".join(laid_out.split()) == "".join(node.value.split()):
            return laid_out, Where(self.file, start.line + 1, 1, path)
        first_col = start.column + (2 if node.style in ('"', "'") else 1)
        return node.value, Where(self.file, start.line + 1, first_col, path)


def _python_item(value: object, path: str, source: str) -> _Item:
    """The :class:`_Item` tree of a plain Python value (places name only the key)."""
    where = Where(source, 0, 0, path)
    if isinstance(value, dict):
        children = {}
        for key, child in value.items():
            name = str(key)
            sub = f"{path}.{name}" if path else name
            children[name] = _python_item(child, sub, source)
            children[name].key_where = Where(source, 0, 0, sub)
        return _Item(children, where)
    if isinstance(value, (list, tuple)):
        return _Item(
            [_python_item(v, f"{path}[{i}]", source) for i, v in enumerate(value, 1)], where
        )
    if isinstance(value, str):
        return _Item(value, where, value, value, where)
    return _Item(value, where)


# -- validation -------------------------------------------------------------------------------


def _suggest(word: str, candidates: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(candidates), n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _fmt(value: float) -> str:
    return f"{value:g}"


def _kind(item: _Item) -> str:
    if isinstance(item.value, dict):
        return "a mapping"
    if isinstance(item.value, list):
        return "a list"
    if item.value is None:
        return "nothing"
    if isinstance(item.value, bool):
        return f"the boolean {item.raw or item.value}"
    return repr(item.raw if item.raw is not None else item.value)


class _Checker:
    """Validates an :class:`_Item` tree; collects problems and places."""

    def __init__(self, problems: list[tuple[Where, str]], source: str) -> None:
        self.problems = problems
        self.source = source
        self.where: dict[str, Where] = {}

    def err(self, where: Where, message: str) -> None:
        self.problems.append((where, message))

    def at(self, key: str, where: Where) -> None:
        self.where[key] = where

    # generic leaves

    def mapping(
        self, item: _Item, valid: Iterable[str], required: Iterable[str] = (), what: str = "keys"
    ) -> dict[str, _Item] | None:
        """The known keys of a mapping (null = empty); unknown/missing keys are reported."""
        valid = list(valid)
        if item.value is None:
            item = _Item({}, item.where)
        if not isinstance(item.value, dict):
            self.err(
                item.where, f"expected a mapping with {what} {', '.join(valid)}, got {_kind(item)}"
            )
            return None
        if item.where.key:
            self.at(item.where.key, item.where)
        known = {}
        for key, child in item.value.items():
            if key in valid:
                known[key] = child
            else:
                self.err(
                    child.key_where or child.where,
                    f"unknown key '{key}'{_suggest(key, valid)}; valid {what}: {', '.join(valid)}",
                )
        for key in required:
            if key not in item.value:
                path = f"{item.where.key}.{key}" if item.where.key else key
                self.err(
                    Where(item.where.file, item.where.line, item.where.col, path),
                    f"missing required key '{key}'",
                )
        return known

    def number(self, item: _Item, leaf: _Num | None = None) -> float | int | str | None:
        """A finite number (or a constant expression string) within ``leaf``'s range."""
        leaf = leaf or _Num(None)
        value = item.value
        if isinstance(value, str) and value.strip() in leaf.words:
            self.at(item.where.key, item.where)
            return value.strip()
        words = "".join(f" or '{w}'" for w in leaf.words)
        if isinstance(value, bool) or value is None or isinstance(value, (list, dict)):
            self.err(item.where, f"expected {leaf.describe()}{words}, got {_kind(item)}")
            return None
        if isinstance(value, str):
            if leaf.words and _IDENT.match(value.strip()):
                self.err(
                    item.where,
                    f"expected {leaf.describe()}{words}, got {value.strip()!r}"
                    f"{_suggest(value.strip(), leaf.words)}",
                )
                return None
            try:
                tree = parse_expr(item.text or value, set(), item.text_where or item.where)
                value = constant_value(tree, item.where)
            except SpecError as exc:
                self.problems.extend(exc.problems)
                return None
        elif not isinstance(value, numbers.Real):
            self.err(item.where, f"expected {leaf.describe()}{words}, got {_kind(item)}")
            return None
        value = float(value)
        shown = (item.raw or "").strip() or _fmt(value)
        if not math.isfinite(value):
            self.err(item.where, f"{shown} is not a finite number")
            return None
        if leaf.integer and not value.is_integer():
            self.err(item.where, f"expected an integer, got {shown}")
            return None
        short = item.where.key.rsplit(".", 1)[-1].split("[")[0]
        reason = leaf.why or f"{short} must be {leaf.describe()}"
        if leaf.lo is not None and (value <= leaf.lo if leaf.lo_open else value < leaf.lo):
            op = ">" if leaf.lo_open else ">="
            self.err(item.where, f"{shown} is not {op} {leaf.lo_text or _fmt(leaf.lo)} ({reason})")
            return None
        if leaf.hi is not None and (value >= leaf.hi if leaf.hi_open else value > leaf.hi):
            op = "<" if leaf.hi_open else "<="
            self.err(item.where, f"{shown} is not {op} {_fmt(leaf.hi)} ({reason})")
            return None
        if leaf.cap is not None and abs(value) > leaf.cap:
            size = short if leaf.lo is not None and leaf.lo >= 0 else f"|{short}|"
            self.err(
                item.where,
                f"{shown} is beyond the limit {size} <= {_fmt(leaf.cap)} (docs/spec.md, Limits)",
            )
            return None
        if leaf.floor is not None and abs(value) < leaf.floor:
            self.err(
                item.where,
                f"{shown} is below the limit {short} >= {_fmt(leaf.floor)} (docs/spec.md, Limits)",
            )
            return None
        self.at(item.where.key, item.where)
        return int(value) if leaf.integer else value

    def choice(self, item: _Item, leaf: _Choice) -> str | None:
        word = item.raw.strip() if isinstance(item.raw, str) else None
        if word not in leaf.options:
            got = repr(word) if word else _kind(item)
            self.err(
                item.where,
                f"{got} is not one of {', '.join(leaf.options)}"
                f"{_suggest(word or '', leaf.options)}",
            )
            return None
        self.at(item.where.key, item.where)
        return word

    def identifier(self, item: _Item, what: str, c_only: bool = False) -> str | None:
        """A name usable in expressions and in generated C (``c_only``: C rules only)."""
        if (
            not isinstance(item.raw, str)
            or item.value is None
            or isinstance(item.value, (list, dict))
        ):
            self.err(item.where, f"expected {what} (a name such as x1), got {_kind(item)}")
            return None
        name = item.raw.strip()
        problem = _name_problem(name, c_only)
        if problem:
            self.err(item.where, f"{what}: {problem}")
            return None
        self.at(item.where.key, item.where)
        return name

    def expression(
        self, item: _Item, allowed: set[str], hints: dict[str, str] | None = None
    ) -> Expr | None:
        """An expression tree using only ``allowed`` names."""
        value = item.value
        if isinstance(value, Expr):
            bad = sorted(names(value) - allowed)
            if bad:
                self.err(
                    item.where,
                    f"unknown name '{bad[0]}'; valid names here: {', '.join(sorted(allowed))}",
                )
                return None
            self.at(item.where.key, item.where)
            return value
        if isinstance(value, numbers.Real) and not isinstance(value, bool) and item.raw is None:
            self.at(item.where.key, item.where)
            return Num(float(value))
        if item.text is None or isinstance(value, (list, dict)):
            self.err(item.where, f"expected an expression, got {_kind(item)}")
            return None
        where = item.text_where or item.where
        try:
            tree = parse_expr(item.text, allowed, where, hints)
        except SpecError as exc:
            self.problems.extend(exc.problems)
            return None
        self.at(item.where.key, item.where)
        return tree

    # sections

    def names_list(self, item: _Item) -> list[str] | None:
        if not isinstance(item.value, list) or not item.value:
            self.err(
                item.where,
                f"expected a non-empty list of state names such as [x1, x2], got {_kind(item)}",
            )
            return None
        out: list[str] = []
        ok = True
        for child in item.value:
            name = self.identifier(child, "state name")
            if name is None:
                ok = False
            elif name in out:
                self.err(child.where, f"duplicate state '{name}'")
                ok = False
            else:
                out.append(name)
        self.at(item.where.key, item.where)
        return out if ok else None

    def parameters(self, item: _Item | None, taken: set[str]) -> tuple[dict[str, float], set[str]]:
        """Parameter values, and every parameter name written (valid or not)."""
        if item is None:
            return {}, set()
        found = {} if item.value is None else item.value
        if not isinstance(found, dict):
            self.err(item.where, f"expected a mapping name -> number, got {_kind(item)}")
            return {}, set()
        values: dict[str, float] = {}
        for key, child in found.items():
            kw = child.key_where or child.where
            problem = _name_problem(key, False)
            if problem:
                self.err(kw, f"parameter name: {problem}")
            elif key in taken:
                self.err(kw, f"parameter '{key}' has the name of a state or of the input")
            value = self.number(child)
            if value is not None and not problem and key not in taken:
                values[key] = float(value)
        self.at(item.where.key, item.where)
        return values, set(found)

    def exprs_per_state(
        self,
        item: _Item,
        states: list[str],
        allowed: set[str],
        hints: dict[str, str],
        complete: bool,
    ) -> dict[str, Expr] | None:
        """One expression per state (all of them when ``complete``)."""
        if not isinstance(item.value, dict):
            self.err(
                item.where,
                f"expected a mapping state -> expression for "
                f"{', '.join(states)}, got {_kind(item)}",
            )
            return None
        out: dict[str, Expr] = {}
        ok = True
        for key, child in item.value.items():
            if key not in states:
                self.err(
                    child.key_where or child.where,
                    f"'{key}' is not a state{_suggest(key, states)}; states: {', '.join(states)}",
                )
                ok = False
                continue
            tree = self.expression(child, allowed, hints)
            if tree is None:
                ok = False
            else:
                out[key] = tree
        missing = [s for s in states if s not in item.value]
        if complete and missing:
            self.err(
                item.where,
                f"missing an expression for {', '.join(missing)} (one entry "
                f"per state: {', '.join(states)})",
            )
            ok = False
        self.at(item.where.key, item.where)
        return out if ok else None

    def number_list(self, item: _Item, count: int, what: str) -> list[float] | None:
        if not isinstance(item.value, list) or len(item.value) != count:
            got = f"{len(item.value)} values" if isinstance(item.value, list) else _kind(item)
            self.err(item.where, f"expected {count} numbers ({what}), got {got}")
            return None
        values = [self.number(child, _SIZE) for child in item.value]
        self.at(item.where.key, item.where)
        return None if any(v is None for v in values) else [float(v) for v in values]

    def box(self, item: _Item, states: list[str], inp: str) -> dict[str, tuple[float, float]]:
        valid = [*states, "yd", inp]
        found = self.mapping(item, valid, what="keys (the states, yd, the input)")
        out: dict[str, tuple[float, float]] = {}
        if found is None:
            return out
        missing = [s for s in states if s not in found]
        if missing:
            self.err(
                item.where, f"missing the box of {', '.join(missing)} (every state needs [lo, hi])"
            )
        for key, child in found.items():
            pair = self.number_list(child, 2, "[lo, hi]")
            if pair is None:
                continue
            if not pair[0] < pair[1]:
                self.err(child.where, f"[{_fmt(pair[0])}, {_fmt(pair[1])}]: need lo < hi")
                continue
            out[key] = (pair[0], pair[1])
        return out

    def controller(self, item: _Item | None) -> ControllerSettings:
        """The `controller:` section, flattened (the keys of :class:`ControllerSettings`)."""
        flat: dict[str, object] = {}
        self._section(item, _CONTROLLER, "controller", flat)
        for key in CONTROLLER_KEYS:
            self.where.setdefault(
                f"controller.{key}", Where(self.source, 0, 0, f"controller.{key}")
            )
        if item is not None and flat["law"] is not None:
            self._law_options(item, flat)
        return ControllerSettings(**flat)  # type: ignore[arg-type]  # checked by the schema

    def _law_options(self, item: _Item, flat: dict[str, object]) -> None:
        """Keys the chosen law family has no use for are errors, not silently ignored."""
        family = FAMILIES[flat["law"]]
        given = item.value if isinstance(item.value, dict) else {}
        for key, why in family.excluded.items():
            if key in given:
                self.err(
                    given[key].key_where or given[key].where,
                    f"does not apply to law {family.name}: {why}",
                )
        comp = flat["compensation"]
        if comp is not None and comp not in family.compensations:
            self.err(
                self.where["controller.compensation"],
                f"{comp!r} is not available with law {family.name} (use "
                f"{', '.join(family.compensations)})",
            )

    def _section(
        self, item: _Item | None, schema: dict[str, object], path: str, flat: dict[str, object]
    ) -> None:
        found = {} if item is None else self.mapping(item, schema) or {}
        for key, entry in schema.items():
            child = found.get(key)
            sub = f"{path}.{key}"
            if isinstance(entry, dict):
                self._section(child, entry, sub, flat)
            elif entry is None:
                getattr(self, f"_{key}")(child, flat)
            else:
                name, leaf = entry
                flat[name] = leaf.default if child is None else self._leaf(child, name, leaf)
                if child is not None:
                    self.where[f"controller.{name}"] = child.where

    def _leaf(self, item: _Item, name: str, leaf: _Num | _Choice) -> object:
        if isinstance(leaf, _Choice):
            return self.choice(item, leaf)
        if name in PER_STEP_KEYS and isinstance(item.value, list):
            if not item.value:
                self.err(item.where, "expected a number or a non-empty list (one value per step)")
                return None
            values = [self.number(child, leaf) for child in item.value]
            for i, child in enumerate(item.value, 1):
                self.where[f"controller.{name}[{i}]"] = child.where
            self.at(item.where.key, item.where)
            return tuple(values)
        return self.number(item, leaf)

    def _nonsingular(self, item: _Item | None, flat: dict[str, object]) -> None:
        leaf = _pos(0.05, cap=limits.NONSINGULAR_EPS)
        flat["nonsingular_eps"] = leaf.default
        if item is None or item.value is None:
            return
        self.where["controller.nonsingular_eps"] = item.where
        if isinstance(item.raw, str) and item.raw.strip() == "none":
            self.at(item.where.key, item.where)
            flat["nonsingular_eps"] = None
            return
        if not isinstance(item.value, dict):
            self.err(
                item.where, f"expected {{eps: <number > 0>}} or the word none, got {_kind(item)}"
            )
            return
        found = self.mapping(item, ("eps",)) or {}
        if "eps" in found:
            flat["nonsingular_eps"] = self.number(found["eps"], leaf)
            self.where["controller.nonsingular_eps"] = found["eps"].where

    def _centres(self, item: _Item | None, flat: dict[str, object]) -> None:
        flat["centres"] = None
        if item is None or item.value is None:
            return
        self.where["controller.centres"] = item.where
        rows = item.value
        if (
            not isinstance(rows, list)
            or not rows
            or not all(isinstance(r.value, list) and r.value for r in rows)
        ):
            self.err(
                item.where,
                "expected a non-empty list of centres, each a non-empty list "
                "of numbers (one coordinate per feature), e.g. [[0, 0], [1, 1]]",
            )
            return
        width = len(rows[0].value)
        centres = []
        for row in rows:
            if len(row.value) != width:
                self.err(
                    row.where,
                    f"this centre has {len(row.value)} coordinates, the first "
                    f"has {width}: all centres need the same number",
                )
            centres.append(tuple(self.number(c, _SIZE) for c in row.value))
        self.at(item.where.key, item.where)
        if not any(v is None for row in centres for v in row):
            flat["centres"] = tuple(centres)

    def actuator(self, item: _Item | None) -> ActuatorSettings:
        """The `actuator:` section: {max: U, rate: R}, both optional (None: no limit)."""
        found = {} if item is None or item.value is None else (self.mapping(item, _ACTUATOR) or {})
        values = {
            key: None if key not in found else self.number(found[key], leaf)
            for key, leaf in _ACTUATOR.items()
        }
        return ActuatorSettings(**values)  # type: ignore[arg-type]  # checked by the schema

    def sensors(self, item: _Item | None, states: list[str]) -> SensorSettings:
        """The `sensors:` section: noise: sigma or [sigma_1..sigma_n] (absolute std of each
        measured state); no noise when absent."""
        if item is None or item.value is None:
            return SensorSettings()
        found = self.mapping(item, ["noise"]) or {}
        if "noise" not in found:
            return SensorSettings()
        noise = self._noise(found["noise"], states)
        if noise is None or not any(noise if isinstance(noise, tuple) else (noise,)):
            return SensorSettings()  # every sigma 0: no noise, the law of a spec without it
        return SensorSettings(noise if isinstance(noise, tuple) else (noise,) * len(states))

    def simulation(self, item: _Item | None) -> SimulationSettings:
        """The `simulation:` section."""
        return SimulationSettings(**self._settings(item, _SIMULATION, "simulation"))

    def _settings(
        self, item: _Item | None, schema: dict, path: str, extra: tuple[str, ...] = ()
    ) -> dict[str, Any]:
        """The leaves of a flat section, the schema's defaults for those not given."""
        found = {} if item is None else self.mapping(item, [*schema, *extra]) or {}
        out: dict[str, Any] = {}
        for key, leaf in schema.items():
            child = found.get(key)
            if child is None:
                out[key] = leaf.default
                self.where.setdefault(f"{path}.{key}", Where(self.source, 0, 0, f"{path}.{key}"))
            elif isinstance(leaf, _Choice):
                out[key] = self.choice(child, leaf)
            else:
                out[key] = self.number(child, leaf)
        return out

    def robustness(self, item: _Item | None, states: list[str]) -> Settings | None:
        """The `robustness:` section: settings, and optionally the list of cases."""
        if item is None:
            return None
        found = self.mapping(item, [*_ROBUSTNESS, "cases"]) or {}
        values = {
            key: self.number(found[key], leaf) if key in found else leaf.default
            for key, leaf in _ROBUSTNESS.items()
        }
        settings = Settings(**values)
        if "cases" not in found:
            return settings
        cases_item = found["cases"]
        if not isinstance(cases_item.value, list) or not cases_item.value:
            self.err(
                cases_item.where,
                f"expected a non-empty list of cases (names of the "
                f"defaults: {', '.join(PRESETS)}, or mappings with "
                f"name: and {', '.join(CASE_KEYS)}), got "
                f"{_kind(cases_item)}",
            )
            return settings
        cases: list[Case] = []
        for child in cases_item.value:
            case = self._case(child, states)
            if case is not None and case.name in [c.name for c in cases]:
                self.err(child.where, f"duplicate case name '{case.name}'")
            elif case is not None:
                cases.append(case)
        self.at(cases_item.where.key, cases_item.where)
        return Settings(**{**values, "cases": tuple(cases)})

    def _case(self, item: _Item, states: list[str]) -> Case | None:
        """A default case by name, or a mapping {name, <departures>} (fields of Case)."""
        if not isinstance(item.value, (dict, list)):
            word = str(item.raw if item.raw is not None else item.value).strip()
            if word not in PRESETS:
                self.err(
                    item.where,
                    f"unknown case '{word}'{_suggest(word, PRESETS)}; the "
                    f"default cases: {', '.join(PRESETS)} (or a mapping with "
                    f"name: and {', '.join(CASE_KEYS)})",
                )
                return None
            return PRESETS[word]
        found = self.mapping(item, ["name", *CASE_KEYS], ["name"])
        if found is None or "name" not in found:
            return None
        name_item = found["name"]
        name = str(name_item.raw if name_item.raw is not None else name_item.value).strip()
        if isinstance(name_item.value, (dict, list)) or not re.fullmatch(r"[A-Za-z0-9_.+-]+", name):
            self.err(name_item.where, "a case name is letters, digits and _ . + - (it names files)")
            return None
        out: dict[str, object] = {"name": name}
        ok = True
        for key, child in found.items():
            if key == "name":
                continue
            if key in _CASE:
                value = self.number(child, _CASE[key])
            elif key == "plant":
                value = self.choice(child, _Choice("true", ("true", "nominal")))
            elif key == "noise":
                value = self._noise(child, states)
            elif key == "disturbance":
                value = self.expression(
                    child, {"t"}, {s: "a disturbance depends on t only" for s in states}
                )
            elif key == "reference":
                word = str(child.raw if child.raw is not None else child.value).strip()
                value = (
                    word
                    if word in REFERENCE_SHAPES
                    else self.expression(
                        child, {"t"}, {s: "a reference depends on t only" for s in states}
                    )
                )
            else:
                value = self._sweep(child)
            ok = ok and value is not None
            out[key] = value
        given = [k for k in ("saturation", "saturation_factor", "actuator_factor") if k in out]
        if "saturation" in given and len(given) > 1:
            self.err(
                item.where, f"give saturation (a level) or a factor, not both ({', '.join(given)})"
            )
            ok = False
        return Case(**out) if ok else None

    def _noise(self, item: _Item, states: list[str]) -> float | tuple[float, ...] | None:
        if not isinstance(item.value, list):
            value = self.number(item, _NOISE)
            return None if value is None else float(value)
        if len(item.value) != len(states):
            self.err(
                item.where,
                f"expected one sigma per state ({', '.join(states)}), got {len(item.value)} values",
            )
            return None
        values = [self.number(child, _NOISE) for child in item.value]
        self.at(item.where.key, item.where)
        return None if any(v is None for v in values) else tuple(float(v) for v in values)

    def _sweep(self, item: _Item) -> tuple[int, float] | None:
        found = self.mapping(item, _SWEEP)
        if found is None:
            return None
        values = [
            self.number(found[k], leaf) if k in found else leaf.default
            for k, leaf in _SWEEP.items()
        ]
        return None if None in values else (int(values[0]), float(values[1]))

    def campaign(
        self,
        item: _Item | None,
        states: list[str],
        params: dict[str, float],
        initial: list[float] | None,
        plant_params: dict[str, float],
    ) -> CampaignSettings:
        """The `campaign:` section: the settings of _CAMPAIGN and `vary: {name: law}`."""
        out = self._settings(item, _CAMPAIGN, "campaign", ("vary",))
        vary = self._vary(item, states, params, initial, plant_params, out["model"])
        return CampaignSettings(**out, vary=vary)

    def _vary(
        self,
        item: _Item | None,
        states: list[str],
        params: dict[str, float],
        initial: list[float] | None,
        plant_params: dict[str, float],
        model: str | None,
    ) -> dict[str, Distribution]:
        """`campaign.vary: {name: law}`, each law checked against what it varies."""
        from fxtgen.spec.scenarios import check_varied, parse_distribution

        vary_item = item.value.get("vary") if item and isinstance(item.value, dict) else None
        out: dict[str, Distribution] = {}
        if vary_item is None or vary_item.value is None or not states:
            return out
        if not isinstance(vary_item.value, dict):
            self.err(
                vary_item.where, f"expected a mapping name -> distribution, got {_kind(vary_item)}"
            )
            return out
        values = {**params, **plant_params} if model == "true" else params
        for key, child in vary_item.value.items():
            text = child.raw if isinstance(child.raw, str) else None
            if (
                text is None
                and isinstance(child.value, numbers.Real)
                and not isinstance(child.value, bool)
            ):
                text = repr(float(child.value))
            where = child.text_where or child.where
            try:
                if text is None:
                    raise SpecError(
                        child.where,
                        f"expected a distribution such as "
                        f"uniform(0, 1) or a number, got "
                        f"{_kind(child)}",
                    )
                dist = parse_distribution(text, where)
                check_varied(
                    key,
                    dist,
                    states,
                    params,
                    initial or [0.0] * len(states),
                    values,
                    child.key_where or child.where,
                )
            except SpecError as exc:
                self.problems.extend(exc.problems)
                continue
            self.at(child.where.key, child.where)
            out[key] = dist
        return out


def _name_problem(name: str, c_only: bool) -> str | None:
    """Why ``name`` cannot name a state, input or parameter (or the problem: ``c_only``)."""
    if not _IDENT.match(name):
        return f"'{name}' is not a valid name (letters, digits and _, not starting with a digit)"
    if name in _C_KEYWORDS or keyword.iskeyword(name) or keyword.issoftkeyword(name):
        return f"'{name}' is a reserved word of C or Python"
    if c_only:
        return None
    if name in FUNCTIONS:
        return f"'{name}' is the name of a function"
    if name in _RESERVED:
        return f"'{name}' is reserved ({_RESERVED[name]})"
    return None


def _check(root: _Item, problems: list[tuple[Where, str]], source: str, text_hash: str) -> Spec:
    """Validate the whole tree; raise every problem at once."""
    ck = _Checker(problems, source)
    top = ck.mapping(root, _TOP_KEYS, _REQUIRED)
    if top is None:
        raise SpecError.many(problems)
    get = top.get
    name = ck.identifier(get("name"), "name", c_only=True) if get("name") else None
    if name and controller_name_problem(name):
        ck.err(get("name").where, f"name: {controller_name_problem(name)}")
        name = None
    states = ck.names_list(get("states")) if get("states") else None
    inp = ck.identifier(get("input"), "input name") if get("input") else None
    if states and inp in states:
        ck.err(get("input").where, f"the input '{inp}' has the name of a state")
        inp = None
    params, param_names = ck.parameters(get("parameters"), set(states or ()) | {inp})

    dynamics: dict[str, Expr] | None = None
    plant: dict[str, Expr] | None = None
    plant_params: dict[str, float] = {}
    initial: list[float] | None = None
    box: dict[str, tuple[float, float]] = {}
    if states and inp:
        model = set(states) | {inp} | param_names
        if get("dynamics"):
            dynamics = ck.exprs_per_state(
                get("dynamics"),
                states,
                model,
                {
                    "t": "the nominal model (dynamics) must be time-invariant; time-varying "
                    "disturbances belong in plant:"
                },
                complete=True,
            )
        if get("plant") and get("plant").value is not None:
            plant, plant_params = _plant(ck, get("plant"), states, model | {"t"}, params)
        if get("initial_state"):
            initial = ck.number_list(
                get("initial_state"), len(states), f"one per state {', '.join(states)}"
            )
        if get("box"):
            box = ck.box(get("box"), states, inp)
    reference = None
    if get("reference"):
        ref = get("reference")
        if not (isinstance(ref.raw, str) and ref.raw.strip() == "input"):
            why = "the reference may depend only on t and the parameters"
            hints = {s: why for s in [*(states or ()), inp] if s}
            reference = ck.expression(ref, {"t"} | param_names, hints)
        else:
            ck.at("reference", ref.where)
    controller = ck.controller(get("controller"))
    simulation = ck.simulation(get("simulation"))
    actuator = ck.actuator(get("actuator"))
    sensors = ck.sensors(get("sensors"), states or [])
    _sampling(ck, controller, simulation)
    robustness = ck.robustness(get("robustness"), states or [])
    campaign = ck.campaign(get("campaign"), states or [], params, initial, plant_params)
    if problems:
        raise SpecError.many(problems)
    assert name and states and inp and dynamics is not None and initial is not None
    return Spec(
        name=name,
        states=tuple(states),
        input=inp,
        parameters=params,
        dynamics=tuple(dynamics[s] for s in states),
        plant=None if plant is None else tuple(plant.get(s, dynamics[s]) for s in states),
        plant_parameters=plant_params,
        reference=reference,
        initial_state=tuple(initial),
        box=box,
        controller=controller,
        simulation=simulation,
        source=source,
        text_hash=text_hash,
        where=ck.where,
        robustness=robustness,
        campaign=campaign,
        actuator=actuator,
        sensors=sensors,
    )


def _sampling(ck: _Checker, controller: ControllerSettings, simulation: SimulationSettings) -> None:
    """The closed loop has at least one and at most :data:`limits.SAMPLES` samples."""
    h, t_final = controller.sample_time, simulation.t_final
    if not isinstance(h, float | int) or not isinstance(t_final, float | int):
        return
    where = ck.where["controller.sample_time"]
    if not where.line:
        where = ck.where["simulation.t_final"]
    if h > t_final:
        ck.err(
            where,
            f"sample_time = {_fmt(h)} is longer than simulation.t_final = "
            f"{_fmt(t_final)}: not one sample would be simulated",
        )
    elif t_final / h > limits.SAMPLES:
        ck.err(
            where,
            f"simulation.t_final / sample_time = {t_final / h:.3g} samples, beyond "
            f"the limit of {limits.SAMPLES:g} (docs/spec.md, Limits)",
        )


def _plant(
    ck: _Checker, item: _Item, states: list[str], allowed: set[str], params: dict[str, float]
) -> tuple[dict[str, Expr] | None, dict[str, float]]:
    """The `plant:` section: short form state -> expr, or {parameters, dynamics}."""
    if not isinstance(item.value, dict):
        ck.err(
            item.where,
            f"expected a mapping (state -> expression, or parameters: and "
            f"dynamics:), got {_kind(item)}",
        )
        return None, {}
    if not ({"parameters", "dynamics"} & set(item.value)):
        return ck.exprs_per_state(item, states, allowed, {}, complete=False), {}
    found = ck.mapping(item, ("parameters", "dynamics")) or {}
    overrides: dict[str, float] = {}
    if "parameters" in found:
        p_item = found["parameters"]
        if not isinstance(p_item.value, dict):
            ck.err(p_item.where, f"expected a mapping parameter -> number, got {_kind(p_item)}")
        else:
            for key, child in p_item.value.items():
                if key not in params:
                    listing = (
                        f"parameters: {', '.join(params)}"
                        if params
                        else "the model has no parameters"
                    )
                    ck.err(
                        child.key_where or child.where,
                        f"'{key}' is not a parameter of the model{_suggest(key, params)}; "
                        f"the plant can only override existing ones ({listing})",
                    )
                    continue
                value = ck.number(child)
                if value is not None:
                    overrides[key] = float(value)
            ck.at(p_item.where.key, p_item.where)
    plant = None
    if "dynamics" in found:
        plant = ck.exprs_per_state(found["dynamics"], states, allowed, {}, complete=False)
        for key in plant or {}:
            ck.where[f"plant.{key}"] = ck.where[f"plant.dynamics.{key}"]
    return plant, overrides


# -- public entry points -------------------------------------------------------------------


def _yaml_bounds(text: str, source: str) -> None:
    """Refuse YAML nesting deeper than :data:`limits.YAML_DEPTH` or expanding (aliases
    counted as the node they name) to more than :data:`limits.YAML_NODES` nodes, from the
    event stream, before anything is built."""
    open_sizes: list[list] = []  # [anchor, expanded size] of each open collection
    sizes: dict[str, int] = {}  # anchor -> expanded size of the node it names
    expanded = 0

    def add(size: int, mark: yaml.Mark) -> None:
        nonlocal expanded
        expanded += size
        if open_sizes:
            open_sizes[-1][1] += size
        if expanded > limits.YAML_NODES:
            raise SpecError(
                Where(source, mark.line + 1, mark.column + 1),
                f"the YAML expands to more than {limits.YAML_NODES} nodes (aliases "
                "count as the node they name), the limit",
            )

    for ev in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(ev, yaml.CollectionStartEvent):
            if len(open_sizes) >= limits.YAML_DEPTH:
                raise SpecError(
                    Where(source, ev.start_mark.line + 1, ev.start_mark.column + 1),
                    f"the YAML nests deeper than the limit of {limits.YAML_DEPTH} levels",
                )
            add(1, ev.start_mark)
            open_sizes.append([ev.anchor, 1])
        elif isinstance(ev, yaml.CollectionEndEvent):
            anchor, size = open_sizes.pop()
            if open_sizes:
                open_sizes[-1][1] += size - 1
            if anchor:
                sizes[anchor] = size
        elif isinstance(ev, yaml.ScalarEvent):
            add(1, ev.start_mark)
            if ev.anchor:
                sizes[ev.anchor] = 1
        elif isinstance(ev, yaml.AliasEvent):
            add(sizes.get(ev.anchor, 1), ev.start_mark)


def spec_from_text(text: str, source: str = "<string>") -> Spec:
    """Parse and validate spec ``text``; ``source`` names the file in messages."""
    if len(text) > limits.SPEC_BYTES:
        raise SpecError(
            Where(source),
            f"the spec has {len(text)} characters, more than the limit of {limits.SPEC_BYTES}",
        )
    try:
        _yaml_bounds(text, source)
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = Where(source, mark.line + 1, mark.column + 1) if mark else Where(source)
        detail = f"{exc.context}, {exc.problem}" if exc.context else str(exc.problem)
        raise SpecError(where, f"YAML syntax error: {detail}") from None
    except yaml.YAMLError as exc:
        raise SpecError(Where(source), f"YAML error: {exc}") from None
    text_hash = hashlib.sha256(text.encode()).hexdigest()
    if node is None:
        raise SpecError(
            Where(source, 1, 1),
            f"the spec is empty: expected a mapping with keys {', '.join(_TOP_KEYS)}",
        )
    problems: list[tuple[Where, str]] = []
    root = _YamlTree(text, source, problems).item(node, "")
    return _check(root, problems, source, text_hash)


def load_spec(path: str | Path) -> Spec:
    """Read and validate the YAML spec file at ``path``."""
    try:
        with open(path, "rb") as f:
            data = f.read(limits.SPEC_BYTES + 1)
        if len(data) > limits.SPEC_BYTES:
            raise SpecError(
                Where(str(path)), f"the spec is larger than the limit of {limits.SPEC_BYTES} bytes"
            )
        text = data.decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(Where(str(path)), f"cannot read the spec: {exc}") from None
    return spec_from_text(text, str(path))


def _json_default(value: object) -> object:
    if isinstance(value, Expr):
        return to_text(value)
    if isinstance(value, numbers.Real):
        return float(value)
    return str(value)


def spec_from_dict(data: dict, source: str = "<python>") -> Spec:
    """Validate a spec given as Python data (same schema; expressions as text or trees)."""
    dump = json.dumps(data, sort_keys=True, default=_json_default, separators=(",", ":"))
    problems: list[tuple[Where, str]] = []
    return _check(
        _python_item(data, "", source), problems, source, hashlib.sha256(dump.encode()).hexdigest()
    )
