"""The training process's CPU runtime: OpenMP threads that sleep at barriers (set before torch loads), threads as
configured, and freed memory kept in the heap (no page faults when a freed block is allocated again)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from core.errors import InputError
from pipelines.cpu_runtime import use_threads

ROOT = Path(__file__).resolve().parents[2]

# Faults of paging in a 64 MB block the second time it is allocated (after a free), printed by a fresh process.
REFAULTS = """
import ctypes, resource, sys
from pipelines.cpu_runtime import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory()
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_size_t], [ctypes.c_void_p]
size = 64 << 20
block = libc.malloc(size); ctypes.memset(block, 1, size); libc.free(block)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
block = libc.malloc(size); ctypes.memset(block, 1, size); libc.free(block)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


# What OMP_WAIT_POLICY holds when torch is first imported (its OpenMP runtime reads it once, as it loads).
AT_TORCH_IMPORT = """
import importlib, os, sys
class Spy:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" and "torch" not in sys.modules:
            print(os.environ.get("OMP_WAIT_POLICY"))
sys.meta_path.insert(0, Spy())
importlib.import_module(sys.argv[1])
"""


@pytest.mark.parametrize("entry", ["train", "pipelines.tools.profile_step"])
@pytest.mark.parametrize(("environment", "expected"), [(None, "PASSIVE"), ("ACTIVE", "ACTIVE")])
def test_openmp_threads_sleep_at_barriers_from_the_first_torch_import(entry, environment, expected):
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if environment is not None:
        env["OMP_WAIT_POLICY"] = environment
    proc = subprocess.run([sys.executable, "-c", AT_TORCH_IMPORT, entry], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300, check=True)
    assert proc.stdout.splitlines()[0] == expected


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_freed_memory_is_reused_without_page_faults():
    def refaults(mode: str) -> int:
        proc = subprocess.run([sys.executable, "-c", REFAULTS, mode], cwd=ROOT, capture_output=True, text=True,
                              timeout=120, check=True)
        return int(proc.stdout)

    assert refaults("default") > 10_000  # 16,384 pages: glibc mapped the block afresh
    assert refaults("keep") < 100


def test_threads_are_set_only_when_configured():
    threads = torch.get_num_threads()
    try:
        assert use_threads(None) == threads
        assert use_threads(1) == 1 == torch.get_num_threads()
        for bad in (0, -2, True, "2", 1.5):
            with pytest.raises(InputError, match="threads must be a positive integer or null"):
                use_threads(bad)
    finally:
        torch.set_num_threads(threads)
