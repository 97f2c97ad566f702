"""Benchmark framework: data, models, metrics, the Avalanche stream, runner, reports, CLI."""
