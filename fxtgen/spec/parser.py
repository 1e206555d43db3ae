"""The spec expression language: a hand-written tokenizer and precedence-climbing parser.

Grammar (loosest first): ``+ -`` (left), ``* /`` (left), unary ``- +``, ``^`` or ``**``
(power, right associative, binds tighter than unary minus: ``-x^2 = -(x^2)``; its right
operand may start with a sign: ``2^-1``), then atoms: numbers (``1``, ``1.5``, ``.5``,
``1e-3``), names, ``( expr )`` and calls ``fn(a, b)`` of :data:`fxtgen.model.expr.FUNCTIONS`.
Nothing else is accepted; user text is never handed to ``eval``. Errors are
:class:`~fxtgen.errors.SpecError` at the file position of the offending token. Size and nesting
are bounded (:mod:`fxtgen.spec.limits`), so no text can exhaust the stack or the clock.
"""

from __future__ import annotations

import difflib
import keyword
import math
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from fxtgen.errors import SpecError
from fxtgen.model.expr import ARITHMETIC, FUNCTIONS, Binary, Call, Expr, Neg, Num, Var, to_text
from fxtgen.model.problem import Where
from fxtgen.spec import limits

_NUMBER = re.compile(r"(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_OPERATORS = ("**", "+", "-", "*", "/", "^", "(", ")", ",")
#: Tokens recognised only to be rejected with a precise reason.
_REJECTED = {
    "==": "comparison",
    "!=": "comparison",
    "<=": "comparison",
    ">=": "comparison",
    "<": "comparison",
    ">": "comparison",
    ":=": "assignment",
    "=": "assignment",
    "//": "floor division",
    "%": "modulo",
    "@": "matrix product",
    "&": "bit operation",
    "|": "bit operation",
    "~": "bit operation",
    "<<": "bit shift",
    ">>": "bit shift",
    "[": "indexing",
    "]": "indexing",
    "{": "braces",
    "}": "braces",
    ":": "colon",
    ";": "statement separator",
    "!": "negation",
    "#": "comment",
    "\\": "backslash",
    "$": "dollar sign",
    "`": "backquote",
    "?": "question mark",
    "\u2212": "use ASCII '-'",
}
_REJECTED_LONGEST_FIRST = sorted(_REJECTED, key=len, reverse=True)
_ALLOWED_SYNTAX = "numbers, names, + - * / ^ (or **), parentheses and function calls"
_INFIX = {"+": 10, "-": 10, "*": 20, "/": 20, "^": 40, "**": 40}
_UNARY = 30
_CONSTANT_NAMES = {"pi", "e", "inf", "nan"}


#: seconds per time unit a number may be written with by mistake ("10ms")
_TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9, "min": 60.0}
#: other unit suffixes recognised as such (the spec's numbers carry no units)
_UNITS = set(_TIME_UNITS) | {
    "m",
    "mm",
    "cm",
    "um",
    "km",
    "rad",
    "mrad",
    "deg",
    "V",
    "mV",
    "A",
    "mA",
    "K",
    "N",
    "Nm",
    "Hz",
    "kHz",
    "W",
    "kW",
    "kg",
    "g",
    "bit",
    "bits",
}


def _unit_message(number: str, unit: str) -> str:
    """A number written with a unit ("10ms"): numbers carry none, and what to write."""
    text = f"'{number}{unit}': numbers in a spec carry no unit"
    if unit in _TIME_UNITS:
        seconds = float(number) * _TIME_UNITS[unit]
        return f"{text}; times are in seconds: write {seconds:g}"
    return (
        f"{text}; write {number} in the model's own units (those of its box and dynamics: "
        "docs/spec.md, Units and scaling)"
    )


@dataclass(frozen=True)
class _Token:
    kind: str  # num | name | op | end
    text: str
    offset: int  # index of the first character in the expression text


class _Parser:
    """Tokenizes on construction; :meth:`parse` returns the tree or raises SpecError."""

    def __init__(self, text: str, allowed: set[str], where: Where, hints: dict[str, str]) -> None:
        self.text = text
        self.allowed = allowed
        self.where = where
        self.hints = hints
        self.tokens = self._tokenize()
        self.i = 0
        self.level = 0

    # -- positions and errors -------------------------------------------------------------

    def _place(self, offset: int) -> tuple[int, int]:
        """File (line, col) of character ``offset``; (0, col in the text) without a file line."""
        if not self.where.line:
            return 0, offset + 1
        before = self.text[:offset]
        newlines = before.count("\n")
        if not newlines:
            return self.where.line, self.where.col + offset
        return self.where.line + newlines, self.where.col + offset - before.rfind("\n") - 1

    def _error(self, offset: int, message: str) -> SpecError:
        line, col = self._place(offset)
        if not line:
            message += f" (at column {col} of {self.text.strip()!r})"
        return SpecError(Where(self.where.file, line, col if line else 0, self.where.key), message)

    # -- tokenizer ------------------------------------------------------------------------

    def _tokenize(self) -> list[_Token]:
        text, i = self.text, 0
        out: list[_Token] = []
        while i < len(text):
            ch = text[i]
            if ch.isspace():
                i += 1
                continue
            if ch.isdigit() or (ch == "." and text[i + 1 : i + 2].isdigit()):
                i = self._number(i, out)
                continue
            m = _NAME.match(text, i)
            if m:
                self._reject_keyword(m.group(), i)
                out.append(_Token("name", m.group(), i))
                i = m.end()
                continue
            if ch == ".":
                if out and out[-1].kind == "name" and out[-1].offset + len(out[-1].text) == i:
                    attr = _NAME.match(text, i + 1)
                    dotted = out[-1].text + "." + (attr.group() if attr else "")
                    raise self._error(
                        out[-1].offset,
                        f"attribute access '{dotted}' is not "
                        f"allowed in an expression; use {_ALLOWED_SYNTAX}",
                    )
                raise self._error(i, f"'.' is not allowed in an expression; use {_ALLOWED_SYNTAX}")
            if ch in "'\"":
                end = text.find(ch, i + 1)
                literal = text[i : end + 1] if end >= 0 else text[i:]
                raise self._error(
                    i, f"string {literal} is not allowed in an expression; use {_ALLOWED_SYNTAX}"
                )
            op = next((o for o in _OPERATORS if text.startswith(o, i)), None)
            bad = next((r for r in _REJECTED_LONGEST_FIRST if text.startswith(r, i)), None)
            if bad is not None and (op is None or len(bad) > len(op)):
                raise self._error(
                    i,
                    f"'{bad}' ({_REJECTED[bad]}) is not allowed in an "
                    f"expression; use {_ALLOWED_SYNTAX}",
                )
            if op is None:
                raise self._error(
                    i, f"'{ch}' is not allowed in an expression; use {_ALLOWED_SYNTAX}"
                )
            out.append(_Token("op", op, i))
            i += len(op)
        out.append(_Token("end", "", len(text.rstrip())))
        return out

    def _number(self, i: int, out: list[_Token]) -> int:
        m = _NUMBER.match(self.text, i)
        assert m is not None  # the caller saw a digit or '.digit'
        end = m.end()
        after = self.text[end : end + 1]
        if after and (after.isalnum() or after in "._"):
            word = re.match(r"[A-Za-z0-9_.]*", self.text[end:])
            bad = m.group() + (word.group() if word else "")
            unit = bad[len(m.group()) :]
            if unit in _UNITS and unit not in self.allowed:
                raise self._error(i, _unit_message(m.group(), unit))
            if (after.isalpha() and after not in "eE") or after == "_":
                raise self._error(
                    i,
                    f"missing operator in '{bad}' (implicit multiplication "
                    f"is not allowed: write {m.group()}*{bad[len(m.group()) :]})",
                )
            raise self._error(i, f"malformed number '{bad}' (write e.g. 2, 0.5, .5, 1e-3)")
        value = float(m.group())
        if not math.isfinite(value):
            raise self._error(i, f"number '{m.group()}' is too large")
        out.append(_Token("num", m.group(), i))
        return end

    def _reject_keyword(self, name: str, offset: int) -> None:
        if keyword.iskeyword(name) or keyword.issoftkeyword(name):
            raise self._error(
                offset,
                f"'{name}' is not allowed in an expression (Python "
                f"keywords are not part of the spec language); use "
                f"{_ALLOWED_SYNTAX}",
            )

    # -- parser ---------------------------------------------------------------------------

    def _peek(self) -> _Token:
        return self.tokens[self.i]

    def _advance(self) -> _Token:
        tok = self.tokens[self.i]
        if tok.kind != "end":
            self.i += 1
        return tok

    def parse(self) -> Expr:
        if self._peek().kind == "end":
            raise self._error(
                0, "empty expression: expected a number, a name, '(' or a function call"
            )
        tree = self._expr(0)
        tok = self._peek()
        if tok.kind == "end":
            return tree
        if tok.text == ")":
            raise self._error(tok.offset, "unbalanced parenthesis: ')' has no matching '('")
        if tok.text == ",":
            raise self._error(
                tok.offset, "',' is only allowed between the arguments of a function call"
            )
        before = self.tokens[self.i - 1] if self.i else None
        if (
            before is not None
            and before.kind == "num"
            and tok.text in _UNITS
            and tok.text not in self.allowed
            and self.tokens[self.i + 1].kind == "end"
        ):
            raise self._error(before.offset, _unit_message(before.text, tok.text))
        raise self._error(
            tok.offset,
            f"missing operator before '{tok.text}' (implicit "
            "multiplication is not allowed): expected + - * / ^ or the end of "
            "the expression",
        )

    def _expr(self, rbp: int) -> Expr:
        self.level += 1
        if self.level > limits.EXPR_NESTING:
            raise self._error(
                self._peek().offset,
                f"parentheses, calls, signs and powers nest "
                f"deeper than the limit of {limits.EXPR_NESTING} here",
            )
        try:
            return self._operand(rbp)
        finally:
            self.level -= 1

    def _operand(self, rbp: int) -> Expr:
        left = self._prefix()
        while True:
            tok = self._peek()
            lbp = _INFIX.get(tok.text, 0) if tok.kind == "op" else 0
            if lbp <= rbp:
                return left
            self._advance()
            if lbp == _INFIX["^"]:
                left = Binary("^", left, self._expr(lbp - 1), self._place(tok.offset))
            else:
                left = Binary(tok.text, left, self._expr(lbp), self._place(tok.offset))

    def _prefix(self) -> Expr:
        tok = self._advance()
        pos = self._place(tok.offset)
        if tok.kind == "num":
            return Num(float(tok.text), pos)
        if tok.kind == "name":
            if self._peek().text == "(":
                return self._call(tok)
            return self._variable(tok)
        if tok.text == "(":
            inner = self._expr(0)
            if self._peek().text != ")":
                self._unclosed(tok, "'('")
            self._advance()
            return inner
        if tok.text == "-":
            return Neg(self._expr(_UNARY), pos)
        if tok.text == "+":
            return self._expr(_UNARY)
        if tok.kind == "end":
            raise self._error(
                tok.offset,
                "expression ends unexpectedly: expected a number, a name, '(' or a function call",
            )
        raise self._error(
            tok.offset, f"expected a number, a name, '(' or a function call, found '{tok.text}'"
        )

    def _unclosed(self, opener: _Token, what: str) -> None:
        tok = self._peek()
        if tok.kind == "end":
            raise self._error(opener.offset, f"unbalanced parenthesis: {what} is never closed")
        if tok.text == ",":
            raise self._error(
                tok.offset, "',' is only allowed between the arguments of a function call"
            )
        raise self._error(
            tok.offset,
            f"missing operator before '{tok.text}' (implicit "
            f"multiplication is not allowed): expected + - * / ^ or ')'",
        )

    def _variable(self, tok: _Token) -> Var:
        name = tok.text
        if name in self.allowed:
            return Var(name, self._place(tok.offset))
        if name in FUNCTIONS:
            raise self._error(tok.offset, f"'{name}' is a function: call it as {name}(...)")
        if name in self.hints:
            raise self._error(tok.offset, f"'{name}' is not allowed here: {self.hints[name]}")
        message = f"unknown name '{name}'" + _suggest(name, self.allowed)
        if self.allowed:
            message += f"; valid names here: {', '.join(sorted(self.allowed))}"
        else:
            message += "; no names are allowed here (a constant such as 5/3 is expected)"
        if name in _CONSTANT_NAMES:
            message += f" ('{name}' is not predefined: declare it under parameters)"
        raise self._error(tok.offset, message)

    def _call(self, tok: _Token) -> Call:
        name = tok.text
        if name not in FUNCTIONS:
            if name in self.allowed:
                raise self._error(
                    tok.offset,
                    f"'{name}' is not a function (implicit "
                    f"multiplication is not allowed: write {name}*(...))",
                )
            raise self._error(
                tok.offset,
                f"unknown function '{name}'"
                + _suggest(name, FUNCTIONS)
                + f"; allowed functions: {', '.join(FUNCTIONS)}",
            )
        opener = self._advance()
        args: list[Expr] = []
        if self._peek().text != ")":
            while True:
                args.append(self._expr(0))
                if self._peek().text != ",":
                    break
                self._advance()
            if self._peek().text != ")":
                self._unclosed(opener, f"'(' of {name}(")
        self._advance()
        arity = FUNCTIONS[name]
        if len(args) != arity:
            plural = "" if arity == 1 else "s"
            raise self._error(tok.offset, f"{name} takes {arity} argument{plural}, got {len(args)}")
        return Call(name, tuple(args), self._place(tok.offset))


def _suggest(name: str, candidates: Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(candidates), n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def parse_expr(
    text: str, allowed: set[str], where: Where, hints: dict[str, str] | None = None
) -> Expr:
    """Parse ``text`` using only the names in ``allowed``.

    ``where`` is the file position of the first character of ``text`` (line 0: no file
    position, errors then quote the column inside the text). ``hints`` maps names that are
    deliberately not allowed to the explanation an error should give.
    """
    if len(text) > limits.EXPR_CHARS:
        raise _Parser("", allowed, where, {})._error(
            0,
            f"the expression has {len(text)} "
            f"characters, more than the limit of "
            f"{limits.EXPR_CHARS}",
        )
    parser = _Parser(text, allowed, where, hints or {})
    tree = parser.parse()
    count, depth = _size(tree)
    if count > limits.EXPR_NODES or depth > limits.EXPR_DEPTH:
        raise parser._error(
            0,
            f"the expression has {count} nodes nested {depth} deep; the "
            f"limits are {limits.EXPR_NODES} nodes and depth "
            f"{limits.EXPR_DEPTH}",
        )
    return tree


def _size(e: Expr) -> tuple[int, int]:
    """(number of nodes, depth) of ``e``, without recursion (left-deep sums are deep)."""
    count = depth = 0
    todo = [(e, 1)]
    while todo:
        node, d = todo.pop()
        count += 1
        depth = max(depth, d)
        if isinstance(node, Neg):
            todo.append((node.operand, d + 1))
        elif isinstance(node, Binary):
            todo += [(node.left, d + 1), (node.right, d + 1)]
        elif isinstance(node, Call):
            todo += [(a, d + 1) for a in node.args]
    return count, depth


def _sign(x: float) -> float:
    return float((x > 0) - (x < 0))


_MATH: dict[str, Callable[..., float]] = {
    "sin": math.sin,
    "cos": math.cos,
    "tan": math.tan,
    "exp": math.exp,
    "log": math.log,
    "sqrt": math.sqrt,
    "sinh": math.sinh,
    "cosh": math.cosh,
    "tanh": math.tanh,
    "asin": math.asin,
    "acos": math.acos,
    "atan": math.atan,
    "asinh": math.asinh,
    "acosh": math.acosh,
    "atanh": math.atanh,
    "abs": abs,
    "sign": _sign,
    "atan2": math.atan2,
    "min": min,
    "max": max,
}


def _value(e: Expr) -> float:
    if isinstance(e, Num):
        return e.value
    if isinstance(e, Var):
        raise ValueError(f"'{e.name}' has no value")
    if isinstance(e, Neg):
        return -_value(e.operand)
    if isinstance(e, Binary):
        a, b = _value(e.left), _value(e.right)
        return math.pow(a, b) if e.op == "^" else ARITHMETIC[e.op](a, b)
    return float(_MATH[e.fn](*(_value(a) for a in e.args)))


def constant_value(e: Expr, where: Where) -> float:
    """Value of a constant tree (no names), finite, or SpecError at ``where``."""
    try:
        value = _value(e)
    except (ValueError, ZeroDivisionError, OverflowError) as exc:
        raise SpecError(where, f"cannot evaluate {to_text(e)}: {exc}") from None
    if not math.isfinite(value):
        raise SpecError(where, f"{to_text(e)} is not a finite number")
    return value
