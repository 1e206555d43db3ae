"""Whether a spec's ``name`` can name a generated controller.

The name becomes C identifiers (``<name>_step``, the macros ``<NAME>_N``, the header guard
``<NAME>_H``), file names (``<name>.h``, ``lib<name>.so``, ``.<name>.tmp-XXXXXXXX``) and a Python
module (``<name>.py``, imported as ``from <name> import Controller``). A name passes only if
none of these collides with the generated code's own identifiers (scanned from the C templates),
the C implementation's reserved identifiers and standard headers, Python's standard library or an
installed top-level module, and if the file names fit the file system.
"""

from __future__ import annotations

import functools
import importlib.metadata
import re
import sys

from fxtgen.spec import limits
from fxtgen.templating import template_root

#: The C standard library headers (C11 7.1.2): ``<name>.h`` next to the controller would shadow
#: them for any `-I.` build.
C_HEADERS = frozenset(
    """assert complex ctype errno fenv float inttypes iso646 limits locale math
    setjmp signal stdalign stdarg stdatomic stdbool stddef stdint stdio stdlib stdnoreturn string
    tgmath threads time uchar wchar wctype""".split()
)

_NAME, _UPPER = "\x00", "\x01"  # stand-ins for {{ name }} and {{ NAME }} while scanning
_JINJA = re.compile(r"\{\{.*?\}\}|\{%.*?%\}|\{#.*?#\}", re.S)
_IDENT = re.compile(r"(?<![\w\x00\x01])[A-Za-z_]\w*")
_PREFIXED = re.compile(r"([\x00\x01])(_\w+)")
_COMMENT = re.compile(r"/\*.*?\*/|//[^\n]*", re.S)


@functools.cache
def _template_symbols() -> tuple[frozenset[str], frozenset[str], frozenset[str]]:
    """(suffixes after {{ name }}, suffixes after {{ NAME }}, every other identifier) of the
    C templates."""
    lower: set[str] = set()
    upper: set[str] = set()
    own: set[str] = set()

    def scan(folder) -> None:
        for node in folder.iterdir():
            if node.is_dir():
                scan(node)
            elif node.name.endswith((".c.j2", ".h.j2")):
                text = re.sub(r"\{\{\s*name\s*\}\}", _NAME, node.read_text(encoding="utf-8"))
                text = _JINJA.sub(" ", re.sub(r"\{\{\s*NAME\s*\}\}", _UPPER, text))
                text = _COMMENT.sub(" ", text)
                for marker, suffix in _PREFIXED.findall(text):
                    (lower if marker == _NAME else upper).add(suffix)
                own.update(_IDENT.findall(text))

    scan(template_root())
    return frozenset(lower), frozenset(upper), frozenset(own)


@functools.cache
def _python_modules() -> frozenset[str]:
    """Python's standard library and every installed top-level module."""
    return frozenset(sys.stdlib_module_names) | frozenset(
        importlib.metadata.packages_distributions()
    )


def controller_name_problem(name: str) -> str | None:
    """Why ``name`` cannot name a generated controller (None: it can). ``name`` is already a
    C identifier that is no C or Python keyword."""
    if name.startswith("_"):
        return (
            f"'{name}' starts with '_': the header guard {name.upper()}_H and the macros "
            f"{name.upper()}_* would be identifiers reserved for the C implementation "
            "(C11 7.1.3; glibc's math.h guard is _MATH_H)"
        )
    if len(name) > limits.NAME_CHARS:
        return (
            f"'{name[:20]}...' has {len(name)} characters, more than the limit of "
            f"{limits.NAME_CHARS} (file names such as .{{name}}.tmp-XXXXXXXX-previous must fit "
            "the file system's 255 bytes)"
        )
    if name in C_HEADERS:
        return f"{name}.h would shadow the C standard header <{name}.h>"
    lower, upper, own = _template_symbols()
    clash = sorted({name + s for s in lower} & own | {name.upper() + s for s in upper} & own)
    if clash:
        return (
            f"the generated symbol {clash[0]} would collide with an identifier of the "
            "generated code itself"
        )
    if name in _python_modules():
        where = (
            "the Python standard library"
            if name in sys.stdlib_module_names
            else "an installed Python package"
        )
        return (
            f"the binding {name}.py would shadow the module '{name}' of {where} "
            f"(`from {name} import Controller` would import the wrong one)"
        )
    return None
