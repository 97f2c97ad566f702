"""The malloc thresholds keep a training step's freed memory for the next step: counted as page
faults in fresh processes, with glibc's defaults beside them."""

import json
import os
import subprocess
import sys

import pytest

from scenecl.benchmark import allocator
from scenecl.benchmark.worker import WORKER_ENV

# two 26 MiB blocks and five of 5 MiB, like a step's logits, their gradient and activations:
# glibc's dynamic thresholds give them back to the OS when they are freed
STEPS = """
import json, resource, sys
import torch
from scenecl.benchmark import allocator
kept = allocator.keep_freed_memory() if sys.argv[1] == "keep" else None
def step():
    blocks = [torch.ones(n * 2**18) for n in (26, 26, 5, 5, 5, 5, 5)]  # n MiB each, touched
    del blocks
for _ in range(3):
    step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    step()
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) // 5
print(json.dumps({"kept": kept, "faults_per_step": faults, "malloc": allocator.in_effect()}))
"""

needs_glibc = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")


def _steps(mode: str, **env) -> dict:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", STEPS, mode], env={**clean, **env},
                         capture_output=True, text=True, timeout=120, check=True)
    return json.loads(out.stdout.splitlines()[-1])


@needs_glibc
def test_kept_memory_is_reused_without_page_faults():
    default = _steps("default")
    kept = _steps("keep")
    if kept["kept"] is False:
        pytest.skip("not glibc")
    assert kept["kept"] is True
    # 67 MiB of blocks are 17,000 pages: glibc's defaults fault most of them in again per step
    assert default["faults_per_step"] > 5000, default
    assert kept["faults_per_step"] < 100, kept
    assert default["malloc"] == {"glibc": "its own dynamic thresholds"}
    assert kept["malloc"] == {"MALLOC_MMAP_THRESHOLD_": str(allocator.MMAP_THRESHOLD),
                              "MALLOC_TRIM_THRESHOLD_": str(allocator.TRIM_THRESHOLD)}


@needs_glibc
def test_workers_get_the_same_thresholds_from_their_environment():
    malloc = {k: v for k, v in WORKER_ENV.items() if k.startswith("MALLOC_")}
    assert malloc == allocator.MALLOC_ENV != {}
    spawned = _steps("default", **malloc)  # what a spawned worker starts with
    assert spawned["faults_per_step"] < 100, spawned


@needs_glibc
def test_the_users_own_setting_wins():
    mine = _steps("keep", MALLOC_TRIM_THRESHOLD_="131072")
    assert mine["kept"] is False
    assert mine["malloc"] == {"MALLOC_TRIM_THRESHOLD_": "131072"}
    out = subprocess.run(
        [sys.executable, "-c", "from scenecl.benchmark import allocator; "
         "print(allocator.MALLOC_ENV)"],
        env={**os.environ, "MALLOC_TRIM_THRESHOLD_": "131072"},
        capture_output=True, text=True, timeout=60, check=True)  # fmt: skip
    assert out.stdout.strip() == "{}"  # workers inherit the user's variable instead
