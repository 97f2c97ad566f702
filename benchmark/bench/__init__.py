"""``scenecl bench``: reproducible speed benchmarks that report ratios against a baseline
measured side by side in the same run."""

import importlib

TARGETS = {
    "mapping": "scenecl.benchmark.bench.mapping",
    "train": "scenecl.benchmark.bench.train",
    "executor": "scenecl.benchmark.bench.executor",
}


def cli(args) -> int:
    return importlib.import_module(TARGETS[args.target]).run(args)
