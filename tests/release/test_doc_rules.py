"""The rules every doc keeps (docs/architecture.md is checked against the tree in
tests/architecture): no issue numbers or commit hashes, which a reader cannot resolve; the
README at most 120 lines with exactly two commands; docs/robustness.md at most 250 lines
(measurement logs go to docs/design/ and benchmarks/)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
#: a commit hash as docs would quote one: 7-40 hex digits with a letter and a digit in them
HASH = re.compile(r"(?<![\w.])(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}(?!\w)")
ISSUE = re.compile(r"\b[Ii]ssues? #?\d+|(?<![\w&])#\d+\b")


def _docs() -> list[Path]:
    found = [
        *ROOT.glob("*.md"),
        *(ROOT / "docs").rglob("*.md"),
        *(ROOT / "benchmarks").glob("*.md"),
    ]
    return [p for p in found if p.name != "run.md"]  # run.md: `make bench`'s output, not kept


def _cited(pattern: re.Pattern[str]) -> list[str]:
    return [
        f"{p.relative_to(ROOT)}:{n}: {m[0]}"
        for p in _docs()
        for n, line in enumerate(p.read_text().splitlines(), 1)
        for m in pattern.finditer(line)
    ]


def test_no_doc_cites_a_commit_hash():
    assert _cited(HASH) == []


def test_no_doc_cites_an_issue_number():
    assert _cited(ISSUE) == []


def test_the_patterns_find_what_they_are_for():
    assert HASH.findall("main at 6b54b8f (the memo alias), 1.25e5, 0x1f2e3d4c, 2026-12-21") == [
        "6b54b8f"
    ]
    assert ISSUE.findall("issue 9's criteria, see #12; issues 3, a C99 #include") == [
        "issue 9",
        "#12",
        "issues 3",
    ]


def test_readme_has_two_commands_in_120_lines():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 120
    section = text.split("## Two commands", 1)[1].split("\n## ", 1)[0]
    commands = [line.split()[0:2] for line in section.splitlines() if line.startswith("    ")]
    assert commands == [["make", "demo"], ["make", "test"]]


def test_robustness_doc_is_at_most_250_lines():
    assert len((ROOT / "docs" / "robustness.md").read_text().splitlines()) <= 250
