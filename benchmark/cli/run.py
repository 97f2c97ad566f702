"""``scenecl run``: check everything a run needs before any work, then run the grid
(:class:`scenecl.benchmark.runs.runner.Runner`)."""

from __future__ import annotations

from scenecl.benchmark.config import Config, load_config
from scenecl.benchmark.data.reader import open_reader
from scenecl.benchmark.home import HOME_ENV, project_home, project_path
from scenecl.benchmark.path_names import check_name
from scenecl.benchmark.tracking.tracker import check_reachable, tracking_uri
from scenecl.mapping.backend import check_backend
from scenecl.strategies.registry import resolve_all
from scenecl.strategies.spec import StrategySpec


def cli(args) -> int:
    cfg, run_name, specs = check_run(args)
    # the pipeline (torch, Avalanche, Open3D: seconds to import) once the arguments hold, so
    # that a misspelt key or a bad name is said at once
    from scenecl.benchmark.executors.ray import check_address, import_ray
    from scenecl.benchmark.runs.runner import Runner

    if cfg.executor.kind == "ray":
        import_ray()  # installed?
        check_address(cfg.executor.address, cfg.executor.wait_timeout_s)
    uri = tracking_uri(cfg, args.tracking_uri)
    check_reachable(uri, cfg.executor.wait_timeout_s)
    print(f"project home: {project_home()} (the config's relative paths; {HOME_ENV} moves it)")
    print(f"data: {project_path(cfg.data.root)}, runs: {project_path(cfg.runs_dir) / run_name}, "
          f"results: {project_path(cfg.results_dir) / run_name}")
    print(f"MLflow tracking: {uri}")
    Runner(cfg, run_name, uri, specs, force=args.force).run()
    return 0


def check_run(args) -> tuple[Config, str, dict[str, StrategySpec]]:
    """What ``scenecl run`` checks before any work, each fault a :class:`UserError`: the config
    (its keys, types, ranges and names), the run name, every strategy and its settings, the
    mapping backend."""
    executor = [f"executor.kind={args.executor}"] if args.executor else []
    if args.ray_address:
        executor.append(f"executor.address={args.ray_address}")
    cfg = load_config(args.config, [*args.overrides, *executor])
    run_name = cfg.name if args.run_name is None else check_name(args.run_name, "--run-name")
    open_reader(cfg)  # data.source: its module imports and it is a SceneReader
    specs = resolve_all(cfg)
    check_backend(cfg.mapping.backend)
    return cfg, run_name, specs
