"""No function in fxtgen/ over ~80 lines unless its docstring says why it is one function
(docs/architecture.md, Checks): "on purpose" or "by design", and the reason."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LONGEST = 80
REASON = ("on purpose", "by design")
#: long functions whose split (or stated reason) is still to come; the test fails when one of
#: them is no longer long, so that the list only shrinks
PENDING = {"fxtgen/evaluate/verify.py:_replayed"}


def _long_functions() -> dict[str, str]:
    found = {}
    for path in sorted((ROOT / "fxtgen").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                assert node.end_lineno is not None
                if node.end_lineno - node.lineno + 1 > LONGEST:
                    name = f"{path.relative_to(ROOT)}:{node.name}"
                    found[name] = " ".join((ast.get_docstring(node) or "").split())
    return found


def test_long_functions_say_why():
    unexplained = {
        name
        for name, doc in _long_functions().items()
        if not any(r in doc for r in REASON) and name not in PENDING
    }
    assert unexplained == set(), f"over {LONGEST} lines without a reason in the docstring"


def test_pending_list_is_current():
    assert PENDING <= set(_long_functions()), "no longer long: take it off PENDING"
