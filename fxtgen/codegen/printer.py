"""C99 printer for CasADi SX Functions (the kernels of :mod:`fxtgen.derive.law`).

Prints a Function's instruction list (after CasADi's common-subexpression elimination) as one
straight-line C function over a stack work array, in double or float: float builds get
``f``-suffixed literals and the float variants of every math call, so nothing is promoted to
double. Output depends only on the Function, hence the same spec gives the same bytes.
"""

from __future__ import annotations

import math

import casadi as ca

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


def count_flops(f: ca.Function) -> dict[str, int]:
    """Arithmetic operations of a kernel by kind (for the arithmetic-limit estimate)."""
    counts = {"add/sub/mul": 0, "div": 0, "call": 0, "other": 0}
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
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
) -> str:
    """``static void cname(const real *s, .., real *out, ..)`` computing ``f``: one pointer per
    input (``args``) and output (``results``) of the Function.

    A kernel of more than ``part_size`` statements (None: no limit) is printed as consecutive
    parts of at most that many, ``cname_0``, ``cname_1``, .., each a function over the kernel's
    work array, called in turn by ``cname``: the same operations in the same order, in functions
    small enough for the compiler's time to stay linear in the code (and to compile on several
    cores, see fxtgen.codegen.build.compile_plan).
    """
    params = [f"const {real} *{a}" for a in args] + [f"{real} *{r}" for r in results]
    body, used = _statements(f, args, results, precision)
    work = f"{real} w[{max(f.sz_w(), 1)}];"
    if part_size is None or len(body) <= part_size:
        return _function(cname, params, [work], body, set().union(*used), args) + "\n"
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
    f: ca.Function, args: tuple[str, ...], results: tuple[str, ...], precision: str
) -> tuple[list[str], list[set[str]]]:
    """The C statements of ``f``'s instructions, with the argument/result names each uses."""
    one, zero = literal(1.0, precision), literal(0.0, precision)
    body: list[str] = []
    used: list[set[str]] = []
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        i = f.instruction_input(k)
        o = f.instruction_output(k)
        x = [f"w[{j}]" for j in i]
        if op == ca.OP_INPUT:
            used.append({args[i[0]]})
            body.append(f"w[{o[0]}] = {args[i[0]]}[{i[1]}];")
            continue
        if op == ca.OP_OUTPUT:
            used.append({results[o[0]]})
            body.append(f"{results[o[0]]}[{o[1]}] = w[{i[0]}];")
            continue
        used.append(set())
        if op == ca.OP_CONST:
            rhs = literal(float(f.instruction_constant(k)), precision)
        elif op in _INFIX:
            rhs = f"{x[0]} {_INFIX[op]} {x[1]}"
        elif op == ca.OP_NEG:
            rhs = f"-{x[0]}"
        elif op == ca.OP_SQ:
            rhs = f"{x[0]} * {x[0]}"
        elif op == ca.OP_TWICE:
            rhs = f"{x[0]} + {x[0]}"
        elif op == ca.OP_INV:
            rhs = f"{one} / {x[0]}"
        elif op == ca.OP_ASSIGN:
            rhs = x[0]
        elif op in LIBM_CALLS:
            rhs = f"{function_name(op, precision)}({', '.join(x)})"
        elif op == ca.OP_SIGN:
            rhs = f"(({x[0]} > {zero}) ? {one} : (({x[0]} < {zero}) ? -{one} : {x[0]}))"
        elif op == ca.OP_IF_ELSE_ZERO:
            rhs = f"(({x[0]} != {zero}) ? {x[1]} : {zero})"
        elif op in _COMPARE:
            rhs = f"(({x[0]} {_COMPARE[op]} {x[1]}) ? {one} : {zero})"
        elif op == ca.OP_NOT:
            rhs = f"(({x[0]} == {zero}) ? {one} : {zero})"
        elif op == ca.OP_AND:
            rhs = f"((({x[0]} != {zero}) && ({x[1]} != {zero})) ? {one} : {zero})"
        elif op == ca.OP_OR:
            rhs = f"((({x[0]} != {zero}) || ({x[1]} != {zero})) ? {one} : {zero})"
        else:
            raise NotImplementedError(f"no C printer for CasADi operation {op} in {f.name()}")
        body.append(f"w[{o[0]}] = {rhs};")
    return body, used
