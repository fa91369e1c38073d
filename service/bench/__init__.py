"""Benchmarks: the latency harness (replay, service and probe on loopback) and
the in-process stage benches."""
