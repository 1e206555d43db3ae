"""The package's imports run only downward (docs/architecture.md): no cycle, no upward import.

Every import in fxtgen/ is read with ast, at module level and inside functions alike (a lazy
import is still a dependency), ``if TYPE_CHECKING`` blocks included.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "fxtgen"

#: the layers, lowest first; a module may import its own layer's modules and lower layers'
LAYERS: list[tuple[str, ...]] = [
    (
        "fxtgen.model",
        "fxtgen.errors",
        "fxtgen.progress",
        "fxtgen.version",
        "fxtgen.templating",
        "fxtgen.output",
    ),
    ("fxtgen.report",),  # reads plain data only: trajectories and metrics
    ("fxtgen.spec", "fxtgen.laws"),  # fxtgen.laws: the registry module only (plain data)
    ("fxtgen.numeric", "fxtgen.derive"),
    ("fxtgen.laws.fxt", "fxtgen.laws.blf", "fxtgen.reference"),
    ("fxtgen.analysis",),
    ("fxtgen.codegen", "fxtgen.sim"),
    ("fxtgen.targets",),
    ("fxtgen.evaluate",),
    ("fxtgen.pipeline",),
    ("fxtgen.cli", "fxtgen.api", "fxtgen", "fxtgen.__main__"),
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports(path: Path, known: set[str]) -> set[str]:
    """The fxtgen modules that ``path`` imports (a name imported from a package counts as the
    submodule when it is one)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name in known}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("fxtgen"):
            assert node.level == 0, f"{path}: relative import (use absolute imports)"
            subs = {f"{node.module}.{a.name}" for a in node.names} & known
            out |= subs or ({node.module} & known)
    return out


def layer(name: str) -> int:
    best, found = -1, -1
    for i, members in enumerate(LAYERS):
        for m in members:
            inside = name.startswith(m + ".") and m != "fxtgen"  # the package itself: exactly
            if (name == m or inside) and len(m) > best:
                best, found = len(m), i
    return found


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {m: imports(p, set(mods)) - {m} for m, p in mods.items()}


def test_every_module_has_a_layer():
    assert [m for m in modules() if layer(m) < 0] == []


def test_no_upward_import():
    upward = [
        f"{m} (layer {layer(m)}) imports {d} (layer {layer(d)})"
        for m, deps in graph().items()
        for d in sorted(deps)
        if layer(d) > layer(m)
    ]
    assert upward == []


def test_no_import_cycle():
    g = graph()
    cycles, state = [], {}

    def visit(m, stack):
        state[m] = 1
        for d in sorted(g[m]):
            if state.get(d) == 1:
                cycles.append(" -> ".join(stack[stack.index(d) :] + [d]))
            elif d not in state:
                visit(d, stack + [d])
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m, [m])
    assert cycles == []


@pytest.mark.parametrize("bad", ["up", "cycle"])
def test_the_checks_catch_a_broken_rule(tmp_path, bad, monkeypatch):
    """The reader itself: a planted upward import and a planted cycle are found."""
    pkg = tmp_path / "fxtgen"
    (pkg / "model").mkdir(parents=True)
    (pkg / "cli").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "model" / "__init__.py").write_text("")
    (pkg / "cli" / "__init__.py").write_text("")
    if bad == "up":
        (pkg / "model" / "a.py").write_text("from fxtgen.cli import b\n")
        (pkg / "cli" / "b.py").write_text("")
    else:
        (pkg / "model" / "a.py").write_text("def f():\n    from fxtgen.model.b import x\n")
        (pkg / "model" / "b.py").write_text("from fxtgen.model import a\n")
    monkeypatch.setattr(__import__(__name__), "PACKAGE", pkg)
    check = test_no_upward_import if bad == "up" else test_no_import_cycle
    with pytest.raises(AssertionError):
        check()


#: the modules that load modules by name (docs/architecture.md, import rule 6)
BY_NAME = {"fxtgen.laws", "fxtgen"}


def test_modules_load_by_name_only_in_the_registry_and_the_package():
    """An ``importlib.import_module`` or ``__import__`` call is a dependency the checks above
    cannot see: only the law registry and the package's lazy names make one."""
    found = {
        m
        for m, path in modules().items()
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Call)
        and (
            (isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
            or (isinstance(node.func, ast.Name) and node.func.id in ("import_module", "__import__"))
        )
    }
    assert found == BY_NAME
