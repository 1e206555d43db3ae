"""Shared pytest configuration."""

from __future__ import annotations


def pytest_addoption(parser):
    # tests/codegen/test_golden.py: rewrite generated/<name>/ from the current code, not compare
    parser.addoption(
        "--update-golden",
        action="store_true",
        default=False,
        help="rewrite the committed golden builds in generated/ (test_golden.py)",
    )
