"""Bridges between spec expression trees (:mod:`fxtgen.model.expr`) and CasADi SX."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import casadi as ca

from fxtgen.model.expr import ARITHMETIC, Binary, Call, Expr, Neg, Num, Var

_SX_FUNCTIONS: dict[str, Callable[..., ca.SX]] = {
    "sin": ca.sin,
    "cos": ca.cos,
    "tan": ca.tan,
    "exp": ca.exp,
    "log": ca.log,
    "sqrt": ca.sqrt,
    "sinh": ca.sinh,
    "cosh": ca.cosh,
    "tanh": ca.tanh,
    "asin": ca.asin,
    "acos": ca.acos,
    "atan": ca.atan,
    "asinh": ca.asinh,
    "acosh": ca.acosh,
    "atanh": ca.atanh,
    "abs": ca.fabs,
    "sign": ca.sign,
    "atan2": ca.atan2,
    "min": ca.fmin,
    "max": ca.fmax,
}

#: CasADi operations printed as calls of a C99 math.h function, by that function's name
LIBM_CALLS = {
    ca.OP_SIN: "sin",
    ca.OP_COS: "cos",
    ca.OP_TAN: "tan",
    ca.OP_ASIN: "asin",
    ca.OP_ACOS: "acos",
    ca.OP_ATAN: "atan",
    ca.OP_SINH: "sinh",
    ca.OP_COSH: "cosh",
    ca.OP_TANH: "tanh",
    ca.OP_ASINH: "asinh",
    ca.OP_ACOSH: "acosh",
    ca.OP_ATANH: "atanh",
    ca.OP_EXP: "exp",
    ca.OP_LOG: "log",
    ca.OP_SQRT: "sqrt",
    ca.OP_FABS: "fabs",
    ca.OP_FLOOR: "floor",
    ca.OP_CEIL: "ceil",
    ca.OP_ERF: "erf",
    ca.OP_POW: "pow",
    ca.OP_CONSTPOW: "pow",
    ca.OP_ATAN2: "atan2",
    ca.OP_FMIN: "fmin",
    ca.OP_FMAX: "fmax",
    ca.OP_FMOD: "fmod",
    ca.OP_COPYSIGN: "copysign",
    ca.OP_EXPM1: "expm1",
    ca.OP_LOG1P: "log1p",
}


def to_sx(e: Expr, env: Mapping[str, ca.SX | float]) -> ca.SX:
    """The SX of ``e`` with variables taken from ``env``."""
    if isinstance(e, Num):
        return ca.SX(e.value)
    if isinstance(e, Var):
        return ca.SX(env[e.name])
    if isinstance(e, Neg):
        return -to_sx(e.operand, env)
    if isinstance(e, Binary):
        a, b = to_sx(e.left, env), to_sx(e.right, env)
        return a**b if e.op == "^" else ARITHMETIC[e.op](a, b)
    return _SX_FUNCTIONS[e.fn](*(to_sx(a, env) for a in e.args))


_OP_TEXT = {
    ca.OP_ADD: "+",
    ca.OP_SUB: "-",
    ca.OP_MUL: "*",
    ca.OP_DIV: "/",
    ca.OP_POW: "^",
    ca.OP_CONSTPOW: "^",
}
_OP_CALL = {
    getattr(ca, "OP_" + k.upper()): k
    for k in (
        "sin",
        "cos",
        "tan",
        "exp",
        "log",
        "sqrt",
        "sinh",
        "cosh",
        "tanh",
        "asin",
        "acos",
        "atan",
        "asinh",
        "acosh",
        "atanh",
        "sign",
        "atan2",
    )
}
_OP_CALL.update({ca.OP_FABS: "abs", ca.OP_FMIN: "min", ca.OP_FMAX: "max"})


def from_sx(exprs: list[ca.SX], symbols: Mapping[str, ca.SX]) -> list[Expr]:
    """Expression trees of scalar SX ``exprs`` over the named ``symbols`` (Python front door).

    Raises ValueError naming the operation when an expression uses something the spec language
    cannot express.
    """
    names = list(symbols)
    f = ca.Function("from_sx", [ca.vertcat(*[symbols[n] for n in names])], [ca.vertcat(*exprs)])
    work: dict[int, Expr] = {}
    out: list[Expr] = [Num(0.0)] * len(exprs)
    for k in range(f.n_instructions()):
        op, i, o = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_INPUT:
            work[o[0]] = Var(names[i[1]])
        elif op == ca.OP_OUTPUT:
            out[o[1]] = work[i[0]]
        elif op == ca.OP_CONST:
            work[o[0]] = Num(float(f.instruction_constant(k)))
        elif op in _OP_TEXT:
            work[o[0]] = Binary(_OP_TEXT[op], work[i[0]], work[i[1]])
        elif op == ca.OP_NEG:
            work[o[0]] = Neg(work[i[0]])
        elif op == ca.OP_SQ:
            work[o[0]] = Binary("^", work[i[0]], Num(2.0))
        elif op == ca.OP_TWICE:
            work[o[0]] = Binary("*", Num(2.0), work[i[0]])
        elif op == ca.OP_INV:
            work[o[0]] = Binary("/", Num(1.0), work[i[0]])
        elif op == ca.OP_ASSIGN:
            work[o[0]] = work[i[0]]
        elif op in _OP_CALL:
            work[o[0]] = Call(_OP_CALL[op], tuple(work[j] for j in i))
        else:
            raise ValueError(
                f"CasADi operation {op} has no equivalent in the spec language "
                "(allowed: + - * / ^ and " + ", ".join(sorted(_SX_FUNCTIONS)) + ")"
            )
    return out
