"""Outside text (a spec's file name, the compiler's words) made safe for the comment it lands in.

Every generated language has its own way out of a comment: a newline ends a ``#`` comment of a
Makefile, CMakeLists.txt or Python file (and make expands ``$(shell ...)`` on the next line, even
under ``make -n``); ``*/`` ends a C comment (and ``/*`` inside one is an error under
``-Werror``); ``--`` may not appear in an XML comment. :func:`printable` first makes the text one
line of printable ASCII (control and non-ASCII characters, and the backslash itself, written as
Python-style escapes: reversible and the same in every file); each language's function then
breaks its own terminators. Names that become identifiers are not escaped but validated
(:mod:`fxtgen.spec.names`); values are printed as numbers.
"""

from __future__ import annotations

import re
import shlex


def printable(text: str) -> str:
    """``text`` as one line of printable ASCII: ``\\`` -> ``\\\\``, other characters outside
    0x20..0x7e as ``\\xNN``, ``\\uNNNN`` or ``\\UNNNNNNNN`` (undecodable file-name bytes too)."""
    out = []
    for ch in text:
        o = ord(ch)
        if ch == "\\":
            out.append("\\\\")
        elif 0x20 <= o < 0x7F:
            out.append(ch)
        elif o < 0x100:
            out.append(f"\\x{o:02x}")
        elif o < 0x10000:
            out.append(f"\\u{o:04x}")
        else:
            out.append(f"\\U{o:08x}")
    return "".join(out)


def shell_word(text: str) -> str:
    """``text`` as one shell word (quoted only when it needs it), then :func:`printable`."""
    return printable(shlex.quote(text))


def c_comment(text: str) -> str:
    """Safe inside ``/* ... */``: no ``*/``, ``/*`` or trigraph ``??``."""
    return printable(text).replace("*/", "*\\/").replace("/*", "/\\*").replace("??", "?\\?")


def hash_comment(text: str) -> str:
    """Safe after ``#`` in a Makefile, CMakeLists.txt or Python file: one line, and no
    backslash that could end it (make continues a comment over a backslash-newline)."""
    line = printable(text)
    return line + " " if line.endswith("\\") else line


def xml_comment(text: str) -> str:
    """Safe inside ``<!-- ... -->``: no ``--`` and no ``-`` at the end (XML 1.0 section 2.5)."""
    return re.sub(r"-(?=-|$)", "-\\\\", printable(text))


#: comment style of a generated file -> the escaping of text inside such a comment
COMMENTS = {"c": c_comment, "#": hash_comment, "%": hash_comment, "xml": xml_comment}
