"""Benchmarks of powersvc and the simulator (benchmarks/README.md); run with ``python -m benchmarks``."""

__all__: list[str] = []
