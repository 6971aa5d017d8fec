"""Benchmarks and reproductions; each writes its tables and plots to docs/."""
