"""Metrics for poses (evo), depth and views, shared by ``dpsr evaluate`` and the benchmarks."""
