"""Shared pytest configuration."""

from __future__ import annotations

import os
import sys

import pytest
import run_cache


def pytest_addoption(parser):
    # tests/codegen/test_golden.py: rewrite generated/<name>/ from the current code, not compare
    parser.addoption(
        "--update-golden",
        action="store_true",
        default=False,
        help="rewrite the committed golden builds in generated/ (test_golden.py)",
    )


@pytest.fixture(autouse=True)
def _no_board_footprint(monkeypatch):
    """`fxtgen build` cross-compiles the controller for a Cortex-M4F to print its flash and
    RAM (a few CPU seconds per build); the tests that build for other reasons skip it.
    tests/targets/test_footprint.py puts it back."""
    import importlib

    cli = importlib.import_module("fxtgen.cli.main")
    monkeypatch.setattr(cli, "board_footprint", lambda law, args, c_lines: None)


@pytest.fixture(scope="session", autouse=True)
def _shared_bindings(tmp_path_factory):
    """Compile each controller once per test run: ``build_temporary`` (render, compile, load in
    a throw-away folder) keeps its libraries in a folder of this run, keyed by the sha256 of
    the rendered files, the precision and $CC, shared by the pytest-xdist workers (an entry is
    built in a private folder and renamed into place whole; a concurrent identical build loses
    the rename and is dropped). The rendering still runs every time, so a test that changes
    what is printed gets its own entry; one that replaces the compiler step builds afresh."""
    from fxtgen.codegen import build, loader

    original, compile_step = loader.build_temporary, build._compile
    base = tmp_path_factory.getbasetemp()
    run = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    run_cache.ROOT = run / "shared"  # tests/run_cache.py: results computed once per run
    run_cache.ROOT.mkdir(exist_ok=True)

    def shared(law, precision: str = "double", spec_file: str = "<python>"):
        if build._compile is not compile_step:
            return original(law, precision, spec_file)
        files = build.Codegen(law, precision, spec_file).render()
        module = loader.load(run_cache.compiled(files, law.chain.name, precision))
        module.load_library()
        return module

    shared.__doc__, shared.__wrapped__ = original.__doc__, original  # a test of the compile
    for module in list(sys.modules.values()):  # the modules that imported it by name
        if getattr(module, "build_temporary", None) is original:
            module.build_temporary = shared
    yield
    run_cache.ROOT = None
    for module in list(sys.modules.values()):
        if getattr(module, "build_temporary", None) is shared:
            module.build_temporary = original
