"""Where a result comes from: the code's git commit (and whether the tree was dirty), the
package versions and the machine."""

from __future__ import annotations

import functools
import os
import platform
import subprocess
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parents[1]  # the scenecl package (= repository) root
VERSIONED = ("torch", "torchvision", "avalanche-lib", "open3d", "numpy", "mlflow", "pandas")


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(PACKAGE_ROOT), *args], capture_output=True,
                             text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


@functools.cache
def git_commit() -> tuple[str | None, bool]:
    """(commit of the code that runs, whether its tracked files have uncommitted changes);
    (None, False) when the package is not a git checkout (an installed wheel)."""
    if _git("rev-parse", "--show-toplevel") != str(PACKAGE_ROOT):
        return None, False
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no")
    return commit, bool(status)


def package_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("scenecl", *VERSIONED):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            continue
    return out


def machine() -> dict[str, str | int]:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": len(os.sched_getaffinity(0)), "platform": platform.platform(),
            "python": platform.python_version()}
