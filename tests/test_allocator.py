"""The malloc thresholds keep a training step's freed memory for the next step, in fresh
processes, with glibc's defaults beside them (its own counters, ``mallinfo2``, and page faults)."""

import json
import os
import subprocess
import sys

import pytest

from scenecl.benchmark.executors.worker import WORKER_ENV
from scenecl.benchmark.runtime import allocator

MiB = 2**20

# a 30 MiB block (with glibc's defaults a mapping of its own, unmapped when freed), then steps of
# two 26 MiB and five 5 MiB blocks, like a step's logits, their gradient and activations
STEPS = """
import ctypes, json, resource, sys
import torch
from scenecl.benchmark.runtime import allocator

class Mallinfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

try:
    mallinfo2 = ctypes.CDLL("libc.so.6").mallinfo2
except (OSError, AttributeError):
    print(json.dumps({"glibc": False}))
    sys.exit()
mallinfo2.restype = Mallinfo2
kept = allocator.keep_freed_memory() if sys.argv[1] == "keep" else None
MiB = 2**20
mapped = mallinfo2().hblkhd
block = torch.ones(30 * MiB // 4)
mapped = mallinfo2().hblkhd - mapped  # bytes in mappings of their own
del block
def step():
    blocks = [torch.ones(n * MiB // 4) for n in (26, 26, 5, 5, 5, 5, 5)]  # touched
    del blocks
for _ in range(20):  # the heap settles
    step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    step()
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) // 10
print(json.dumps({"glibc": True, "kept": kept, "mapped_mib": mapped / MiB,
                  "free_in_heap_mib": mallinfo2().fordblks / MiB, "faults_per_step": faults,
                  "malloc": allocator.in_effect()}))
"""


def _steps(mode: str, **env) -> dict:
    if not sys.platform.startswith("linux"):
        pytest.skip("glibc's malloc")
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", STEPS, mode], env={**clean, **env},
                         capture_output=True, text=True, timeout=120, check=True)
    result = json.loads(out.stdout.splitlines()[-1])
    if not result["glibc"]:
        pytest.skip("not glibc 2.33 or later")
    return result


def test_freed_memory_stays_on_the_heap_for_the_next_step():
    default, kept = _steps("default"), _steps("keep")
    assert kept["kept"] is True
    assert default["mapped_mib"] >= 30  # glibc's own threshold: a mapping, given back when freed
    assert kept["mapped_mib"] == 0  # on the heap
    assert kept["free_in_heap_mib"] >= 67  # a step's blocks, freed and kept: no trim
    # 67 MiB of blocks are 17,000 pages; kept, a step reuses them (glibc's defaults fault
    # them in again, or not, depending on where the heap's top lies)
    assert kept["faults_per_step"] < 1700, kept
    assert default["malloc"] == {"glibc": "its own dynamic thresholds"}
    assert kept["malloc"] == {"MALLOC_MMAP_THRESHOLD_": str(allocator.MMAP_THRESHOLD),
                              "MALLOC_TRIM_THRESHOLD_": str(allocator.TRIM_THRESHOLD)}


def test_workers_get_the_same_thresholds_from_their_environment():
    malloc = {k: v for k, v in WORKER_ENV.items() if k.startswith("MALLOC_")}
    assert malloc == allocator.MALLOC_ENV != {}
    started = _steps("default", **malloc)  # what a worker's fork server starts with
    assert started["mapped_mib"] == 0 and started["free_in_heap_mib"] >= 67, started


def test_the_users_own_setting_wins():
    mine = _steps("keep", MALLOC_TRIM_THRESHOLD_="131072")
    assert mine["kept"] is False
    assert mine["malloc"] == {"MALLOC_TRIM_THRESHOLD_": "131072"}
    out = subprocess.run(
        [sys.executable, "-c", "from scenecl.benchmark.runtime import allocator; "
         "print(allocator.MALLOC_ENV)"],
        env={**os.environ, "MALLOC_TRIM_THRESHOLD_": "131072"},
        capture_output=True, text=True, timeout=60, check=True)  # fmt: skip
    assert out.stdout.strip() == "{}"  # workers inherit the user's variable instead
