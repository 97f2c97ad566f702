"""``scenecl bench``: reproducible speed benchmarks that report ratios against a baseline
measured side by side in the same run."""

TARGETS = {
    "mapping": "scenecl.benchmark.bench.mapping",
    "train": "scenecl.benchmark.bench.train",
    "executor": "scenecl.benchmark.bench.executor",
    "online": "scenecl.benchmark.bench.online",
}


