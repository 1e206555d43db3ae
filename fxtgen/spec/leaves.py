"""Checking the leaves of a spec tree against the schema: mappings (unknown and missing keys),
numbers (ranges, limits, constant expressions), words, names and expressions. Every problem is
collected with its place, and every validated key's place is kept (``Spec.where``).
"""

from __future__ import annotations

import difflib
import math
import numbers
from collections.abc import Iterable

from fxtgen.errors import SpecError
from fxtgen.model.expr import Expr, Num, names
from fxtgen.model.problem import Where
from fxtgen.spec.parser import constant_value, parse_expr
from fxtgen.spec.schema import IDENT, ChoiceLeaf, NumLeaf, name_problem
from fxtgen.spec.tree import Item


def suggest(word: str, candidates: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(candidates), n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def fmt(value: float) -> str:
    return f"{value:g}"


def kind_of(item: Item) -> str:
    if isinstance(item.value, dict):
        return "a mapping"
    if isinstance(item.value, list):
        return "a list"
    if item.value is None:
        return "nothing"
    if isinstance(item.value, bool):
        return f"the boolean {item.raw or item.value}"
    return repr(item.raw if item.raw is not None else item.value)


class LeafChecker:
    """The leaves of an :class:`Item` tree (mappings, numbers, words, names, expressions),
    checked against the schema; collects problems and places."""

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
        self, item: Item, valid: Iterable[str], required: Iterable[str] = (), what: str = "keys"
    ) -> dict[str, Item] | None:
        """The known keys of a mapping (null = empty); unknown/missing keys are reported."""
        valid = list(valid)
        if item.value is None:
            item = Item({}, item.where)
        if not isinstance(item.value, dict):
            self.err(
                item.where,
                f"expected a mapping with {what} {', '.join(valid)}, got {kind_of(item)}",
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
                    f"unknown key '{key}'{suggest(key, valid)}; valid {what}: {', '.join(valid)}",
                )
        for key in required:
            if key not in item.value:
                path = f"{item.where.key}.{key}" if item.where.key else key
                self.err(
                    Where(item.where.file, item.where.line, item.where.col, path),
                    f"missing required key '{key}'",
                )
        return known

    def number(self, item: Item, leaf: NumLeaf | None = None) -> float | int | str | None:
        """A finite number (or a constant expression string) within ``leaf``'s range."""
        leaf = leaf or NumLeaf(None)
        value = item.value
        if isinstance(value, str) and value.strip() in leaf.words:
            self.at(item.where.key, item.where)
            return value.strip()
        words = "".join(f" or '{w}'" for w in leaf.words)
        if isinstance(value, bool) or value is None or isinstance(value, (list, dict)):
            self.err(item.where, f"expected {leaf.describe()}{words}, got {kind_of(item)}")
            return None
        if isinstance(value, str):
            if leaf.words and IDENT.match(value.strip()):
                self.err(
                    item.where,
                    f"expected {leaf.describe()}{words}, got {value.strip()!r}"
                    f"{suggest(value.strip(), leaf.words)}",
                )
                return None
            try:
                tree = parse_expr(item.text or value, set(), item.text_where or item.where)
                value = constant_value(tree, item.where)
            except SpecError as exc:
                self.problems.extend(exc.problems)
                return None
        elif not isinstance(value, numbers.Real):
            self.err(item.where, f"expected {leaf.describe()}{words}, got {kind_of(item)}")
            return None
        value = float(value)
        shown = (item.raw or "").strip() or fmt(value)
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
            self.err(item.where, f"{shown} is not {op} {leaf.lo_text or fmt(leaf.lo)} ({reason})")
            return None
        if leaf.hi is not None and (value >= leaf.hi if leaf.hi_open else value > leaf.hi):
            op = "<" if leaf.hi_open else "<="
            self.err(item.where, f"{shown} is not {op} {fmt(leaf.hi)} ({reason})")
            return None
        if leaf.cap is not None and abs(value) > leaf.cap:
            size = short if leaf.lo is not None and leaf.lo >= 0 else f"|{short}|"
            self.err(
                item.where,
                f"{shown} is beyond the limit {size} <= {fmt(leaf.cap)} (docs/spec.md, Limits)",
            )
            return None
        if leaf.floor is not None and abs(value) < leaf.floor:
            self.err(
                item.where,
                f"{shown} is below the limit {short} >= {fmt(leaf.floor)} (docs/spec.md, Limits)",
            )
            return None
        self.at(item.where.key, item.where)
        return int(value) if leaf.integer else value

    def real(self, item: Item, leaf: NumLeaf | None = None) -> float | None:
        """:meth:`number` of a leaf that admits no words, as a float."""
        value = self.number(item, leaf)
        assert not isinstance(value, str), "a leaf with words: use number()"
        return None if value is None else float(value)

    def choice(self, item: Item, leaf: ChoiceLeaf) -> str | None:
        word = item.raw.strip() if isinstance(item.raw, str) else None
        if word not in leaf.options:
            got = repr(word) if word else kind_of(item)
            self.err(
                item.where,
                f"{got} is not one of {', '.join(leaf.options)}{suggest(word or '', leaf.options)}",
            )
            return None
        self.at(item.where.key, item.where)
        return word

    def identifier(self, item: Item, what: str, c_only: bool = False) -> str | None:
        """A name usable in expressions and in generated C (``c_only``: C rules only)."""
        if (
            not isinstance(item.raw, str)
            or item.value is None
            or isinstance(item.value, (list, dict))
        ):
            self.err(item.where, f"expected {what} (a name such as x1), got {kind_of(item)}")
            return None
        name = item.raw.strip()
        problem = name_problem(name, c_only)
        if problem:
            self.err(item.where, f"{what}: {problem}")
            return None
        self.at(item.where.key, item.where)
        return name

    def expression(
        self, item: Item, allowed: set[str], hints: dict[str, str] | None = None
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
            self.err(item.where, f"expected an expression, got {kind_of(item)}")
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
