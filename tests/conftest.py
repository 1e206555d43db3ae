"""Shared pytest configuration."""

from __future__ import annotations

import pytest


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
