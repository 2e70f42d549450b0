"""Benchmarks: speed measurements run as `python -m benchmarks.<name>`."""
