"""Targets beyond the C library and its binding: packagings of the generated code."""
