"""Expression trees of the spec language (pure Python, no CasADi).

A spec expression is parsed by :func:`fxtgen.spec.parser.parse_expr` into these nodes. They are the
common currency between the front ends (YAML, Python/CasADi), the CasADi derivation
(:mod:`fxtgen.derive.symbolic` turns them into SX) and the numpy reference (which evaluates them
with
its own numbers), so they carry no behaviour beyond structure.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass, field

#: Functions the spec language knows, with their arity.
FUNCTIONS: dict[str, int] = {
    "sin": 1,
    "cos": 1,
    "tan": 1,
    "exp": 1,
    "log": 1,
    "sqrt": 1,
    "sinh": 1,
    "cosh": 1,
    "tanh": 1,
    "asin": 1,
    "acos": 1,
    "atan": 1,
    "asinh": 1,
    "acosh": 1,
    "atanh": 1,
    "abs": 1,
    "sign": 1,
    "atan2": 2,
    "min": 2,
    "max": 2,
}

#: Functions that are not smooth everywhere (contract A3: warn where differentiated).
NONSMOOTH = frozenset({"abs", "sign", "min", "max"})

#: Binary operators; ``^`` is the power.
BINARY_OPS = ("+", "-", "*", "/", "^")

#: The arithmetic operators as functions, for evaluators over any number type (``^`` is left to
#: each evaluator: its power has backend-specific rules for negative bases).
ARITHMETIC = {"+": operator.add, "-": operator.sub, "*": operator.mul, "/": operator.truediv}


@dataclass(frozen=True)
class Num:
    value: float
    pos: tuple[int, int] = field(default=(0, 0), compare=False)


@dataclass(frozen=True)
class Var:
    name: str
    pos: tuple[int, int] = field(default=(0, 0), compare=False)


@dataclass(frozen=True)
class Neg:
    operand: Expr
    pos: tuple[int, int] = field(default=(0, 0), compare=False)


@dataclass(frozen=True)
class Binary:
    op: str
    left: Expr
    right: Expr
    pos: tuple[int, int] = field(default=(0, 0), compare=False)


@dataclass(frozen=True)
class Call:
    fn: str
    args: tuple[Expr, ...]
    pos: tuple[int, int] = field(default=(0, 0), compare=False)


Expr = Num | Var | Neg | Binary | Call


def names(e: Expr) -> set[str]:
    """Every variable name that occurs in ``e``."""
    if isinstance(e, Var):
        return {e.name}
    if isinstance(e, Num):
        return set()
    if isinstance(e, Neg):
        return names(e.operand)
    if isinstance(e, Binary):
        return names(e.left) | names(e.right)
    return set().union(*(names(a) for a in e.args))


def calls(e: Expr) -> set[str]:
    """Every function name called in ``e``."""
    if isinstance(e, (Var, Num)):
        return set()
    if isinstance(e, Neg):
        return calls(e.operand)
    if isinstance(e, Binary):
        return calls(e.left) | calls(e.right)
    return {e.fn}.union(*(calls(a) for a in e.args))


def substitute(e: Expr, values: dict[str, Expr]) -> Expr:
    """Replace variables by expressions (used to inline parameters)."""
    if isinstance(e, Var):
        return values.get(e.name, e)
    if isinstance(e, Num):
        return e
    if isinstance(e, Neg):
        return Neg(substitute(e.operand, values), e.pos)
    if isinstance(e, Binary):
        return Binary(e.op, substitute(e.left, values), substitute(e.right, values), e.pos)
    return Call(e.fn, tuple(substitute(a, values) for a in e.args), e.pos)


def hoist(e: Expr, var: str) -> tuple[Expr, list[Expr]]:
    """``e`` with each largest subtree that does not contain ``var`` (and is more than a number
    or a name) replaced by a variable ``#0``, ``#1``, .. (no spec name starts with ``#``), and
    those subtrees in that order: what stays the same while only ``var`` changes."""
    parts: list[Expr] = []

    def walk(x: Expr) -> Expr:
        free = names(x)
        if var not in free:
            if not free or isinstance(x, Var):
                return x
            parts.append(x)
            return Var(f"#{len(parts) - 1}", x.pos)
        if isinstance(x, Neg):
            return Neg(walk(x.operand), x.pos)
        if isinstance(x, Binary):
            return Binary(x.op, walk(x.left), walk(x.right), x.pos)
        if isinstance(x, Call):
            return Call(x.fn, tuple(walk(a) for a in x.args), x.pos)
        return x

    return walk(e), parts


def to_text(e: Expr) -> str:
    """Fully parenthesised text of ``e`` (parsable again)."""
    if isinstance(e, Num):
        return repr(float(e.value))
    if isinstance(e, Var):
        return e.name
    if isinstance(e, Neg):
        return f"(-{to_text(e.operand)})"
    if isinstance(e, Binary):
        return f"({to_text(e.left)} {e.op} {to_text(e.right)})"
    return f"{e.fn}({', '.join(to_text(a) for a in e.args)})"
