"""Lazy evaluation of a kernel's branches (the order :mod:`fxtgen.codegen.printer` prints in).

CasADi keeps ``if_else(c, a, b)`` as ``if_else_zero(c, a) + if_else_zero(!c, b)`` and its own
generator computes both sides: the patched powers, tanh ratios, ramp, dead zone and projection
(docs/control-law.md sections 2-5) then pay for the transcendental side on every sample, though
on a tracking loop |zeta_i| < eps holds throughout. Here every instruction gets the guard under
which its value is needed, the longest common prefix over its uses of (the user's guard, plus
``c`` where the use is the value of an ``if_else_zero(c, .)``), and the instructions are
scheduled into nested ``if (c != 0)`` blocks: each instruction is computed exactly as before
(same operations, same operands), only not at all where its value would be multiplied away, so
the outputs are the same bits. Blocks without an expensive instruction (a libm call beyond the
single-instruction ones) are not opened: their instructions stay in the enclosing block.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TypeVar

import casadi as ca

T = TypeVar("T")

Guard = tuple[int, ...]
#: ("open", c): ``if (c != 0) {``; ("close", c): ``}``; ("node", k): instruction k.
Event = tuple[str, int]


@dataclass(frozen=True)
class Node:
    """One instruction of a kernel: its index, operation and operands (instruction indices;
    operands that are not nodes, e.g. constants, are not scheduled)."""

    k: int
    op: int
    operands: tuple[int, ...]


def guards(
    nodes: dict[int, Node],
    expensive: Callable[[Node], bool],
    lazy: Mapping[int, Guard] | None = None,
) -> dict[int, Guard]:
    """The conditions (outermost first) under which each node's value is needed, cut at the
    first block that holds no ``expensive`` node. ``lazy``: output node -> the conditions
    under which the value it writes is read at all (a memo value that later kernels use only
    inside a branch): it writes 0 otherwise. Their conditions must precede the output."""
    users: dict[int, list[Guard]] = defaultdict(list)
    guard: dict[int, Guard] = {}
    lazy = lazy or {}
    for k in sorted(nodes, reverse=True):
        g = common_prefix(users[k]) if users[k] else ()
        guard[k] = g
        n = nodes[k]
        for pos, v in enumerate(n.operands):
            if v in nodes:
                inner = g
                if n.op == ca.OP_IF_ELSE_ZERO and pos == 1 and n.operands[0] in nodes:
                    inner = (*g, n.operands[0])
                users[v].append(inner + lazy.get(k, ()))
        for j, c in enumerate(lazy.get(k, ())):
            users[c].append(g + lazy[k][:j])
    worth = {()} | {
        g[:j] for k, g in guard.items() if expensive(nodes[k]) for j in range(1, len(g) + 1)
    }
    out = {}
    for k, g in guard.items():
        j = len(g)
        while g[:j] not in worth:
            j -= 1
        out[k] = g[:j]
    return out


def common_prefix(seqs: Sequence[tuple[T, ...]]) -> tuple[T, ...]:
    """The longest tuple every one of ``seqs`` (at least one) starts with."""
    first = seqs[0]
    j = min(map(len, seqs))
    for g in seqs[1:]:
        while g[:j] != first[:j]:
            j -= 1
    return first[:j]


def schedule(nodes: dict[int, Node], guard: dict[int, Guard]) -> list[Event]:
    """The nodes in an order that evaluates each under its guard: within a block in their own
    order; a block's pending nodes (those before its consumer) emitted right before the first
    node outside it that reads one of them."""
    levels: dict[Guard, list[int]] = defaultdict(list)
    for k in sorted(nodes):
        levels[guard[k]].append(k)
    nxt: dict[Guard, int] = defaultdict(int)
    done: set[int] = set()
    events: list[Event] = []

    def emit(g: Guard, upto: int) -> None:
        todo = levels[g]
        while nxt[g] < len(todo) and todo[nxt[g]] < upto:
            k = todo[nxt[g]]
            nxt[g] += 1
            for x in nodes[k].operands:
                if x in nodes and x not in done:
                    enter(g, guard[x], k)
            events.append(("node", k))
            done.add(k)

    def enter(g: Guard, target: Guard, upto: int) -> None:
        """The blocks from ``g`` down to ``target``, with their pending nodes before upto."""
        inner = target[: len(g) + 1]
        events.append(("open", inner[-1]))
        emit(inner, upto)
        if len(target) > len(inner):
            enter(inner, target, upto)
        events.append(("close", inner[-1]))

    emit((), max(nodes, default=0) + 1)
    if len(done) != len(nodes):  # a guard without a consumer: a bug of guards()
        raise AssertionError(f"lazy schedule left {len(nodes) - len(done)} instructions out")
    return events


def hoisted(nodes: dict[int, Node], events: list[Event]) -> set[int]:
    """Nodes defined inside a block and read outside it (declared at the function's top)."""
    where: dict[int, tuple[int, ...]] = {}
    reads: list[tuple[int, tuple[int, ...]]] = []
    path: list[int] = []
    opened = 0
    for kind, k in events:
        if kind == "open":
            reads.append((k, tuple(path)))
            opened += 1
            path.append(opened)
        elif kind == "close":
            path.pop()
        else:
            where[k] = tuple(path)
            reads += [(v, where[k]) for v in nodes[k].operands if v in nodes]
    return {v for v, at in reads if at[: len(where[v])] != where[v]}
