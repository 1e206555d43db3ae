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

import hashlib
import json
import numbers
from pathlib import Path

import yaml

from fxtgen.errors import SpecError
from fxtgen.model.expr import Expr, to_text
from fxtgen.model.problem import Spec, Where
from fxtgen.spec import limits
from fxtgen.spec.schema import CONTROLLER_KEYS, TOP_KEYS
from fxtgen.spec.sections import check
from fxtgen.spec.tree import YamlTree, python_item, yaml_bounds

__all__ = ["CONTROLLER_KEYS", "load_spec", "spec_from_dict", "spec_from_text"]


def spec_from_text(text: str, source: str = "<string>") -> Spec:
    """Parse and validate spec ``text``; ``source`` names the file in messages."""
    if len(text) > limits.SPEC_BYTES:
        raise SpecError(
            Where(source),
            f"the spec has {len(text)} characters, more than the limit of {limits.SPEC_BYTES}",
        )
    try:
        yaml_bounds(text, source)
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
            f"the spec is empty: expected a mapping with keys {', '.join(TOP_KEYS)}",
        )
    problems: list[tuple[Where, str]] = []
    root = YamlTree(text, source, problems).item(node, "")
    return check(root, problems, source, text_hash)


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
    return check(
        python_item(data, "", source), problems, source, hashlib.sha256(dump.encode()).hexdigest()
    )
