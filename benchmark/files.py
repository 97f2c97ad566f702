"""Atomic file writes: a temp file beside the target, then ``os.replace``.

A killed process never leaves a torn file, and a failed write leaves no temp file behind. Temp
names start with ``.`` and contain ``.tmp`` and the writer's host and PID, so that
:func:`sweep_temp_files` can remove the ones a killed process left and two machines writing to
a shared folder never share one. :func:`file_lock` lets one process build a shared cache entry
while the others wait for it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import IO

HOST = socket.gethostname().split(".")[0]


def temp_path(path: str | Path) -> Path:
    """A temp name beside ``path`` that keeps its suffix (numpy appends ``.npz`` otherwise)."""
    path = Path(path)
    return path.with_name(f".{path.stem}.{HOST}-{os.getpid()}.tmp{path.suffix}")


@contextlib.contextmanager
def file_lock(path: str | Path) -> Iterator[None]:
    """Hold an exclusive lock on ``<path>.lock`` (an advisory ``flock``, which NFS v4 and Lustre
    honour across machines): one process builds a cache entry, the others wait, then read it."""
    lock = Path(path).with_name(Path(path).name + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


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
        host, _, pid = p.name.split(".tmp")[0].rsplit(".", 1)[-1].rpartition("-")
        if host and host != HOST:  # another machine's: it may be alive
            continue
        if p.is_file() and pid.isdigit() and not _alive(int(pid)):
            with contextlib.suppress(OSError):
                p.unlink()
                n += 1
    return n
