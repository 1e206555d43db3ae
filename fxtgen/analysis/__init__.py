"""Analysis: a :class:`~fxtgen.model.problem.Spec` -> a resolved
:class:`~fxtgen.model.problem.Chain`."""
