"""glibc's malloc told to keep the memory a training step frees, for the next step.

A step frees its activations and gradients and allocates them again in the next one. With
glibc's defaults, freed blocks above its (dynamic) mmap threshold go back to the OS at once, and
so does a heap's top beyond its trim threshold; the next step maps them again and page-faults
every page in, zeroed. In the adaptation loop at batch 8, 128×160 that was hundreds of
mmap/munmap pairs and 6–19 thousand page faults per step (25–75 MB), a sixth to a third of the
step's time on this project's CPU runs (``scenecl bench train``). Fixed thresholds keep blocks
up to 32 MiB (glibc's largest mmap threshold) on the heap and trim its top only beyond 1 GiB, as
a caching allocator would. What is freed stays with the process for reuse; results do not
change, only time.

:func:`keep_freed_memory` sets this process's malloc (the CLI does, first);
:data:`MALLOC_ENV` is the same for worker processes, read by glibc when they (or the fork server
they fork from) start. A ``MALLOC_*_`` variable the user set wins. Without glibc (macOS, musl):
nothing happens.
"""

from __future__ import annotations

import ctypes
import os
import sys

MMAP_THRESHOLD = 32 * 2**20  # glibc refuses more (HEAP_MAX_SIZE / 2 on 64-bit)
TRIM_THRESHOLD = 2**30
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt's parameter numbers (malloc.h)
_OURS = {"MALLOC_MMAP_THRESHOLD_": str(MMAP_THRESHOLD),
         "MALLOC_TRIM_THRESHOLD_": str(TRIM_THRESHOLD)}
_USERS = {k: os.environ[k] for k in _OURS if k in os.environ}

MALLOC_ENV = {} if _USERS else _OURS
_kept = False


def keep_freed_memory() -> bool:
    """Fix this process's mmap and trim thresholds unless the user set either. Returns whether
    glibc took them (False without glibc, or with the user's own settings)."""
    global _kept
    if _USERS or not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # each call returns 1 when the value was taken
    _kept = bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
                 & mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD))
    return _kept


def in_effect() -> dict[str, str]:
    """The thresholds this process's malloc runs with, for the benchmarks' records."""
    return _USERS or (_OURS if _kept else {"glibc": "its own dynamic thresholds"})
