"""Benchmarks: each a command that prints a table, with ratios against a baseline run beside it."""

import edgempc  # noqa: F401  (first: one BLAS thread, as the processes flown have)
