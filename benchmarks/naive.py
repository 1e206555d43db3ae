"""The naive baseline of the scaling benchmark: the same law, alpha' by nested forward mode.

fxtgen derives the time derivatives of the virtual controls with lazily memoised Taylor series
(:mod:`fxtgen.derive.jets`), cuts the graph at each Newton solve (stage values handed on through a
memo)
and lets CasADi eliminate common subexpressions. The textbook alternative differentiates each
virtual control's SX expression along the nominal flow vector with one forward-mode product,
``alpha_{i-1}' = jtimes(alpha_{i-1}, v, v')`` over v = (t, X, theta, a, yd), where the expression
of alpha_{i-1} already contains the product nested for alpha_{i-2}', and so on.

:func:`derive_naive` runs fxtgen's own :func:`fxtgen.derive.law.derive` (so the law is the same:
affine and
Newton steps, exact coupling, NN terms, patched powers, ramp) with three changes:

- ``jets.derivative(s)`` becomes ``constant(jtimes(s[0], v, v'))``: only value coefficients are
  ever built, every derivative is a fresh forward-mode product (the implicit-function rule of a
  Newton step still gives a_j' through the same products);
- no graph cut (``Tape.freeze`` is a no-op: each kernel recomputes what it needs; the smooth
  start's blend inline, not a kernel of its own);
- no CSE (``ca.Function`` without the ``cse`` option).
"""

from __future__ import annotations

import contextlib
import types

import casadi as ca
from common import uncut

import fxtgen.derive.jets as J
import fxtgen.derive.law as L
from fxtgen.derive.law import Law
from fxtgen.model.problem import Chain


class _NoCse(types.ModuleType):
    """``casadi`` with ``Function(..., {"cse": True})`` turned into ``Function(...)``."""

    def __init__(self) -> None:
        super().__init__("casadi_nocse")

    def __getattr__(self, name):
        return getattr(ca, name)

    @staticmethod
    def Function(name, ins, outs, opts=None):  # noqa: N802 (casadi's name)
        opts = {k: v for k, v in (opts or {}).items() if k != "cse"}
        return ca.Function(name, ins, outs, opts)


@contextlib.contextmanager
def _naive_jets():
    flows: list[tuple[ca.SX, J.Flow | None]] = []
    orig = (J.derivative, J.Flow, J.time, J.Tape.freeze, L.ca, L.cut_series)

    class Flow(orig[1]):
        def __init__(self, value, label):
            super().__init__(value, label)
            # one flow per symbol: the first (the chain's; the smooth start's nominal copy
            # under `flow: compensated` reads its coefficients, never a derivative)
            if not any(ca.is_equal(value, sym) for sym, _ in flows):
                flows.append((value, self))

    def time(t):
        flows.append((t, None))
        return orig[2](t)

    def derivative(s: J.Series) -> J.Series:
        v = ca.vertcat(*[sym for sym, _ in flows])
        d = ca.vertcat(
            *[1.0 if f is None else (f.rhs[0] if f.rhs is not None else 0.0) for _, f in flows]
        )
        return J.constant(ca.jtimes(s[0], v, d))

    def freeze(self, name):
        return ca.SX(0, 1), ca.SX(0, 1)

    J.derivative, J.Flow, J.time, J.Tape.freeze, L.ca = derivative, Flow, time, freeze, _NoCse()
    L.cut_series = uncut
    try:
        yield
    finally:
        J.derivative, J.Flow, J.time, J.Tape.freeze, L.ca, L.cut_series = orig


def derive_naive(chain: Chain) -> Law:
    """The law of :func:`fxtgen.derive.law.derive`, derived the naive way (see the module
    docstring)."""
    with _naive_jets():
        return L.derive(chain)
