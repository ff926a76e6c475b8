"""Benchmarks and measurements: `zenpref bench ...` (figures, never timed assertions)."""
