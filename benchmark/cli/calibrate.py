"""``scenecl calibrate``: the synthetic shift strength from properties of the data on the dev
scenes (:mod:`scenecl.benchmark.runs.calibration`)."""

from __future__ import annotations

from scenecl.benchmark.config import load_config
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.home import project_path
from scenecl.benchmark.runs.calibration import (
    FOLDER,
    STRENGTHS,
    candidate_config,
    write_calibration,
)
from scenecl.benchmark.runs.runner import Runner
from scenecl.benchmark.runs.sweep import share_pool
from scenecl.benchmark.tracking.tracker import check_reachable, tracking_uri
from scenecl.strategies.registry import resolve_all


def cli(args) -> int:

    strengths = sorted(set(args.strengths or STRENGTHS))
    if any(not 0.0 <= s <= 1.0 for s in strengths):
        raise UserError("--strengths: each must lie in [0, 1] (a share of full strength)")
    cfgs = {s: candidate_config(args.config, args.overrides, s) for s in strengths}
    base = load_config(args.config, args.overrides)
    uri = tracking_uri(base, args.tracking_uri)
    check_reachable(uri)
    roots = [project_path(base.data.root)]
    runs = {}
    for s, cfg in cfgs.items():
        print(f"calibration: strength {s:.2f} ({cfg.synthetic.shift.model_dump()})")
        share_pool(roots, project_path(cfg.data.root))
        runs[s] = Runner(cfg, cfg.name, uri, resolve_all(cfg)).run().parent
        roots.append(project_path(cfg.data.root))
    out = write_calibration(project_path(base.results_dir) / FOLDER, runs, cfgs)
    print(out[1].read_text())
    print("calibration: " + ", ".join(str(p) for p in out))
    return 0
