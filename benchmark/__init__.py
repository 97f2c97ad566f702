"""Benchmark framework: data, models, metrics, the Avalanche stream, runner, reports, CLI."""

import os

# OpenMP threads that spin while waiting collapse when processes share the cores (parallel jobs,
# tests): measured here 0.36 s vs 10.8 s per training step with 2 threads on 2 busy cores.
# Must be set before torch loads libgomp; an explicit user setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
