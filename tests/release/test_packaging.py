"""Packaging: every template file ships in the wheel (package-data covers templates/), the
templates load from the installed package and from a bare checkout, every CLI flag has help,
--version. The wheel itself is built, installed into a fresh venv and run from an unrelated
folder by .ci/wheel-smoke (called by .ci/run)."""

from __future__ import annotations

import argparse
import fnmatch
from pathlib import Path

import pytest

import fxtgen
from fxtgen import templating
from fxtgen.cli.main import main, parser

pytestmark = pytest.mark.slow  # wheel and sdist builds into fresh venvs

ROOT = Path(__file__).resolve().parents[2]


def test_package_data_covers_every_template():
    tomllib = pytest.importorskip("tomllib")
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    dirs = {pkg: ROOT / path for pkg, path in conf["package-dir"].items()}
    shipped = set()
    for pkg in conf["packages"]:
        base = dirs.get(pkg) or next(
            (
                dirs[p] / pkg[len(p) + 1 :].replace(".", "/")
                for p in dirs
                if pkg.startswith(p + ".")
            ),
            ROOT / pkg.replace(".", "/"),
        )
        for pattern in conf["package-data"].get(pkg, []):
            shipped |= {
                f for f in base.iterdir() if f.is_file() and fnmatch.fnmatch(f.name, pattern)
            }
        if (base / "__init__.py").is_file():
            shipped.add(base / "__init__.py")
    files = {
        f for f in (ROOT / "templates").rglob("*") if f.is_file() and "__pycache__" not in f.parts
    }
    assert files and files <= shipped, (
        "not in the wheel: add to [tool.setuptools] packages / "
        f"package-data: {sorted(map(str, files - shipped))}"
    )


def test_every_subpackage_is_listed():
    tomllib = pytest.importorskip("tomllib")
    listed = set(
        tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    found = {
        ".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "fxtgen").rglob("__init__.py")
    }
    assert found <= listed, f"add to [tool.setuptools] packages: {sorted(found - listed)}"


def test_templates_resolve_installed_and_from_a_bare_checkout(monkeypatch):
    root = templating.template_root()
    assert root.joinpath("controller.h.j2").is_file()
    assert (
        templating.environment("pil")
        .get_template("startup.c.j2")
        .render(banner_text="x", paint=16)
        .count("16")
    )

    def missing(name):
        raise ModuleNotFoundError(name)

    monkeypatch.setattr(templating.resources, "files", missing)
    assert templating.template_root() == ROOT / "templates"
    with pytest.raises(Exception, match="nope.j2"):
        templating.environment().get_template("nope.j2")


def _actions(ap: argparse.ArgumentParser, where: str = "fxtgen"):
    for action in ap._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _actions(sub, f"{where} {name}")
        elif not isinstance(action, argparse._HelpAction):
            yield where, action


def test_every_flag_has_help():
    missing = [f"{where} {a.dest}" for where, a in _actions(parser()) if not a.help]
    assert not missing


def test_version(capsys):
    with pytest.raises(SystemExit) as ex:
        main(["--version"])
    assert ex.value.code == 0 and capsys.readouterr().out.strip() == f"fxtgen {fxtgen.__version__}"
