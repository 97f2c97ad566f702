"""``scenecl generate``: render the synthetic benchmark in ScanNet's layout
(:mod:`scenecl.benchmark.data.synthetic.generate`)."""

from __future__ import annotations

from scenecl.benchmark.config import load_config
from scenecl.benchmark.data.synthetic.generate import format_summary, generate_dataset
from scenecl.benchmark.files import reported_full
from scenecl.benchmark.home import project_path


def cli(args) -> int:
    cfg = load_config(args.config, args.overrides)
    out = args.out or project_path(cfg.data.root)
    with reported_full(out):
        summary = generate_dataset(cfg.synthetic, out)
    print(format_summary(summary))
    return 0
