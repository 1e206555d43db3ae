"""The fair peer of the generated C: CasADi's own C code generator applied to kernel Functions,
wrapped in the same template (Newton, faults, state) under the controller name ``<name>_cg``, so
that one executable can step both (benchmarks/pair_harness.c).

The kernels are either fxtgen's own (the printers compared on equal work) or the baseline: the
same law derived without the step-cost economies of the generator (each step's RBF Gaussians by one
exp per node, pow for S_p and S_q, f_i evaluated whole in every Newton residual, the smooth
start's blend computed in the first kernel at every step, a value two kernels need computed by
both), i.e. what
CasADi's code generator gives for the law written plainly in CasADi.
"""

from __future__ import annotations

import re
from contextlib import ExitStack
from unittest import mock

import casadi as ca
from common import uncut

from fxtgen.codegen.build import Codegen
from fxtgen.derive import jets
from fxtgen.derive import law as law_module
from fxtgen.laws.fxt import symbolic as fxt


def _direct_gaussians(zd, nodes, g):
    out = []
    for c in nodes:
        d = zd - c
        out.append(jets.exp(g * (d * d)))
    return out


def baseline_law(chain):
    """``chain`` derived without the step-cost economies (the kernels of a plain derivation)."""
    plain_pow = jets.powc
    unshared = fxt.rbf_energy
    with ExitStack() as stack:
        stack.enter_context(mock.patch.object(fxt, "grid_gaussians", _direct_gaussians))
        stack.enter_context(
            mock.patch.object(
                fxt, "rbf_energy", lambda step, features, shared=None: unshared(step, features)
            )
        )
        stack.enter_context(
            mock.patch.object(jets, "powc", lambda a, r, by_log=False: plain_pow(a, r))
        )
        stack.enter_context(mock.patch.object(law_module, "hoist", lambda e, var: (e, [])))
        stack.enter_context(mock.patch.object(law_module, "cut_series", uncut))
        stack.enter_context(
            mock.patch.object(
                law_module, "share", lambda s, a, head, stages, res, out: (stages, res, out)
            )
        )
        return law_module.derive(chain)


KERNELS_START = "/* ---- kernels:"
KERNELS_END = "/* The output on a fault"


def _wrapper(
    f: ca.Function,
    cname: str,
    real: str,
    results: tuple[str, ...],
    args: tuple[str, ...] = ("s", "a", "m"),
    printed: str | None = None,
) -> str:
    """``static void printed(const real *s, const real *a, const real *m, real *out..)`` (the
    printed kernel's signature: ``args`` in, ``results`` out) calling CasADi's ``cg_<cname>``."""
    ins = ", ".join(f"const {real} *{x}" for x in args)
    outs = ", ".join(f"{real} *{r}" for r in results)
    arg = " ".join(f"arg[{k}] = {x};" for k, x in enumerate(args))
    res = " ".join(f"res[{k}] = {r};" for k, r in enumerate(results))
    return (
        f"static void {printed or cname}({ins}, {outs})\n"
        "{\n"
        f"    const {real} *arg[{len(args)}];\n    {real} *res[{len(results)}];\n"
        f"    casadi_int iw[{max(f.sz_iw(), 1)}];\n    {real} w[{max(f.sz_w(), 1)}];\n"
        f"    {arg} {res}\n"
        f"    (void)cg_{cname}(arg, res, iw, w, 0);\n}}\n"
    )


def casadi_variant(gen: Codegen, law=None) -> dict[str, str]:
    """``<name>_cg.c`` / ``<name>_cg.h``: ``gen``'s controller with CasADi's C of the kernels of
    ``law`` (default: ``gen``'s own)."""
    law = law or gen.law
    files = Codegen(law, gen.precision, gen.spec_file).render()
    name, real = gen.name, f"{gen.name}_real"
    cg = ca.CodeGenerator(
        f"{name}_cg_kernels.c", {"with_header": False, "casadi_real": real, "prefix": "cg_"}
    )
    wrappers = []
    sam = ("s", "a", "m")
    kernels = [(f, sam, ("out", "mw"), f.name()) for f in law.stages]
    kernels += [(f, sam, ("out",), f.name()) for f in law.residuals]
    kernels.append((law.output, sam, ("out",), "output"))
    # the smooth start's kernels, under fxtgen.codegen.build's names
    if law.blend is not None:
        kernels.insert(0, (law.blend, ("s",), ("m",), "blend"))
    if law.start is not None:
        kernels.append((law.start, ("s",), ("c",), "start_offset"))
    for f, args, results, printed in kernels:
        renamed = ca.Function(f"cg_{f.name()}", f.sx_in(), f.call(f.sx_in()))
        cg.add(renamed)
        wrappers.append(_wrapper(renamed, f.name(), real, results, args, printed))
    c = files[f"{name}.c"]
    head, rest = c.split(KERNELS_START, 1)
    tail = rest[rest.index(KERNELS_END) :]
    c = (
        head
        + "/* ---- kernels: CasADi's C code generator on the same Functions ---- */\n"
        + cg.dump()
        + "\n"
        + "\n".join(wrappers)
        + "\n"
        + tail
    )
    h = files[f"{name}.h"]

    def rename(text: str) -> str:
        text = re.sub(rf"\b{name}", f"{name}_cg", text)
        return re.sub(rf"\b{name.upper()}", f"{name.upper()}_CG", text)

    return {f"{name}_cg.c": rename(c), f"{name}_cg.h": rename(h)}
