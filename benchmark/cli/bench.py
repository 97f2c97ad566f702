"""``scenecl bench``: reproducible speed benchmarks that report ratios against a baseline
measured side by side in the same run (:mod:`scenecl.benchmark.bench`)."""

from __future__ import annotations

import importlib

from scenecl.benchmark.bench import TARGETS


def cli(args) -> int:
    return importlib.import_module(TARGETS[args.target]).run(args)
