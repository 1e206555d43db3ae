"""No function in fxtgen/ over ~80 lines unless its docstring says why it is one function
(docs/architecture.md, Checks): "on purpose:" or "by design:" followed by the reason."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LONGEST = 80
#: the phrase, a colon, then a reason of at least six words
REASON = re.compile(r"\b(on purpose|by design): (\S+ ){5,}")


def _long_functions(root: Path) -> dict[str, str]:
    """Every function under ``root`` over LONGEST lines -> its docstring (white space folded)."""
    found = {}
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                assert node.end_lineno is not None
                if node.end_lineno - node.lineno + 1 > LONGEST:
                    name = f"{path.relative_to(root.parent)}:{node.name}"
                    found[name] = " ".join((ast.get_docstring(node) or "").split())
    return found


def _unexplained(root: Path) -> set[str]:
    return {name for name, doc in _long_functions(root).items() if not REASON.search(doc)}


def test_long_functions_say_why():
    unexplained = _unexplained(ROOT / "fxtgen")
    assert unexplained == set(), f"over {LONGEST} lines without a reason in the docstring"


def _module(doc: str, lines: int) -> str:
    body = "".join(f"    x{k} = {k}\n" for k in range(lines))
    return f'def f():\n    """{doc}"""\n{body}'


def test_the_reason_is_a_reason(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    cases = {
        "bare": "One function on purpose.",
        "keyword": "Long by design",
        "short": "One function on purpose: it is long.",
        "reason": "One loop on purpose: every sample reads the state the one before wrote.",
        "short_fn": "Nothing said.",
    }
    for name, doc in cases.items():
        (pkg / f"{name}.py").write_text(_module(doc, 20 if name == "short_fn" else LONGEST))
    assert _unexplained(pkg) == {"pkg/bare.py:f", "pkg/keyword.py:f", "pkg/short.py:f"}
