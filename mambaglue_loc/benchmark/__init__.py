"""Benchmarks (measurements, not tests): `python -m mambaglue_loc.benchmark.latency`."""
