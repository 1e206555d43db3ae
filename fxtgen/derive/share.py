"""Values computed once per step across the kernels (docs/codegen.md, work per step).

The kernels are cut apart for Newton (fxtgen.derive.law), and CasADi's common-subexpression
elimination works inside one kernel only: a value that a later kernel builds again from the same
operands (sin(x1) of f_i at alpha_i, an RBF sum, the patch tests S_p and S_q of theta share, ..)
would be computed twice per step. :func:`share` finds every such node (the same operation on the
same operands; a memo read stands for the value that fills it) and hands it on through the memo
instead: the first stage computing it exports it, the later kernels read it. The same operations
on the same operands, so the values are bit-identical.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import casadi as ca

from fxtgen.derive.symbolic import LIBM_CALLS

_COMMUTATIVE = {ca.OP_ADD, ca.OP_MUL}
_LEAF = {ca.OP_INPUT, ca.OP_CONST}
_CSE = {"cse": True}


@dataclass
class Stage:
    """A stage kernel's SX: its outputs [w_i, z..], the memo symbols it fills, their values."""

    out: ca.SX
    syms: ca.SX
    vals: ca.SX


@dataclass
class _Graph:
    """A kernel's instructions as nodes: operation, operands (node indices; for an input its
    (input, nonzero)), constant, and a structural key (equal keys, equal values)."""

    f: ca.Function
    op: list[int] = field(default_factory=list)
    args: list[tuple[int, ...]] = field(default_factory=list)
    const: dict[int, float] = field(default_factory=dict)
    key: list[int] = field(default_factory=list)
    outputs: list[list[int]] = field(default_factory=list)  # per output: node per nonzero
    match: dict[int, tuple[int, int]] = field(default_factory=dict)  # node -> (stage, node)
    reads: dict[int, ca.SX] = field(default_factory=dict)  # node -> memo symbol read
    exports: dict[int, ca.SX] = field(default_factory=dict)  # node -> memo symbol written


def share(
    s: ca.SX, a: ca.SX, head: ca.SX, stages: list[Stage], residuals: list[ca.SX], out: ca.SX
) -> tuple[list[Stage], list[ca.SX], ca.SX]:
    """``stages``, ``residuals`` and ``out`` (SX over s, a and the memo [head, the stages'
    symbols]) with every value that a stage computes and a later kernel computes again read
    from the memo: appended to the values (and symbols) of the first stage computing it."""
    args = [s, a, ca.vertcat(head, *[st.syms for st in stages])]
    interned: dict[tuple, int] = {}
    memo_key = {k: _intern(interned, ("head", k)) for k in range(head.numel())}
    first: dict[int, tuple[int, int]] = {}
    offset = head.numel()
    stage_graphs, graphs = [], []
    for j, st in enumerate(stages):
        g = _graph(ca.Function("stage", args, [st.out, st.vals], _CSE), interned, memo_key, first)
        for k, key in enumerate(g.key):
            if g.op[k] not in _LEAF:
                first.setdefault(key, (j, k))
        for nz, k in enumerate(g.outputs[1]):
            memo_key[offset + nz] = g.key[k]
        offset += st.syms.numel()
        r = _graph(ca.Function("residual", args, [residuals[j]], _CSE), interned, memo_key, first)
        stage_graphs.append(g)
        graphs += [g, r]
    graphs.append(_graph(ca.Function("output", args, [out], _CSE), interned, memo_key, first))
    for g in reversed(graphs):  # a later kernel's reads are exports of earlier stages
        for k, (j, jk) in _reads(g).items():
            src = stage_graphs[j]
            if jk not in src.exports:
                src.exports[jk] = ca.SX.sym(f"x{j}_{len(src.exports)}")
            g.reads[k] = src.exports[jk]
    scalars = [ca.vertsplit(x) for x in args]
    new_stages = []
    for st, g in zip(stages, stage_graphs, strict=True):
        (w, vals), extra = _rebuild(g, scalars, list(g.exports))
        new_stages.append(
            Stage(w, ca.vertcat(st.syms, *g.exports.values()), ca.vertcat(vals, *extra))
        )
    new_res = [_rebuild(g, scalars)[0][0] for g in graphs[1:-1:2]]
    return new_stages, new_res, _rebuild(graphs[-1], scalars)[0][0]


def _intern(table: dict[tuple, int], key: tuple) -> int:
    return table.setdefault(key, len(table))


def _graph(
    f: ca.Function,
    interned: dict[tuple, int],
    memo_key: dict[int, int],
    first: dict[int, tuple[int, int]],
) -> _Graph:
    """The nodes of ``f``; those an earlier stage computes (``first``) are marked where a memo
    read saves work (a call, or an operation on computed operands)."""
    g = _Graph(f)
    g.outputs = [[-1] * f.nnz_out(i) for i in range(f.n_out())]
    writer: dict[int, int] = {}  # work slot -> node that last wrote it
    for k in range(f.n_instructions()):
        op, ins, outs = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_OUTPUT:
            g.outputs[outs[0]][outs[1]] = writer[ins[0]]
            continue
        node = len(g.op)
        if op == ca.OP_INPUT:
            key = memo_key[ins[1]] if ins[0] == 2 else _intern(interned, ("in", *ins))
            operands: tuple[int, ...] = tuple(ins)
        elif op == ca.OP_CONST:
            g.const[node] = float(f.instruction_constant(k))
            key = _intern(interned, ("c", g.const[node].hex()))
            operands = ()
        else:
            operands = tuple(writer[i] for i in ins)
            ks = [g.key[i] for i in operands]
            key = _intern(interned, (op, *(sorted(ks) if op in _COMMUTATIVE else ks)))
            if key in first and (op in LIBM_CALLS or any(g.op[i] not in _LEAF for i in operands)):
                g.match[node] = first[key]
        writer[outs[0]] = node
        g.op.append(op)
        g.args.append(operands)
        g.key.append(key)
    return g


def _reads(g: _Graph) -> dict[int, tuple[int, int]]:
    """The marked nodes that the outputs and exports reach without passing another marked
    node: the values the kernel reads from the memo."""
    stack = [k for outs in g.outputs for k in outs] + list(g.exports)
    seen: set[int] = set()
    reads = {}
    while stack:
        k = stack.pop()
        if k in seen:
            continue
        seen.add(k)
        if k in g.match:
            reads[k] = g.match[k]
        elif g.op[k] not in _LEAF:
            stack.extend(g.args[k])
    return reads


def _values(g: _Graph, scalars: list[list[ca.SX]], nodes: list[int]) -> list[ca.SX]:
    """SX of ``nodes`` (memo reads where the kernel reads), built bottom-up."""
    need: set[int] = set()
    stack = list(nodes)
    while stack:
        k = stack.pop()
        if k not in need:
            need.add(k)
            if k not in g.reads and g.op[k] not in _LEAF:
                stack.extend(g.args[k])
    sx: dict[int, ca.SX] = {}
    unary, binary = ca.SX.unary, ca.SX.binary
    for k in sorted(need):
        op, operands = g.op[k], g.args[k]
        if k in g.reads:
            sx[k] = g.reads[k]
        elif op == ca.OP_INPUT:
            sx[k] = scalars[operands[0]][operands[1]]
        elif op == ca.OP_CONST:
            sx[k] = ca.SX(g.const[k])
        elif len(operands) == 1:
            sx[k] = unary(op, sx[operands[0]])
        else:
            sx[k] = binary(op, sx[operands[0]], sx[operands[1]])
    return [sx[k] for k in nodes]


def _rebuild(
    g: _Graph, scalars: list[list[ca.SX]], extra: Sequence[int] = ()
) -> tuple[list[ca.SX], list[ca.SX]]:
    """(the kernel's outputs, their sparsity kept; the SX of the ``extra`` nodes), one SX per
    node of its common-subexpression-eliminated graph: what is built from them needs no CSE
    of its own (the Functions of :meth:`fxtgen.derive.law.ParametricLaw.bind`)."""
    flat = _values(g, scalars, [k for outs in g.outputs for k in outs] + list(extra))
    out, at = [], 0
    for i, nodes in enumerate(g.outputs):
        sp = g.f.sparsity_out(i)
        out.append(ca.SX(sp, ca.vertcat(*flat[at : at + len(nodes)])) if nodes else ca.SX(sp))
        at += len(nodes)
    return out, flat[at:]
