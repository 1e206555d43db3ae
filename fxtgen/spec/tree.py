"""The spec as a located tree: YAML (or Python data) -> :class:`Item` values, each with its
place ``file:line:col: key``, and the bounds on the YAML itself (depth, expanded size), checked
on the event stream before anything is built. Pure Python: no CasADi.
"""

from __future__ import annotations

from dataclasses import dataclass

import yaml
from yaml.constructor import SafeConstructor

from fxtgen.errors import SpecError
from fxtgen.model.problem import Where
from fxtgen.spec import limits


@dataclass
class Item:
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


# -- building the located tree --------------------------------------------------------------


class YamlTree:
    """Turns composed YAML nodes into :class:`Item` trees (problems go to ``problems``)."""

    def __init__(self, text: str, file: str, problems: list[tuple[Where, str]]) -> None:
        self.text = text
        self.file = file
        self.problems = problems
        self.constructor = SafeConstructor()

    def _at(self, mark: yaml.Mark, key: str) -> Where:
        return Where(self.file, mark.line + 1, mark.column + 1, key)

    def item(self, node: yaml.Node, path: str, key_where: Where | None = None) -> Item:
        where = self._at(node.start_mark, path)
        if isinstance(node, yaml.MappingNode):
            children: dict[str, Item] = {}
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
            return Item(children, where, key_where=key_where)
        if isinstance(node, yaml.SequenceNode):
            return Item(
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
        return Item(value, where, node.value, text, text_where, key_where)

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


def python_item(value: object, path: str, source: str) -> Item:
    """The :class:`Item` tree of a plain Python value (places name only the key)."""
    where = Where(source, 0, 0, path)
    if isinstance(value, dict):
        children = {}
        for key, child in value.items():
            name = str(key)
            sub = f"{path}.{name}" if path else name
            children[name] = python_item(child, sub, source)
            children[name].key_where = Where(source, 0, 0, sub)
        return Item(children, where)
    if isinstance(value, (list, tuple)):
        return Item([python_item(v, f"{path}[{i}]", source) for i, v in enumerate(value, 1)], where)
    if isinstance(value, str):
        return Item(value, where, value, value, where)
    return Item(value, where)


def yaml_bounds(text: str, source: str) -> None:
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
