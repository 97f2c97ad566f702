"""Benchmark framework: data, models, metrics, the pipeline, executors, runs, tracking,
reports and the ``scenecl`` command."""
