"""Process-wide set-up for a run: torch's threads, glibc's allocator and the exit.

Called by the stages before they compute; nothing here changes any arithmetic except the thread
count, which is part of a run's config (and hash) because it can change float reductions.
"""

from __future__ import annotations

import atexit
import ctypes
import gc

import torch

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt parameters, from glibc's malloc.h


def retain_freed_memory() -> None:
    """Ask glibc's malloc to keep freed memory instead of handing it back to the kernel.

    A DQN update allocates and frees tensors of a few hundred kB; with glibc's default
    thresholds they come from fresh mmaps or a re-grown heap, ~150 page faults (~0.2-0.4 ms
    of CPU) per update. Only where and how memory is obtained changes, not any arithmetic.
    Does nothing on other C libraries.
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(M_MMAP_THRESHOLD, 32 << 20)  # glibc's maximum on 64-bit
        libc.mallopt(M_TRIM_THRESHOLD, 256 << 20)
    except (OSError, AttributeError):
        pass


def freeze_heap_at_exit() -> None:
    """At exit, move every object into the garbage collector's permanent generation
    (`gc.freeze`) before the interpreter's final collections, which then skip them.

    Those collections walk the whole heap (~600,000 objects after torch, TorchRL, MLflow and
    highway-env are imported, more after a run) for garbage the operating system frees with
    the process anyway: 1.5-2 s of CPU at every exit, and the same again in each of a
    sweep's workers, which the sweep waits for. What it forgoes is the finalizers of garbage
    cycles still alive at exit; lcbench ends its runs and closes its files before then.
    Registered once; atexit runs it before the handlers registered earlier (MLflow's,
    logging's), whose own objects are collected as usual.
    """
    atexit.unregister(gc.freeze)
    atexit.register(gc.freeze)


def configure_process(threads: int) -> None:
    torch.set_num_threads(threads)
    retain_freed_memory()
    freeze_heap_at_exit()
