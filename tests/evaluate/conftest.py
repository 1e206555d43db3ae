"""Fixtures of the evaluation tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def skewed():
    """``skewed(binding)``: a binding whose controller's output kernel is off by a relative 1e-9
    (``factor``), a C that the pointwise check must fail."""

    def make(binding, factor: float = 1e-9):
        class Skewed(binding.Controller):
            def evaluate(self, s, warm=None):
                out = super().evaluate(s, warm)
                out["control"] = out["control"] * (1 + factor)
                return out

        return type("Skewed", (), {"Controller": Skewed})

    return make
