"""Solver backends of the safe-distribution program, one per file, chosen by name."""
