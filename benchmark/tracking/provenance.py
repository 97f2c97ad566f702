"""Where a result comes from: the git commit of the code that ran (and its uncommitted changes),
the package versions, the config and pre-trained weights hashes, and the machine.

``scenecl run`` writes them as ``results/<run>/provenance.json`` (:func:`write_provenance`), the
report renders them as ``provenance.md`` (:func:`to_markdown`), and ``scenecl report --check``
says whether the results may be stale (:func:`check`): whether the code that can move a number
changed since, by a hash of the package's Python source and presets with comments, docstrings
and formatting normalised away (:func:`code_hash`).
"""

from __future__ import annotations

import collections
import json
import logging
import os
import platform
import time
from pathlib import Path

from scenecl.benchmark.errors import UserError
from scenecl.benchmark.files import write_json_atomic
from scenecl.benchmark.models.checkpoint import model_from_checkpoint, weights_hash
from scenecl.benchmark.models.pretrained import network_seeds, pretrained_path
from scenecl.benchmark.runtime.device import resolve_device
from scenecl.benchmark.runtime.progress import duration
from scenecl.benchmark.tracking.code_version import (
    _code_commits,
    _git,
    _running_code,
    commit_code_hash,
    running_code_hash,
)

log = logging.getLogger(__name__)

VERSIONED = ("torch", "avalanche-lib", "open3d", "numba", "numpy", "mlflow", "pandas", "scenecl")
LISTED = 20  # uncommitted files named, at most
FILE = "provenance.json"


def versions() -> dict[str, str | None]:
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def machine(device) -> dict:
    """This process's machine: CPU model, cores, torch threads, device, OS."""
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in
                   Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "logical_cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "device": str(device),
            "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
            "os": platform.platform()}  # fmt: skip


def pretrained_weights(cfg) -> list[dict]:
    """Per pre-trained network of the run (one per seed with ``pretrain.per_seed``): the first
    seed that uses it, its path (where ``ensure_pretrained`` finds it, without training it) and
    its weights hash, the one that names its pseudo-labels (None when the checkpoint is gone or
    damaged)."""

    out = []
    for seed in network_seeds(cfg):
        path, weights = pretrained_path(cfg, seed), None
        try:
            weights = weights_hash(model_from_checkpoint(path)[0])
        except (OSError, UserError) as e:
            log.warning("provenance: no weights hash of the pre-trained network %s (%s)", path, e)
        out.append({"seed": seed, "checkpoint": str(path), "weights_hash": weights})
    return out


def collect(cfg, jobs: tuple[int, int] = (0, 0), nodes: list[dict] | None = None,
            seconds: dict[str, float] | None = None) -> dict:
    """The provenance of a run of ``cfg`` made by this process; ``jobs``: (how many of the
    run's jobs this process ran, how many it has); ``nodes``: the machines that ran them as their
    workers saw them (:func:`machine`): with the Ray executor, every node that fits a job;
    default: this process's (the local executor); ``seconds``: the wall time of each stage
    it ran (data, pre-training, jobs; cached stages take next to nothing)."""

    commit, changed = _running_code()
    here = machine(resolve_device(cfg.device))
    return {
        "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "git": {"commit": commit, "dirty": bool(changed), "dirty_files": changed[:LISTED]},
        "code_hash": running_code_hash(),  # of versions' python; --check compares it
        "jobs": {"run": jobs[0], "total": jobs[1]},
        "versions": versions(),
        "config_hash": cfg.hash(),  # = the job records' config_hash
        "pretrained": pretrained_weights(cfg),
        "machine": here,  # the driver's: it wrote the results
        "executor": {"kind": cfg.executor.kind, "nodes": nodes or [here]},
        "seconds": {k: round(v, 1) for k, v in (seconds or {}).items()},
    }


def write_provenance(cfg, folder: str | Path, jobs: tuple[int, int],
                     nodes: list[dict] | None = None,
                     seconds: dict[str, float] | None = None) -> Path:
    """``folder/provenance.json``. A rerun that ran no job keeps the one there: its results were
    made by the process that ran the jobs."""
    path = Path(folder) / FILE
    if jobs[0] or not path.is_file():
        write_json_atomic(path, collect(cfg, jobs, nodes, seconds))
    return path


def read_provenance(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"no {path}: `scenecl run` writes it with the results it makes; "
                        "remake them with `scenecl run ... --force` (or, if the run did not "
                        "finish, rerun it)")
    try:
        prov = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"cannot read {path} ({e}); rerun the run to write it again") from None
    if not isinstance(prov, dict) or not all(isinstance(prov.get(k), dict)
                                             for k in ("git", "jobs", "versions", "machine")):
        raise UserError(f"{path} is not a scenecl provenance record; rerun the run to write it")
    return prov


def _networks(prov: dict) -> list[str]:
    """One line per pre-trained network, with its seed where the seeds have their own."""
    nets = prov.get("pretrained")
    if nets is None:  # written before each seed had a network: one, in two keys
        nets = [{"seed": 0, "checkpoint": prov.get("pretrained_checkpoint"),
                 "weights_hash": prov.get("weights_hash")}]
    lines = []
    for n in nets:
        seed = f" (seed {n['seed']})" if len(nets) > 1 else ""
        lines.append(f"pre-trained weights hash{seed}: `{n['weights_hash']}` (`{n['checkpoint']}`)")
    return lines


def summary(prov: dict) -> list[str]:
    """One line each: commit, jobs, config and weights hashes, versions, machine, date."""
    git, jobs, m = prov["git"], prov["jobs"], prov["machine"]
    tree = f"uncommitted changes to {_listed(git)}" if git.get("dirty") else "clean tree"
    return [
        f"commit: `{git.get('commit')}` ({tree})",
        f"jobs run by the process recorded: {jobs.get('run')} of {jobs.get('total')}",
        f"config hash: `{prov.get('config_hash')}`",
        *_networks(prov),
        "versions: " + ", ".join(f"{k} {v or 'not installed'}"
                                 for k, v in prov["versions"].items()),
        f"machine: {_machine(m)}; {m.get('os')}",
        *_executor(prov.get("executor")),
        *_times(prov.get("seconds")),
        f"written: {prov.get('written')}",
    ]  # fmt: skip


def _machine(m: dict) -> str:
    gpu = f" ({m['gpu']})" if m.get("gpu") else ""
    return (f"{m.get('cpu')}, {m.get('logical_cpus')} logical CPUs, {m.get('torch_threads')} "
            f"torch threads, device {m.get('device')}{gpu}")


def _executor(ex: dict | None) -> list[str]:
    """Where the jobs ran, when not in the process that wrote the record: Ray's nodes, or the
    local executor's worker processes (at their own torch threads)."""
    if not ex:
        return []
    if ex.get("kind") == "local":
        return [f"jobs ran in {n['workers']} local worker processes of {n.get('torch_threads')} "
                "torch thread(s) each" for n in ex.get("nodes", [])[:1] if n.get("workers")]
    nodes = collections.Counter(_machine(n) for n in ex.get("nodes", []))
    return [f"jobs ran on: {ex['kind']}, " + "; ".join(f"{k} × {n}" for k, n in nodes.items())]


def stage_times(seconds: dict[str, float]) -> str:
    """``data 2 min 41 s, pre-training 7 min 55 s, …; in all 23 min 6 s``."""
    parts = [f"{k} {duration(v)}" for k, v in seconds.items()]
    return ", ".join(parts) + f"; in all {duration(sum(seconds.values()))}"


def _times(seconds: dict | None) -> list[str]:
    return [f"wall time of the stages this process ran: {stage_times(seconds)}"] if seconds \
        else []


def to_markdown(prov: dict, title: str = "Provenance") -> str:
    return f"## {title}\n\n" + "".join(f"- {line}\n" for line in summary(prov))


def _listed(git: dict) -> str:
    files = git.get("dirty_files") or []
    return ", ".join(files) + (f" (the first {LISTED})" if len(files) >= LISTED else "")


def _minor(version: str | None) -> str | None:
    return ".".join(version.split(".")[:2]) if version else None


def _made_by_hash(prov: dict, top: Path, commit: str) -> str | None:
    """:func:`code_hash` of the code that made the results, as this Python parses it: the
    recorded one (made by the same minor version), else, for a clean tree, that of its commit
    (a record older than the hash); None when neither is known."""
    recorded = prov.get("code_hash")
    if recorded and _minor(prov["versions"].get("python")) == _minor(platform.python_version()):
        return recorded
    return None if prov["git"].get("dirty") else commit_code_hash(top, commit)


def sweep_settings(folder: Path) -> list[Path]:
    """The setting folders of a sweep's results (each with its own provenance), sorted."""
    return sorted(p.parent for p in Path(folder).glob(f"*/{FILE}"))


def check(folder: str | Path) -> int:
    """``scenecl report --check``: whether the results in ``folder`` may be stale, i.e. were
    made by other code than HEAD's of the checkout holding ``folder`` (else of the one holding
    this package): other code is a different :func:`code_hash`, or, where it cannot be compared,
    a commit since that touches code. A sweep's folder is checked setting by setting. Prints
    the verdict and the record; returns 0 (the same code), 1 (the code changed since, or was
    not committed) or raises UserError."""
    path = Path(folder) / FILE
    if not path.is_file() and (settings := sweep_settings(Path(folder))):
        rcs = [check(s) for s in settings]
        stale = [s.name for s, rc in zip(settings, rcs, strict=True) if rc]
        print(f"{folder}: {len(settings)} settings, " + (
            f"{len(stale)} may be stale ({', '.join(stale)})" if stale
            else "all made by the current code"))
        return max(rcs)
    prov = read_provenance(path)
    # results kept outside a checkout (results_dir elsewhere) were made by this package's code
    top = (_git("rev-parse", "--show-toplevel", repo=Path(folder))
           or _git("rev-parse", "--show-toplevel"))
    if top is None:
        raise UserError(f"neither {folder} nor the scenecl package is in a git checkout: --check "
                        f"compares {path} with the code's history; run it in a clone")
    rec, git, jobs = prov["git"].get("commit"), prov["git"], prov["jobs"]
    if not rec:
        raise UserError(f"{path} records no commit (the run's code was not a git checkout): "
                        "there is no history to compare with")
    if _git("cat-file", "-e", f"{rec}^{{commit}}", repo=Path(top)) is None:
        raise UserError(f"{path} records commit {rec}, which the checkout {top} does not have "
                        "(a shallow clone? `git fetch --unshallow`), so the code cannot be "
                        "compared")
    if not jobs.get("run"):
        raise UserError(f"{path} was written by a rerun that ran none of the run's jobs: the "
                        "code that made them is unknown; `scenecl run --force` remakes them")
    head = _git("rev-parse", "HEAD", repo=Path(top))
    made_by = _made_by_hash(prov, Path(top), rec)
    same_ast = made_by is not None and made_by == commit_code_hash(Path(top), head)
    lines, rc = [], 0
    commits = _code_commits(Path(top), rec) if rec != head else []
    if rec == head:
        lines.append(f"{folder}: made by the current commit {rec}")
    elif not commits:
        lines.append(f"{folder}: made by commit {rec}; the commits since change only results/ "
                     f"and *.md docs: the same code as the current commit {head}")
    elif same_ast:
        lines.append(f"{folder}: made by commit {rec}; {len(commits)} commit(s) since touch the "
                     "code, none changes its AST (only comments, docstrings, formatting or "
                     f"tests): the same code as the current commit {head}")
    else:
        rc = 1
        lines.append(f"{folder}: made by commit {rec}; {len(commits)} commit(s) since change the "
                     "code:")
        for header, files in commits:
            lines += [f"  {header}", *(f"      {f}" for f in files)]
    if git.get("dirty") and same_ast:
        lines.append(f"{folder}: the results were made from uncommitted changes (to the files "
                     "listed below) whose code has the current commit's AST")
    elif git.get("dirty"):
        rc = 1
        lines.append(f"{folder}: the results were made from uncommitted changes (to the "
                     "files listed below), not from a commit")
    if jobs["run"] < jobs.get("total", 0):  # a resumed run: the earlier processes left no record
        lines.append(f"{folder}: {jobs['total'] - jobs['run']} of its {jobs['total']} jobs ran in "
                     "an earlier process (a resumed run), whose code is not recorded")
    print("\n".join(lines))
    block = "".join(f"  {line}\n" for line in summary(prov)).replace("`", "")  # Markdown's
    print(f"recorded in {path}:\n{block}", end="")
    return rc
