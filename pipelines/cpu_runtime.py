"""A training process's CPU runtime: how its OpenMP threads wait, how many there are, and its freed memory kept in
the heap (glibc). The waiting and the heap change no computed value; the thread count does.

Waiting: train.py sets ``OMP_WAIT_POLICY=PASSIVE`` before torch loads (an explicit value in the environment wins).
By default GNU OpenMP's threads spin for ~300,000 rounds at every barrier; when other jobs share the cores, the
spinning thread uses up the time slice of the thread it waits for, and a ``sample_cpu`` step with two threads took
6 s instead of 0.9 s (docs/training.md, "Where a training step goes"). Passive threads sleep there instead.

Threads: ``threads`` in the train config (null: torch's default, one per physical core). Another count sums the
weight gradients in another order, so the loss curve moves (7e-3 relative within 20 ``sample_cpu`` steps), as it
does between machines: left to the run's config.

Memory: by default glibc gives blocks over 32 MB their own mapping, returned to the OS when freed, and trims the
heap once 64 MB at its top are free; a training step, whose activations and gradients are freed at its end, then
pages its working set in afresh every step (a ``sample_cpu`` step took 20,000-30,000 page faults, about a seventh
of its time). With no separate mappings and no trimming below 1 GiB the steps after the first fault no page in.
Elsewhere than glibc this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

import torch

from core.errors import InputError

M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4  # glibc's mallopt parameters (malloc.h)
TRIM_THRESHOLD_BYTES = 1 << 30


def use_threads(threads: int | None) -> int:
    """Sets torch's intra-op threads (None: leaves torch's default); returns the number in use."""
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise InputError(f"threads must be a positive integer or null (torch's default), got {threads!r}")
        torch.set_num_threads(threads)
    return torch.get_num_threads()


def keep_freed_memory() -> bool:
    """Sets glibc's malloc so: no mmap'd blocks, no trimming below ``TRIM_THRESHOLD_BYTES``; forked DataLoader
    workers inherit it. Returns whether it applied (False where the C library is not glibc)."""
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c")).mallopt
    except (OSError, AttributeError, TypeError):  # no C library found, or one without mallopt (musl, macOS)
        return False
    return bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
