"""Throughput and scaling benchmarks (python -m benchmarks.run)."""
