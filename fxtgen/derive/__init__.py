"""Derivation: a resolved chain -> the CasADi law (lazy Taylor series, sharing, the smooth
start)."""
