"""Benchmarks and the paper-comparison harness (composition root: may import every layer)."""
