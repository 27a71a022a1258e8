"""Process allocator settings for nodes that handle multi-megabyte messages every batch.

A 5-frame 518 x 392 ``BackboneOutput`` is 8 MB; decoding and assessing it allocates and frees
arrays of 1-4 MB each batch. glibc's ``malloc`` serves such blocks with fresh ``mmap`` pages (or
returns a freed heap top to the kernel), so every batch can pay page faults on first touch
(compare ``benchmarks/bench_predictor.py`` with ``--param retain_freed_memory:=false``; with the
predictor's rosbags decoder the difference in the median is within the run-to-run noise).
:func:`retain_freed_memory` is the standard real-time configuration of ROS 2 (cf. the
``pendulum_control`` demo's ``mallopt`` calls): serve blocks below ``mmap_threshold`` from the
heap and keep freed memory for reuse instead of trimming it, so steady-state batches touch only
pages the process already has. The cost is that the resident size stays at its peak (a burst
that filled the work queue is not given back to the kernel).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

__all__ = ["retain_freed_memory", "M_TRIM_THRESHOLD", "M_MMAP_THRESHOLD"]

M_TRIM_THRESHOLD: int = -1
"""glibc ``mallopt`` parameter: freed heap top kept below this many bytes (``<malloc.h>``)."""
M_MMAP_THRESHOLD: int = -3
"""glibc ``mallopt`` parameter: blocks at least this large are ``mmap``-ed (``<malloc.h>``)."""
MAX_MMAP_THRESHOLD: int = 32 << 20
"""The largest ``M_MMAP_THRESHOLD`` glibc accepts on 64-bit (``HEAP_MAX_SIZE / 2``)."""


def retain_freed_memory(mmap_threshold: int = MAX_MMAP_THRESHOLD, trim_threshold: int = 1 << 30) -> str:
    """Configure glibc ``malloc`` for this process (see the module docstring); returns what was done.

    Args:
        mmap_threshold: bytes; blocks smaller than this come from the heap (<= 32 MiB).
        trim_threshold: bytes of free heap top kept before any is returned to the kernel.

    Returns:
        ``"glibc: mmap_threshold=..., trim_threshold=..."`` when applied, or ``"unchanged (...)"``
        with the reason (not glibc, or ``mallopt`` refused a value) -- never raises.
    """
    if not 0 < mmap_threshold <= MAX_MMAP_THRESHOLD:
        raise ValueError(f"mmap_threshold: expected 1..{MAX_MMAP_THRESHOLD} bytes, got {mmap_threshold}")
    if trim_threshold <= 0:
        raise ValueError(f"trim_threshold: expected a positive number of bytes, got {trim_threshold}")
    libc_name, _ = platform.libc_ver()
    if libc_name != "glibc":
        return f"unchanged (C library {libc_name or 'unknown'}, not glibc)"
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        mallopt = libc.mallopt
    except (OSError, AttributeError) as exc:
        return f"unchanged (no mallopt: {exc})"
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # mmap threshold first: setting either value turns off glibc's dynamic threshold adjustment
    if mallopt(M_MMAP_THRESHOLD, int(mmap_threshold)) != 1:
        return f"unchanged (mallopt refused M_MMAP_THRESHOLD={mmap_threshold})"
    trim = int(min(trim_threshold, 2**31 - 1))  # mallopt takes a C int
    if mallopt(M_TRIM_THRESHOLD, trim) != 1:
        return f"partly (mallopt refused M_TRIM_THRESHOLD={trim})"
    return f"glibc: mmap_threshold={mmap_threshold}, trim_threshold={trim}"
