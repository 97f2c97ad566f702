"""The ``scenecl`` command. Subcommands import their modules lazily: torch and Avalanche are
slow to import and most commands need only part of the stack."""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import logging
import os
import signal
import sys
import textwrap
import traceback

from scenecl import __version__
from scenecl.benchmark.config import preset_names
from scenecl.benchmark.errors import DiskFullError, UserError
from scenecl.benchmark.files import DISK_FULL
from scenecl.benchmark.runtime.allocator import keep_freed_memory

# subcommand → its module under scenecl.benchmark.cli; its cli(args) returns an exit code.
COMMANDS = {
    "generate": "generate",
    "pretrain": "pretrain",
    "pseudo-label": "pseudo_label",
    "evaluate": "evaluate",
    "run": "run",
    "sweep": "sweep",
    "calibrate": "calibrate",
    "report": "report",
    "bench": "bench",
}


# subcommand → (what it does, examples): each --help's description and epilog
ABOUT = {
    "generate": ("Render the synthetic benchmark (adaptation scenes and the pre-training pool) "
                 "in ScanNet's layout under data.root; sequences already there are kept.",
                 ["scenecl generate --config smoke", "scenecl generate --config synthetic "
                  "--out data/synthetic"]),
    "pretrain": ("Pre-train the network on the pre-training pool; the result is cached by the "
                 "config's hash and an interrupted training resumes.",
                 ["scenecl pretrain --config smoke", "scenecl pretrain --config synthetic "
                  "pretrain.epochs=20"]),
    "pseudo-label": ("Fuse one scene's labels (ground truth or a network's PNG predictions) in "
                     "a 3D semantic map and render it back into every camera: OUT/labels/, "
                     "mesh.ply, confidence.ply, preview.png, summary.json.",
                     ["scenecl pseudo-label --scene data/synthetic/scans/scene0000_00 "
                      "--labels gt --out out/scene0000_00"]),
    "evaluate": ("Score predictions (a folder of NYU40 PNGs, or a checkpoint run on the frames) "
                 "against a scene's ground truth.",
                 ["scenecl evaluate --pred out/scene0000_00/labels --scene "
                  "data/synthetic/scans/scene0000_00", "scenecl evaluate --checkpoint "
                  "model.pt --scene data/synthetic/scans/scene0000_00 --json"]),
    "run": ("Run the benchmark grid (strategies x scenes x rounds x seeds): data, "
            "pre-training, jobs, then results/<run>/ (metrics.csv, report). A rerun resumes; "
            "it ends with the best non-oracle network on adaptation and generalization.",
            ["scenecl run --config smoke", "scenecl run --config synthetic seeds=[0,1,2] "
             "--run-name synthetic-3seeds", "scenecl run --config smoke --executor ray"]),
    "sweep": ("Run the benchmark under several domain shifts (one run per setting) and write "
              "the sweep's report in results/<base>-shift-sweep/.",
              ["scenecl sweep --config smoke --settings default consistent-1.0 --seeds 0",
               "scenecl sweep --config synthetic --groups appearance"]),
    "calibrate": ("Choose the synthetic benchmark's shift strength on the dev scenes from "
                  "properties of the data and the pre-trained network only (no adaptation "
                  "runs): one run per candidate strength, then results/calibration/.",
                  ["scenecl calibrate --config synthetic", "scenecl calibrate --config smoke "
                   "--strengths 0.3 0.65"]),
    "report": ("Write tables, statistics and figures of a run from its metrics.csv or from "
               "MLflow; or, with --check, say whether a results folder may be stale.",
               ["scenecl report --run synthetic", "scenecl report --check results/synthetic",
                "scenecl report --run synthetic-epochs24 --versus synthetic",
                "scenecl report --tracking-uri http://127.0.0.1:5000 --experiment scenecl"]),
    "bench": ("Reproducible speed benchmarks: each measured side by side with its baseline, "
              "as ratios.", ["scenecl bench mapping --config smoke", "scenecl bench train "
                             "--config smoke --json bench.json",
                             "scenecl bench online --config smoke"]),
}


def _common(default) -> argparse.ArgumentParser:
    """Options accepted before and after the subcommand (a parent parser). The top level and the
    subcommands need their own instances: a parent's actions, defaults included, are shared."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("-v", "--verbose", action="store_true", default=default, help="debug logging")
    p.add_argument("-q", "--quiet", action="store_true", default=default,
                   help="warnings and errors only on stderr: no progress, no INFO log")
    return p


def _subcommand(sub, parent: argparse.ArgumentParser, name: str, help: str):
    description, examples = ABOUT[name]
    return sub.add_parser(name, help=help, description=textwrap.fill(description, 79),
                          parents=[parent],
                          epilog="examples:\n" + "".join(f"  {e}\n" for e in examples),
                          formatter_class=argparse.RawDescriptionHelpFormatter)


def _config_args(p: argparse.ArgumentParser, required: bool = False) -> None:
    presets = "|".join(preset_names())
    p.add_argument("--config", required=required, help=f"preset ({presets}) or a YAML file")
    p.add_argument("overrides", nargs="*", metavar="key.sub=value", help="config overrides")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scenecl",
        description="Continual adaptation of semantic segmentation from posed RGB-D sequences.",
        parents=[_common(default=False)],
    )
    parser.add_argument("--version", action="version", version=f"scenecl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    # SUPPRESS: a subcommand without -v must not reset a -v given before it to False
    add = functools.partial(_subcommand, sub, _common(default=argparse.SUPPRESS))

    p = add("generate", help="write the synthetic benchmark in ScanNet's layout")
    _config_args(p)
    p.add_argument("--out", help="output root (default: the config's data.root)")

    p = add("pretrain", help="pre-train the network on the pre-training pool")
    _config_args(p)
    p.add_argument("--force", action="store_true", help="retrain even if a cached result exists")

    p = add("pseudo-label", help="fuse labels of one scene in 3D and render them back")
    p.add_argument("--scene", required=True, help="ScanNet scene folder <root>/scans/<scene>")
    p.add_argument("--labels", required=True, help="'gt' or 'pred:DIR' (PNGs named like frames)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--voxel-size", type=float, help="voxel size in metres")
    p.add_argument("--fallback", choices=["ignore", "prediction"], help="undefined-pixel policy")
    p.add_argument("--min-confidence", type=float, help="undefined below this voxel confidence")
    _config_args(p)

    p = add("evaluate", help="score predictions against a scene's ground truth")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--pred", help="folder of uint8 NYU40 PNGs named like the frames")
    src.add_argument("--checkpoint", help="network checkpoint to run on the scene")
    p.add_argument("--scene", required=True, help="ScanNet scene folder <root>/scans/<scene>; "
                   "with --split, a benchmark scene id (scene0000)")
    p.add_argument("--split", choices=["adapt", "test"], help="with --checkpoint: the config's "
                   "adaptation or test frames of the scene, at its training resolution, as a run "
                   "scores them (the online protocol's stream is the adapt split)")
    p.add_argument("--ignore-undefined", action="store_true", help="skip pixels predicted 0")
    p.add_argument("--json", action="store_true", help="write the scores as JSON to stdout")
    _config_args(p)

    p = add("run", help="run the benchmark grid (strategies x scenes x rounds x seeds)")
    _config_args(p, required=True)
    p.add_argument("--run-name", help="results go to results/<run name> (default: config name)")
    p.add_argument("--tracking-uri", help="MLflow tracking URI (default: sqlite in the run dir)")
    p.add_argument("--force", action="store_true", help="start again: the earlier run "
                   "(runs/<run>, results/<run> and its MLflow runs) is moved aside as "
                   "<run>.replaced-<time>, not deleted")
    p.add_argument("--executor", choices=["local", "ray"],
                   help="where the jobs run (default: executor.kind, local)")
    p.add_argument("--ray-address", help="Ray cluster to join: auto or HOST:PORT (default: "
                   "executor.address; none starts Ray on this machine)")

    p = add("sweep", help="the benchmark under several domain shifts: when 3D fusion helps")
    _config_args(p, required=True)
    which = p.add_mutually_exclusive_group()
    which.add_argument("--settings", nargs="+", metavar="SETTING",
                       help="which settings (default: all ten and the control revisit-0): "
                       "default, <group>-<level> (e.g. consistent-0.25, appearance-1.0), "
                       "revisit-0")
    which.add_argument("--groups", nargs="+", metavar="GROUP",
                       help="the default and these groups' settings: consistent, appearance, "
                       "viewpoint")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2],
                   help="seeds: each pre-trains and adapts its own networks")
    p.add_argument("--tracking-uri", help="MLflow tracking URI (default: sqlite in the run dir)")

    p = add("calibrate", help="choose the synthetic shift strength from properties of the data "
            "(dev scenes, no adaptation): results/calibration/")
    _config_args(p, required=True)
    p.add_argument("--strengths", nargs="+", type=float, metavar="S",
                   help="candidate shares of every factor's full strength (default: 0.35 0.5 "
                   "0.65 0.8)")
    p.add_argument("--tracking-uri", help="MLflow tracking URI (default: sqlite in the run dir)")

    p = add("report", help="tables and figures from a run")
    p.add_argument("--run", help="run name under results/")
    p.add_argument("--tracking-uri", help="read runs from this MLflow server")
    p.add_argument("--experiment", help="MLflow experiment name (with --tracking-uri)")
    p.add_argument("--out", help="output folder (default: <results-dir>/<run>)")
    p.add_argument("--versus", metavar="BASE", help="also compare the run's findings with run "
                   "BASE of the same scenes, paired by scene: versus.md / versus.csv")
    p.add_argument("--results-dir", help="where runs' metrics.csv live (default: results/ in "
                   "the project home, as `scenecl run` writes them)")
    p.add_argument("--check", metavar="RESULTS_FOLDER", help="only say whether the results in "
                   "RESULTS_FOLDER may be stale: whether the code changed since its "
                   "provenance.json (exit 1), comments and formatting apart; a sweep's folder "
                   "setting by setting")

    p = add("bench", help="reproducible speed benchmarks, ratios against a baseline")
    p.add_argument("target", choices=["mapping", "train", "executor", "online"],
                   help="what to time: mapping (fusion and pseudo-label rendering, against "
                   "Open3D's TSDF integration and a bare ray cast), train (training and "
                   "inference throughput, against a plain PyTorch loop and a bare step), "
                   "executor (the job grid one job at a time, in local workers and on Ray), "
                   "online (per frame, predict + integrate + adapt of each online strategy, "
                   "against predict alone)")
    p.add_argument("--repeats", type=int, help="executor, online: interleaved runs of each "
                   "side (2)")
    p.add_argument("--json", help="also write the figures to this JSON file")
    _config_args(p)
    return parser


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # Overrides after an option (`bench executor --config X key=value`): argparse gives them
    # no positional once the command's first positionals are read; they are overrides too.
    if extra and hasattr(args, "overrides") and all("=" in e and not e.startswith("-")
                                                    for e in extra):
        args.overrides = [*(args.overrides or []), *extra]
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    return args


def main(argv: list[str] | None = None) -> int:
    # OpenMP threads that spin while waiting collapse when processes share the cores (parallel
    # jobs, tests): measured 0.36 s vs 10.8 s per training step with 2 threads on 2 busy cores.
    # Set before a command imports torch (libgomp reads it once); a user's own setting wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    keep_freed_memory()  # before the first large allocation: the training steps reuse it
    args = parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    restore_logging = _log_to_stderr(level, quiet=args.quiet)
    module = f"scenecl.benchmark.cli.{COMMANDS[args.command]}"
    # a cluster scheduler stops a job with SIGTERM: the same clean stop as Ctrl-C
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        return int(importlib.import_module(module).cli(args) or 0)
    except UserError as e:
        return _fail(args, str(e), getattr(e, "trace", ""))
    except BrokenPipeError:  # what reads the output left (`| head`): end as SIGPIPE would
        with contextlib.suppress(OSError, ValueError):  # Python's flush at exit would fail too
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except OSError as e:  # an output or cache location: read-only, full, a file for a folder
        where = e.filename2 or e.filename or "a file"  # a rename names its target second
        if e.errno in DISK_FULL:
            return _fail(args, str(DiskFullError(where)))
        return _fail(args, f"{where}: {e.strerror or e}. Make it a writable folder with free "
                     "space (or point runs_dir / results_dir / data.cache_dir elsewhere), then "
                     "rerun the same command to resume")
    except KeyboardInterrupt:
        msg = f"scenecl {args.command}: interrupted; rerun the same command to resume"
        print(msg, file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
        restore_logging()


def _log_to_stderr(level: int, quiet: bool):
    """The command's log on stderr at ``level``; returns what puts the logging back as it was,
    so that :func:`main` called again in one process (a script, the tests) logs alike, once."""
    root, mlflow = logging.getLogger(), logging.getLogger("mlflow")
    before = root.level, mlflow.level
    handler = logging.StreamHandler()  # sys.stderr as it is now
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root.addHandler(handler)
    root.setLevel(level)
    if quiet:  # MLflow logs through a handler of its own
        mlflow.setLevel(logging.WARNING)

    def restore():
        root.removeHandler(handler)
        root.setLevel(before[0])
        mlflow.setLevel(before[1])
    return restore


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _fail(args, message: str, trace: str = "") -> int:
    """One line on stderr, exit code 2. With -v the traceback first: ``trace`` (a failed job's,
    from wherever it ran), else this process's."""
    if args.verbose and trace:
        print(trace, end="", file=sys.stderr)
    elif args.verbose:
        traceback.print_exc()
    print(f"scenecl {args.command}: error: {message}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
