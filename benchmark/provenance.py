"""Where a result comes from: the git commit of the code that runs, and whether its tree was
dirty."""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parents[1]  # the scenecl package (= repository) root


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
