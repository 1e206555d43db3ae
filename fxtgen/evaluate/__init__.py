"""Evaluation: verify against the reference, the robustness battery, margins, gains, campaigns."""
