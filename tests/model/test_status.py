"""The status codes have one definition (fxtgen.model.status): the generated header, the Python
binding, the FMU and the docs all say what it says."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from fxtgen.model.status import CODES, STATUS_NAMES, STATUS_TEXT
from fxtgen.templating import environment

ROOT = Path(__file__).resolve().parents[2]
ALL = CODES.step + CODES.parameter + CODES.simulator


def test_docs_table_is_the_definition():
    """docs/codegen.md's table of return codes: every code, its value and meaning, nothing else."""
    text = (ROOT / "docs" / "codegen.md").read_text()
    rows = re.findall(r"^\| `(\w+)` \| (\d+) \| [^|]+ \| (.+) \|$", text, re.M)
    table = [(name, int(value), meaning.replace("\\|", "|")) for name, value, meaning in rows]
    assert table == [(c.name, c.value, c.meaning) for c in ALL]


@pytest.mark.parametrize("doc", sorted((ROOT / "docs").rglob("*.md")), ids=lambda p: p.name)
def test_docs_name_each_code_by_its_value(doc):
    """Wherever a doc pairs a code's name with a number ("NEWTON 3", "3 NEWTON", "NEWTON (3)"),
    the number is the code's."""
    text = doc.read_text()
    names = "|".join(c.name for c in ALL)
    pairs = re.findall(rf"\b({names}) \(?(\d)\)?(?![\w.])", text) + [
        (n, v) for v, n in re.findall(rf"(?<![\w.-])(\d) ({names})\b", text)
    ]
    value = {c.name: c.value for c in ALL}
    assert [(n, int(v)) for n, v in pairs] == [(n, value[n]) for n, _ in pairs]


def _golden(ext: str) -> list[Path]:
    return sorted((ROOT / "generated").glob(f"*/*.{ext}"))


@pytest.mark.parametrize("header", _golden("h"), ids=lambda p: p.parent.name)
def test_generated_header_defines_the_codes(header):
    name = header.stem.upper()
    text = header.read_text()
    defined = {m: int(v) for m, v in re.findall(rf"^#define {name}_([A-Z_]+) (\d+)\b", text, re.M)}
    implicit = f"{name}_NEWTON_MAX_ITER" in text  # NEWTON is defined only with an implicit step
    for c in CODES.step:
        if c.name == "NEWTON" and not implicit:
            assert "NEWTON" not in defined and f"(code {c.value}, NEWTON," in text
        else:
            assert defined[c.name] == c.value
            assert f"/* {c.meaning} */" in text


@pytest.mark.parametrize("binding", _golden("py"), ids=lambda p: p.parent.name)
def test_generated_binding_names_the_codes(binding):
    space: dict = {}
    lines = binding.read_text().splitlines()
    exec("\n".join(ln for ln in lines if ln.startswith(("OK,", "STATUS_NAMES ="))), space)
    assert space["STATUS_NAMES"] == STATUS_NAMES
    assert [space[c.name] for c in CODES.step] == [c.value for c in CODES.step]


def test_templates_read_the_codes_from_the_definition():
    """No template spells a code's value next to its name: each renders from ``status``."""
    env = environment()
    rendered = env.from_string(
        "{% for c in status.simulator %}{{ c.name }}={{ c.value }};{% endfor %}"
        "{{ status.step_max }}"
    ).render()
    assert rendered == "".join(f"{c.name}={c.value};" for c in CODES.simulator) + "3"
    root = ROOT / "templates"
    names = "|".join(c.name for c in ALL)
    for path in sorted(root.rglob("*.j2")):
        spelled = re.findall(rf"_({names}) (\d+)\b|\b({names}) = (\d+)", path.read_text())
        assert spelled == [], path


def test_run_messages_cover_every_fault():
    assert set(STATUS_TEXT) == {c.value for c in CODES.step + CODES.simulator if c.value != 0}
