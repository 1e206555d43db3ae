"""Spec front end: YAML or a Python dict -> a validated :class:`~fxtgen.model.problem.Spec`."""
