"""C99 printer for CasADi SX Functions (the kernels of :mod:`fxtgen.derive.law`).

Prints a Function's instruction list (after CasADi's common-subexpression elimination) as one
straight-line C function over a stack work array, in double or float: float builds get
``f``-suffixed literals and the float variants of every math call, so nothing is promoted to
double. Output depends only on the Function, hence the same spec gives the same bytes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import casadi as ca

from fxtgen.codegen.branches import Node, common_prefix, guards, hoisted, schedule
from fxtgen.derive.symbolic import LIBM_CALLS

_INFIX = {ca.OP_ADD: "+", ca.OP_SUB: "-", ca.OP_MUL: "*", ca.OP_DIV: "/"}
_COMPARE = {ca.OP_LT: "<", ca.OP_LE: "<=", ca.OP_EQ: "==", ca.OP_NE: "!="}
#: Statements per printed function of a kernel printed in parts (fxtgen.codegen.build).
PART_SIZE = 2000


def literal(value: float, precision: str) -> str:
    """A C floating literal that round-trips ``value`` (f-suffixed for float)."""
    if not math.isfinite(value):
        raise ValueError(f"non-finite constant {value} in a kernel")
    text = repr(float(value))
    if "e" not in text and "." not in text:
        text += ".0"
    if precision == "float":
        text += "f"
    return f"({text})" if value < 0 else text


def function_name(op: int, precision: str) -> str:
    base = LIBM_CALLS[op]
    return base + "f" if precision == "float" else base


#: one instruction of a kernel: (operation, input operands, output operands, the constant of
#: an OP_CONST, else 0)
Instruction = tuple[int, tuple[int, ...], tuple[int, ...], float]


def instructions(f: ca.Function) -> list[Instruction]:
    """``f``'s instruction list, read from CasADi once per Function (kept on it): each of
    CasADi's per-instruction accessors is a call through SWIG (~1-2 us), and a build reads
    every kernel's list several times (flops, memo reads, statements): 1.6 s of an N = 12
    chain's render."""
    table = f.__dict__.get("_fxtgen_instructions")
    if table is None:
        table = [
            (
                op := f.instruction_id(k),
                tuple(f.instruction_input(k)),
                tuple(f.instruction_output(k)),
                float(f.instruction_constant(k)) if op == ca.OP_CONST else 0.0,
            )
            for k in range(f.n_instructions())
        ]
        f.__dict__["_fxtgen_instructions"] = table
    return table


def count_flops(f: ca.Function) -> dict[str, int]:
    """Arithmetic operations of a kernel by kind (for the arithmetic-limit estimate)."""
    counts = {"add/sub/mul": 0, "div": 0, "call": 0, "other": 0}
    for op, _, _, _ in instructions(f):
        if op in (ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_NEG, ca.OP_SQ, ca.OP_TWICE):
            counts["add/sub/mul"] += 1
        elif op in (ca.OP_DIV, ca.OP_INV):
            counts["div"] += 1
        elif op in LIBM_CALLS:
            counts["call"] += 1
        elif op not in (ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST, ca.OP_ASSIGN):
            counts["other"] += 1
    return counts


def print_kernel(
    f: ca.Function,
    cname: str,
    real: str,
    precision: str,
    args: tuple[str, ...] = ("s", "a", "m"),
    results: tuple[str, ...] = ("out",),
    part_size: int | None = PART_SIZE,
    lazy: Mapping[Entry, Path] | None = None,
    alias: Mapping[Entry, Entry] | None = None,
    unread: frozenset[Entry] = frozenset(),
) -> str:
    """``static void cname(const real *s, .., real *out, ..)`` computing ``f``: one pointer per
    input (``args``) and output (``results``) of the Function, over scalar locals with its
    branches evaluated lazily (:mod:`fxtgen.codegen.branches`). ``lazy``: output entry -> the
    conditions (on output entries of the same kernel) under which any later kernel reads it
    (:func:`input_paths`): it is computed only then, and written as 0 otherwise. ``alias``:
    input entry -> an entry holding the same value (:func:`_graph`); ``unread``: output entries
    no kernel reads (not written).

    A kernel of more than ``part_size`` statements (None: no limit) is printed as consecutive
    parts of at most that many, ``cname_0``, ``cname_1``, .., each a function over the kernel's
    work array (computing everything), called in turn by ``cname``: the same operations in the
    same order, in functions
    small enough for the compiler's time to stay linear in the code (and to compile on several
    cores, see fxtgen.codegen.build.compile_plan).
    """
    if part_size is None or f.n_instructions() <= part_size:
        return _whole(f, cname, real, precision, args, results, lazy or {}, alias or {}, unread)
    params = [f"const {real} *{a}" for a in args] + [f"{real} *{r}" for r in results]
    body, used = _statements(f, args, results, precision, alias or {})
    work = f"{real} w[{max(f.sz_w(), 1)}];"
    texts: list[str] = []
    calls: list[str] = []
    for start in range(0, len(body), part_size):
        part = range(start, min(start + part_size, len(body)))
        names = set().union(*(used[k] for k in part))
        mine = [(p, n) for p, n in zip(params, (*args, *results), strict=True) if n in names]
        pname = f"{cname}_{len(calls)}"
        writes = any(body[k].startswith("w[") for k in part)
        texts.append(
            _function(
                pname,
                [p for p, _ in mine] + [f"{'' if writes else 'const '}{real} *w"],
                [],
                [body[k] for k in part],
                names,
                (),
            )
        )
        calls.append(f"{pname}(" + ", ".join([n for _, n in mine] + ["w"]) + ");")
    texts.append(_function(cname, params, [work], calls, set().union(*used), args))
    return "\n".join(texts) + "\n"


def _function(
    cname: str,
    params: list[str],
    decls: list[str],
    body: list[str],
    names: set[str],
    args: tuple[str, ...],
) -> str:
    """A C function; ``(void)`` for each of ``args`` not in ``names`` (unused)."""
    lines = [f"static void {cname}({', '.join(params)})", "{"]
    lines += ["    " + d for d in decls]
    lines += [f"    (void){a};" for a in args if a not in names]
    lines += ["    " + b for b in body]
    lines.append("}")
    return "\n".join(lines)


def _statements(
    f: ca.Function,
    args: tuple[str, ...],
    results: tuple[str, ...],
    precision: str,
    alias: Mapping[Entry, Entry],
) -> tuple[list[str], list[set[str]]]:
    """The C statements of ``f``'s instructions over the work array ``w``, with the
    argument/result names each uses; an input with an ``alias`` read from the entry it stands
    for."""
    body: list[str] = []
    used: list[set[str]] = []
    for k, (op, i, o, c) in enumerate(instructions(f)):
        if op == ca.OP_INPUT:
            name, index = alias.get((args[i[0]], i[1]), (args[i[0]], i[1]))
            used.append({name})
            body.append(f"w[{o[0]}] = {name}[{index}];")
            continue
        if op == ca.OP_OUTPUT:
            used.append({results[o[0]]})
            body.append(f"{results[o[0]]}[{o[1]}] = w[{i[0]}];")
            continue
        used.append(set())
        if op == ca.OP_CONST:
            rhs = literal(c, precision)
        else:
            rhs = _rhs(f, k, [f"w[{j}]" for j in i], precision)
        body.append(f"w[{o[0]}] = {rhs};")
    return body, used


def _rhs(f: ca.Function, k: int, x: list[str], precision: str) -> str:
    """The C expression of instruction ``k`` of ``f`` (not an input, output or constant) over
    the operand expressions ``x``."""
    op = instructions(f)[k][0]
    if op in LIBM_CALLS:
        return f"{function_name(op, precision)}({', '.join(x)})"
    form = _FORMS.get(op)
    if form is None:
        raise NotImplementedError(f"no C printer for CasADi operation {op} in {f.name()}")
    return form.format(*x, one=literal(1.0, precision), zero=literal(0.0, precision))


#: the C expression of each operation that is not a libm call, over its operands {0}, {1}
_FORMS = {
    **{op: f"{{0}} {sign} {{1}}" for op, sign in _INFIX.items()},
    ca.OP_NEG: "-{0}",
    ca.OP_SQ: "{0} * {0}",
    ca.OP_TWICE: "{0} + {0}",
    ca.OP_INV: "{one} / {0}",
    ca.OP_ASSIGN: "{0}",
    ca.OP_SIGN: "(({0} > {zero}) ? {one} : (({0} < {zero}) ? -{one} : {0}))",
    ca.OP_IF_ELSE_ZERO: "(({0} != {zero}) ? {1} : {zero})",
    **{op: f"(({{0}} {sign} {{1}}) ? {{one}} : {{zero}})" for op, sign in _COMPARE.items()},
    ca.OP_NOT: "(({0} == {zero}) ? {one} : {zero})",
    ca.OP_AND: "((({0} != {zero}) && ({1} != {zero})) ? {one} : {zero})",
    ca.OP_OR: "((({0} != {zero}) || ({1} != {zero})) ? {one} : {zero})",
}


#: libm calls worth a branch of their own (not the single machine instructions)
_EXPENSIVE = frozenset(LIBM_CALLS) - {
    ca.OP_FABS,
    ca.OP_FLOOR,
    ca.OP_CEIL,
    ca.OP_FMIN,
    ca.OP_FMAX,
    ca.OP_COPYSIGN,
    ca.OP_SQRT,
}


#: (argument or result name, element): an entry of a kernel's input or output vectors
Entry = tuple[str, int]
#: the conditions under which an entry is read: (entry, True) for ``entry != 0``, (entry,
#: False) for ``entry == 0``, outermost first
Path = tuple[tuple[str, int, bool], ...]


def _graph(
    f: ca.Function, precision: str, args: tuple[str, ...], alias: Mapping[Entry, Entry]
) -> tuple[dict[int, Node], dict[int, str], dict[int, Entry]]:
    """``f``'s instructions as nodes (constants left out), the C name of each value (an element
    of the work array ``w`` of its own per computed value, in order; the literal of a
    constant) and the entry each input node reads. ``alias``: input entry -> an entry known to
    hold the same value (a memo slot another kernel wrote from the same value): inputs read
    the entry they stand for, and an instruction repeating an earlier one (same operation,
    same operands) is that one (one node: the value is computed once, as the same bits)."""
    names: dict[int, str] = {}
    nodes: dict[int, Node] = {}
    entries: dict[int, Entry] = {}
    slot: dict[int, int] = {}  # CasADi work slot -> the node (or constant) whose value it holds
    seen: dict[tuple, int] = {}  # (operation, operands) -> its first node
    computed = 0
    for k, (op, i, o, c) in enumerate(instructions(f)):
        if op == ca.OP_CONST:
            names[k] = literal(c, precision)
            slot[o[0]] = k
            continue
        if op == ca.OP_INPUT:
            entry = (args[i[0]], i[1])
            entry = alias.get(entry, entry)
            key: tuple = (op, entry)
        else:
            operands = tuple(slot[j] for j in i)
            key = (op, *(names[v] if v not in nodes else v for v in operands))
        if op != ca.OP_OUTPUT and key in seen:
            slot[o[0]] = seen[key]
            continue
        if op == ca.OP_INPUT:
            nodes[k] = Node(k, op, ())
            entries[k] = entry
        else:
            nodes[k] = Node(k, op, operands)
        if op != ca.OP_OUTPUT:
            seen[key] = k
            slot[o[0]] = k
            names[k] = f"w[{computed}]"
            computed += 1
    return nodes, names, entries


def input_paths(
    f: ca.Function, args: tuple[str, ...], alias: Mapping[Entry, Entry] | None = None
) -> dict[Entry, Path]:
    """Input entry -> the conditions on input entries under which ``f`` reads it (the outer
    part of its guard that tests inputs directly: what a kernel filling those inputs can test
    too, see :func:`print_kernel`'s ``lazy``), printed with ``alias`` (:func:`_graph`)."""
    nodes, _, entries = _graph(f, "double", args, alias or {})
    guard = guards(nodes, lambda n: True)
    entry = entries.__getitem__

    def test(c: int) -> tuple[str, int, bool] | None:
        n = nodes[c]
        if n.op == ca.OP_INPUT:
            return (*entry(c), True)
        if n.op == ca.OP_NOT and nodes[n.operands[0]].op == ca.OP_INPUT:
            return (*entry(n.operands[0]), False)
        return None

    found: dict[Entry, list[Path]] = {}
    for k, n in nodes.items():
        if n.op == ca.OP_INPUT:
            tests = [test(c) for c in guard[k]]
            cut = tests.index(None) if None in tests else len(tests)
            found.setdefault(entry(k), []).append(tuple(t for t in tests[:cut] if t))
    return {e: common_prefix(ps) for e, ps in found.items()}


def _lazy_outputs(
    f: ca.Function, nodes: dict[int, Node], results: tuple[str, ...], lazy: Mapping[Entry, Path]
) -> dict[int, tuple[int, ...]]:
    """``lazy`` (output entry -> conditions on output entries) as output node -> condition
    nodes, each an earlier node (a condition not computed before the output ends the path)."""
    table = instructions(f)
    writes = {
        (results[table[k][2][0]], table[k][2][1]): k
        for k, n in nodes.items()
        if n.op == ca.OP_OUTPUT
    }
    negation = {n.operands[0]: k for k, n in nodes.items() if n.op == ca.OP_NOT}
    out: dict[int, tuple[int, ...]] = {}
    for e, path in lazy.items():
        k = writes.get(e)
        conds: list[int] = []
        for name, index, positive in path:
            w = writes.get((name, index))
            c = None if w is None else nodes[w].operands[0]
            if c is not None and not positive:
                c = negation.get(c)
            if k is None or c is None or c >= k:
                break
            conds.append(c)
        if k is not None and conds:
            out[k] = tuple(conds)
    return out


def kernel_parts(
    f: ca.Function, real: str, precision: str, args: tuple[str, ...], results: tuple[str, ...]
) -> tuple[list[str], list[str]]:
    """The declarations and statements of ``f`` printed whole (:func:`print_kernel`'s body)
    over the arrays ``args`` and ``results``, for a template's function that declares those
    and goes on after them."""
    decls, body, _ = _whole_parts(f, real, precision, args, results, {}, {}, frozenset())
    return decls, body


def _whole(
    f: ca.Function,
    cname: str,
    real: str,
    precision: str,
    args: tuple[str, ...],
    results: tuple[str, ...],
    lazy: Mapping[Entry, Path],
    alias: Mapping[Entry, Entry],
    unread: frozenset[Entry],
) -> str:
    """``f`` as one C function (:func:`_whole_parts`)."""
    decls, body, used = _whole_parts(f, real, precision, args, results, lazy, alias, unread)
    params = [f"const {real} *{a}" for a in args] + [f"{real} *{r}" for r in results]
    return _function(cname, params, decls, body, used, args) + "\n"


def _whole_parts(
    f: ca.Function,
    real: str,
    precision: str,
    args: tuple[str, ...],
    results: tuple[str, ...],
    lazy: Mapping[Entry, Path],
    alias: Mapping[Entry, Entry],
    unread: frozenset[Entry],
) -> tuple[list[str], list[str], set[str]]:
    """``f``'s declarations, statements and the arguments they read: a work array with one
    element per value (none reused, so the statements can be reordered: gcc keeps them in
    registers all the same; constants inlined), its branches evaluated lazily
    (:mod:`fxtgen.codegen.branches`). Inside ``if (c != 0)``, ``c ? x : 0`` is ``x`` and
    ``!c`` is 0."""
    nodes, names, entries = _graph(f, precision, args, alias)
    table = instructions(f)
    for k in [k for k, n in nodes.items() if n.op == ca.OP_OUTPUT]:
        o = table[k][2]
        if (results[o[0]], o[1]) in unread:
            del nodes[k]
    events = schedule(
        nodes,
        guards(nodes, lambda n: n.op in _EXPENSIVE, _lazy_outputs(f, nodes, results, lazy)),
    )
    late = hoisted(nodes, events)
    zero = literal(0.0, precision)
    size = sum(1 for n in nodes.values() if n.op != ca.OP_OUTPUT)
    work = [f"{real} w[{size}];"] if size else []  # a kernel of constants only has none
    decls = work + [f"{names[k]} = {zero};" for k in sorted(late)]
    body: list[str] = []
    held: list[int] = []  # the conditions of the open blocks
    for kind, k in events:
        pad = "    " * len(held)
        if kind == "open":
            body.append(f"{pad}if ({names[k]} != {zero}) {{")
            held.append(k)
            continue
        if kind == "close":
            held.pop()
            body.append(f"{'    ' * len(held)}}}")
            continue
        op, _, o, _ = table[k]
        x = nodes[k].operands
        if op == ca.OP_OUTPUT:
            body.append(f"{pad}{results[o[0]]}[{o[1]}] = {names[x[0]]};")
            continue
        if op == ca.OP_INPUT:
            rhs = "{}[{}]".format(*entries[k])
        elif op == ca.OP_IF_ELSE_ZERO and x[0] in held:
            rhs = names[x[1]]
        elif op == ca.OP_NOT and x[0] in held:
            rhs = zero
        else:
            rhs = _rhs(f, k, [names[v] for v in x], precision)
        body.append(f"{pad}{names[k]} = {rhs};")
    return decls, body, {e[0] for e in entries.values()}
