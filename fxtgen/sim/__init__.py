"""Closed-loop simulation in Python of the derived law with the true plant."""
