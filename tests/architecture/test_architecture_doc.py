"""docs/architecture.md matches the tree: its layer table is the layers that test_layers.py
enforces, and its module list names every module of each package, and only those."""

from __future__ import annotations

import ast
import re
from pathlib import Path

from test_layers import LAYERS, PACKAGE

DOC = PACKAGE.parent / "docs" / "architecture.md"


def _module(name: str) -> str:
    """`analysis/` -> fxtgen.analysis, `laws/__init__.py` -> fxtgen.laws, `api.py` -> fxtgen.api."""
    parts = name.removesuffix("/").removesuffix(".py").split("/")
    return ".".join(["fxtgen", *(p for p in parts if p != "__init__")])


def _table(text: str) -> list[set[str]]:
    rows = re.findall(r"^\| (\d+) \| ([^|]+) \|", text, re.MULTILINE)
    assert [int(n) for n, _ in rows] == list(range(len(rows))), "layers numbered 0, 1, .."
    return [{_module(n) for n in re.findall(r"`([^`]+)`", names)} for _, names in rows]


def _listed(text: str) -> dict[str, set[str]]:
    """Folder -> the .py files named in the module list's entries for it (an entry is a bullet,
    `folder/`: then its files, and may name a subfolder with its own files after it)."""
    section = text.split("## Modules", 1)[1].split("\n## ", 1)[0]
    out: dict[str, set[str]] = {}
    for bullet in re.split(r"^- ", section, flags=re.MULTILINE)[1:]:
        folder = ""
        for name in re.findall(r"`([^`]+)`", bullet):
            if name.endswith("/"):
                folder = "" if name == "fxtgen/" else name
                out.setdefault(folder, set())
            elif name.endswith(".py"):
                out.setdefault(folder, set()).add(name)
    return out


def _has_code(path: Path) -> bool:
    """More than a docstring (and ``from __future__``): a package's own module does a job."""
    body = ast.parse(path.read_text()).body
    return any(
        not (isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant))
        and not (isinstance(n, ast.ImportFrom) and n.module == "__future__")
        for n in body
    )


def _tree() -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name == "__init__.py" and not _has_code(path):
            continue
        folder = path.parent.relative_to(PACKAGE).as_posix()
        out.setdefault("" if folder == "." else folder + "/", set()).add(path.name)
    return out


def test_layer_table_is_the_enforced_layers():
    assert _table(DOC.read_text()) == [set(layer) for layer in LAYERS]


def test_module_list_is_the_tree():
    assert _listed(DOC.read_text()) == _tree()


def test_a_module_left_out_is_found(tmp_path):
    text = DOC.read_text().replace("`bounds.py` (settling bounds)", "settling bounds")
    assert text != DOC.read_text()
    assert _listed(text)["analysis/"] == _tree()["analysis/"] - {"bounds.py"}


def test_readme_layout_names_every_package_and_module():
    """The README's layout section names each package (`name/`, or a folder inside it) and
    each top-level module of fxtgen/."""
    section = (PACKAGE.parent / "README.md").read_text().split("## Layout", 1)[1]
    section = section.split("\n## ", 1)[0]
    names = {m for m in re.findall(r"`([^`]+)`", section)}
    missing = [
        p.name
        for p in sorted(PACKAGE.iterdir())
        if (p.is_dir() and (p / "__init__.py").exists())
        and not any(n.startswith(p.name + "/") for n in names)
        or (p.suffix == ".py" and not p.name.startswith("__") and p.name not in names)
    ]
    assert missing == []
