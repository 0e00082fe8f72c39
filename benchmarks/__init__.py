"""Benchmarks: ``python -m benchmarks.<name>``; each prints a small table and its ratio last."""
