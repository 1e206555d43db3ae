"""The C's formula at a point without double rounding: the kernels the C is printed from
(CasADi's instruction lists) evaluated in long double (x87 extended, 64-bit mantissa, 11 bits
more than double), the Newton roots refined in long double too. The same kernels in double minus
this is the formula's own rounding there, part of the floor of `fxtgen verify`'s pointwise row
(docs/verification.md)."""

from __future__ import annotations

import casadi as ca
import numpy as np

from fxtgen.derive.law import Law

LD = np.longdouble
#: Newton steps in long double from the C's double root (quadratic convergence: 2 suffice).
REFINE = 3


def _binary(fn):
    return lambda x, y, c: fn(x, y)


def _unary(fn):
    return lambda x, y, c: fn(x)


def _if_else_zero(x, y, c):
    return np.where(x != 0, y, LD(0))


_OPS = {
    ca.OP_ADD: _binary(np.add),
    ca.OP_SUB: _binary(np.subtract),
    ca.OP_MUL: _binary(np.multiply),
    ca.OP_DIV: _binary(np.divide),
    ca.OP_POW: _binary(np.power),
    ca.OP_CONSTPOW: _binary(np.power),
    ca.OP_FMIN: _binary(np.fmin),
    ca.OP_FMAX: _binary(np.fmax),
    ca.OP_ATAN2: _binary(np.arctan2),
    ca.OP_HYPOT: _binary(np.hypot),
    ca.OP_COPYSIGN: _binary(np.copysign),
    ca.OP_FMOD: _binary(np.fmod),
    ca.OP_LT: _binary(lambda x, y: (x < y).astype(LD)),
    ca.OP_LE: _binary(lambda x, y: (x <= y).astype(LD)),
    ca.OP_EQ: _binary(lambda x, y: (x == y).astype(LD)),
    ca.OP_NE: _binary(lambda x, y: (x != y).astype(LD)),
    ca.OP_AND: _binary(lambda x, y: ((x != 0) & (y != 0)).astype(LD)),
    ca.OP_OR: _binary(lambda x, y: ((x != 0) | (y != 0)).astype(LD)),
    ca.OP_IF_ELSE_ZERO: _if_else_zero,
    ca.OP_NOT: _unary(lambda x: (x == 0).astype(LD)),
    ca.OP_NEG: _unary(np.negative),
    ca.OP_ASSIGN: _unary(np.copy),
    ca.OP_SQ: _unary(np.square),
    ca.OP_TWICE: _unary(lambda x: 2 * x),
    ca.OP_INV: _unary(lambda x: 1 / x),
    ca.OP_SQRT: _unary(np.sqrt),
    ca.OP_EXP: _unary(np.exp),
    ca.OP_EXPM1: _unary(np.expm1),
    ca.OP_LOG: _unary(np.log),
    ca.OP_LOG1P: _unary(np.log1p),
    ca.OP_FABS: _unary(np.abs),
    ca.OP_SIGN: _unary(np.sign),
    ca.OP_FLOOR: _unary(np.floor),
    ca.OP_CEIL: _unary(np.ceil),
    ca.OP_SIN: _unary(np.sin),
    ca.OP_COS: _unary(np.cos),
    ca.OP_TAN: _unary(np.tan),
    ca.OP_ASIN: _unary(np.arcsin),
    ca.OP_ACOS: _unary(np.arccos),
    ca.OP_ATAN: _unary(np.arctan),
    ca.OP_SINH: _unary(np.sinh),
    ca.OP_COSH: _unary(np.cosh),
    ca.OP_TANH: _unary(np.tanh),
    ca.OP_ASINH: _unary(np.arcsinh),
    ca.OP_ACOSH: _unary(np.arccosh),
    ca.OP_ATANH: _unary(np.arctanh),
}


def run(f: ca.Function, args: list[np.ndarray]) -> list[np.ndarray]:
    """An SX Function's outputs in long double, for P points at once: ``args[k]`` of shape
    (nnz_in(k), P) -> dense outputs of shape (rows_out(k), P), instruction by instruction."""
    P = args[0].shape[1]
    work: dict[int, np.ndarray] = {}
    outs = [np.zeros((f.size1_out(k), P), dtype=LD) for k in range(f.n_out())]
    rows = [f.sparsity_out(k).row() for k in range(f.n_out())]
    with np.errstate(all="ignore"):
        for k in range(f.n_instructions()):
            op, i, o = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
            if op == ca.OP_INPUT:
                work[o[0]] = np.asarray(args[i[0]][i[1]], dtype=LD)
            elif op == ca.OP_OUTPUT:
                outs[o[0]][rows[o[0]][o[1]]] = work[i[0]]
            elif op == ca.OP_CONST:
                work[o[0]] = np.full(P, f.instruction_constant(k), dtype=LD)
            elif op in _OPS:
                x = work[i[0]]
                y = work[i[1]] if len(i) > 1 else None
                work[o[0]] = _OPS[op](x, y, None)
            else:
                raise NotImplementedError(f"CasADi operation {op} in {f.name()}")
    return outs


def _kernel(f):
    """(Function, extra parameter inputs) of a Law kernel (a parametric evaluator's kernels
    carry their parameter values)."""
    if isinstance(f, ca.Function):
        return f, []
    return f.f, [f.p]


def _call(f, P: int, *args: np.ndarray) -> list[np.ndarray]:
    fn, extra = _kernel(f)
    more = [np.repeat(np.asarray(p, dtype=LD).reshape(-1, 1), P, axis=1) for p in extra]
    return run(fn, [*args, *more])


def exact(law: Law, s: np.ndarray, a: np.ndarray) -> list[dict]:
    """The output kernel's quantities (as :meth:`Law.split_output`) at P points, s (P, ns) and
    the C's Newton roots a (P, na), computed in long double, the roots refined by
    :data:`REFINE` long-double Newton steps on each implicit step's f_i = w_i."""
    s = np.asarray(s, dtype=LD).T
    P = s.shape[1]
    a = np.array(a, dtype=LD).reshape(P, law.na).T.copy()
    m = np.zeros((law.nm, P), dtype=LD)
    if law.blend is not None:
        m[: law.nb] = _call(law.blend, P, s)[0]
    for j, (stage, res) in enumerate(zip(law.stages, law.residuals, strict=True)):
        o, vals = _call(stage, P, s, a, m)
        m[law.memo_offsets[j] : law.memo_offsets[j] + vals.shape[0]] = vals
        for _ in range(REFINE):
            fv, slope = _call(res, P, s, a, m)[0]
            with np.errstate(all="ignore"):
                step = np.where(slope != 0, (fv - o[0]) / slope, LD(0))
            a[j] -= np.where(np.isfinite(step), step, LD(0))
    out = _call(law.output, P, s, a, m)[0]
    return [law.split_output(out[:, p].astype(float)) for p in range(P)]
