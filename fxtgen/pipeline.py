"""The pipeline every front end runs: spec -> analysis -> law (docs/architecture.md).

The CLI, the Python API, campaigns, tests and benchmarks all start here: a spec file or a
:class:`~fxtgen.model.problem.Spec` becomes a :class:`Pipeline` holding the spec, its
:class:`~fxtgen.analysis.analyze.Analysis` (the resolved chain, kb, bounds) and the derived
:class:`~fxtgen.derive.law.Law` that codegen, the targets and the evaluations consume.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from fxtgen.errors import FxtError
from fxtgen.laws import FAMILIES
from fxtgen.model.problem import Spec
from fxtgen.spec.load import load_spec

if TYPE_CHECKING:  # CasADi loads with the first prepare, not with the import (the CLI's Ctrl-C)
    from fxtgen.analysis.analyze import Analysis
    from fxtgen.derive.law import Law


@dataclass
class Pipeline:
    """A spec carried through analysis and derivation; unpacks as ``spec, analysis, law``."""

    spec: Spec
    analysis: Analysis
    law: Law

    def __iter__(self) -> Iterator:
        return iter((self.spec, self.analysis, self.law))


def prepare(spec_path: str, *, nominal: bool = False, adaptation: bool = True) -> Pipeline:
    """Spec file -> :class:`Pipeline` for a command (see :func:`prepare_spec`)."""
    return prepare_spec(load_spec(spec_path), nominal=nominal, adaptation=adaptation)


def prepare_spec(spec: Spec, *, nominal: bool = False, adaptation: bool = True) -> Pipeline:
    """Spec -> :class:`Pipeline`; the options change the chain, not the spec: ``nominal``
    runs the nominal model as the plant, ``adaptation=False`` sets every mu_i = 0 (NN off)."""
    from fxtgen.analysis.analyze import analyze, check_chain
    from fxtgen.derive.law import derive

    analysis = analyze(spec)
    chain = analysis.chain
    if nominal:
        chain = replace(chain, plant=chain.nominal)  # the kernels stay the same
    law = replace(analysis.law, chain=chain)
    if not adaptation:
        if not FAMILIES[chain.law].adaptive:
            raise FxtError(f"--no-adaptation: law {chain.law} has no adaptation to switch off")
        chain = replace(chain, steps=tuple(replace(s, mu=0.0) for s in chain.steps))
        law = derive(chain)
    analysis.chain = chain
    check_chain(spec, law)
    return Pipeline(spec, analysis, law)
