"""Atomic file writes: a temp file beside the target, then ``os.replace``.

A killed process never leaves a torn file, and a failed write leaves no temp file behind. Temp
names start with ``.`` and contain ``.tmp`` and the writer's host and PID, so that
:func:`sweep_temp_files` can remove the ones a killed process left and two machines writing to
a shared folder never share one. :func:`file_lock` lets one process build a shared cache entry
while the others wait for it. A write that fails because the disk is full raises
:class:`~scenecl.benchmark.errors.DiskFullError` naming the file (:func:`reported_full`).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from scenecl.benchmark.errors import DiskFullError, UserError

DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
PROBE_BYTES = 1 << 20  # a write that must fit where a disk is not full
LOCK_NOTICE_S = 30.0  # a longer wait for a lock is logged, naming its holder
LOCK_POLL_S = 0.2
log = logging.getLogger(__name__)
HOST = socket.gethostname().split(".")[0]


def temp_path(path: str | Path) -> Path:
    """A temp name beside ``path`` that keeps its suffix (numpy appends ``.npz`` otherwise)."""
    path = Path(path)
    return path.with_name(f".{path.stem}.{HOST}-{os.getpid()}.tmp{path.suffix}")


@contextlib.contextmanager
def file_lock(path: str | Path, notice_s: float = LOCK_NOTICE_S) -> Iterator[None]:
    """Hold an exclusive lock on ``<path>.lock`` (an advisory ``flock``, which NFS v4 and Lustre
    honour across machines): one process builds a cache entry, the others wait, then read it.
    A wait longer than ``notice_s`` seconds is logged once, naming the holder (it keeps
    building: a pre-training takes minutes), which the lock file holds."""
    lock = Path(path).with_name(Path(path).name + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a+") as f:
        deadline = time.monotonic() + notice_s
        while not _locked(f, fcntl.LOCK_EX | fcntl.LOCK_NB):
            if time.monotonic() > deadline:
                f.seek(0)
                log.warning("waiting for %s: %s holds it while it builds %s, which is used "
                            "once built; stop that process to stop waiting", lock,
                            f.read().strip() or "another process", path)
                fcntl.flock(f, fcntl.LOCK_EX)
                break
            time.sleep(LOCK_POLL_S)
        with contextlib.suppress(OSError):  # who holds it, if the disk has room to say so
            f.truncate(0)
            f.write(f"PID {os.getpid()} on {HOST}")
            f.flush()
        try:
            yield
        finally:
            with contextlib.suppress(OSError):
                f.truncate(0)
            fcntl.flock(f, fcntl.LOCK_UN)


def _locked(f: IO, flags: int) -> bool:
    try:
        fcntl.flock(f, flags)
    except BlockingIOError:
        return False
    return True


def disk_full(e: BaseException, folder: str | Path) -> bool:
    """Whether ``e``, raised while writing into ``folder``, means that its disk is full: its
    errno says so or, for the errors without one (``torch.save``'s RuntimeError, numpy's short
    write), ``folder`` has no room for a small write now."""
    if isinstance(e, OSError) and e.errno is not None:
        return e.errno in DISK_FULL
    probe = temp_path(Path(folder) / "space-probe")
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as err:
        return err.errno in DISK_FULL
    try:
        os.write(fd, bytes(PROBE_BYTES))
        os.fsync(fd)
    except OSError as err:
        return err.errno in DISK_FULL
    finally:
        os.close(fd)
        probe.unlink(missing_ok=True)
    return False


@contextlib.contextmanager
def reported_full(path: str | Path) -> Iterator[None]:
    """Writes of ``path`` (a file or folder): a full disk raises :class:`DiskFullError` naming
    it; other errors pass unchanged."""
    try:
        yield
    except UserError:  # already says what to do
        raise
    except Exception as e:
        folder = next((p for p in (Path(path), *Path(path).parents) if p.is_dir()), Path("."))
        if disk_full(e, folder):
            raise DiskFullError(path) from e
        raise


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path to write; on success it replaces ``path``, on failure it is removed
    (a full disk: :class:`DiskFullError`)."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        with reported_full(path):  # checked while the temp file still takes the space
            path.parent.mkdir(parents=True, exist_ok=True)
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
