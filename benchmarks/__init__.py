"""Latency and throughput benchmarks of tubempc: `python -m benchmarks [--quick] [--json FILE]`."""
