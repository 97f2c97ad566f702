"""``scenecl sweep``: the benchmark under several domain shifts, one run per setting
(:mod:`scenecl.benchmark.runs.sweep`)."""

from __future__ import annotations

from scenecl.benchmark.config import load_config
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.home import project_path
from scenecl.benchmark.runs.runner import Runner
from scenecl.benchmark.runs.sweep import (
    CONTROLS,
    DEFAULT,
    GROUPS,
    SETTINGS,
    setting_config,
    share_pool,
    write_sweep_report,
)
from scenecl.benchmark.tracking.tracker import check_reachable, tracking_uri
from scenecl.strategies.registry import resolve_all


def chosen_settings(settings: list[str] | None, groups: list[str] | None) -> list[str]:
    """The settings to run, in the sweep's order: those named, or the default and those of the
    named groups, or all (the controls last)."""
    every = [*SETTINGS, *CONTROLS]
    for option, names, known in (("--settings", settings, every), ("--groups", groups, GROUPS)):
        unknown = [s for s in names or () if s not in known]
        if unknown:
            raise UserError(f"{option}: unknown {', '.join(unknown)}; known: {', '.join(known)}")
    if groups:
        return [s for s, (group, _) in SETTINGS.items() if s == DEFAULT or group in groups]
    return [s for s in every if s in settings] if settings else every


def cli(args) -> int:

    settings = chosen_settings(args.settings, args.groups)
    cfgs = {s: setting_config(args.config, args.overrides, s, args.seeds) for s in settings}
    base = load_config(args.config, args.overrides)
    uri = tracking_uri(base, args.tracking_uri)
    check_reachable(uri)
    runs = {}
    # data roots that may hold the pool: the base's, then each run's
    roots = [project_path(base.data.root)]
    for setting, cfg in cfgs.items():
        print(f"shift sweep: setting {setting!r} ({cfg.synthetic.shift.model_dump()})")
        share_pool(roots, project_path(cfg.data.root))
        runs[setting] = Runner(cfg, cfg.name, uri, resolve_all(cfg)).run().parent
        roots.append(project_path(cfg.data.root))
    out = write_sweep_report(project_path(cfgs[settings[0]].results_dir), runs)
    print("shift sweep report: " + ", ".join(str(p) for p in out))
    return 0
