"""Atomic file writes: a temp file beside the target, then ``os.replace``.

A killed process never leaves a torn file, and a failed write leaves no temp file behind. Temp
names start with ``.`` and contain ``.tmp`` so that :func:`sweep_temp_files` can remove the ones a
killed process left.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import IO


def temp_path(path: str | Path) -> Path:
    """A temp name beside ``path`` that keeps its suffix (numpy appends ``.npz`` otherwise)."""
    path = Path(path)
    return path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path to write; on success it replaces ``path``, on failure it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", **kwargs) -> Iterator[IO]:
    """``open`` for writing, atomically (``mode`` "w" or "wb")."""
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as f:
        yield f


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_open(path) as f:
        f.write(text)


def write_json_atomic(path: str | Path, obj) -> None:
    write_text_atomic(path, json.dumps(obj, indent=1))


def save_npz_atomic(path: str | Path, compressed: bool = True, **arrays) -> None:
    import numpy as np

    with atomic_path(path) as tmp:
        (np.savez_compressed if compressed else np.savez)(tmp, **arrays)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def sweep_temp_files(folder: str | Path) -> int:
    """Remove the temp files (see :func:`temp_path`) that killed processes left under ``folder``;
    those of running processes stay. Returns how many were removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    n = 0
    for p in folder.rglob(".*.tmp*"):
        pid = p.name.split(".tmp")[0].rsplit(".", 1)[-1]
        if p.is_file() and pid.isdigit() and not _alive(int(pid)):
            with contextlib.suppress(OSError):
                p.unlink()
                n += 1
    return n
