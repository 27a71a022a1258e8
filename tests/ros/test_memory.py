"""Tests of geocond_ros.memory: the glibc allocator settings really keep freed memory resident."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from geocond_ros.memory import MAX_MMAP_THRESHOLD, retain_freed_memory

_PROBE = """
import sys
import numpy as np
if sys.argv[1] == "retain":
    from geocond_ros.memory import retain_freed_memory
    print(retain_freed_memory(), file=sys.stderr)
page = __import__("os").sysconf("SC_PAGE_SIZE")
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * page
blocks = [np.ones(1 << 20) for _ in range(32)]   # 32 blocks of 8 MiB, each touched
peak = rss()
del blocks
print((peak - rss()) / 2**20)                     # MiB given back to the kernel on free
"""


def _returned_mib(mode: str) -> tuple[float, str]:
    """(MiB returned to the kernel after freeing, what retain_freed_memory reported), in a fresh process."""
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True)
    return float(out.stdout.strip()), out.stderr.strip()


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_freed_blocks_stay_resident_only_when_retained():
    returned, _ = _returned_mib("default")
    assert returned > 200  # default glibc: 8 MiB blocks are mmap-ed and unmapped on free
    returned, report = _returned_mib("retain")
    assert report == f"glibc: mmap_threshold={MAX_MMAP_THRESHOLD}, trim_threshold={1 << 30}"
    assert returned < 16  # retained: the heap keeps them for the next batch


def test_checks_arguments():  # (in this process: refused before anything is changed)
    with pytest.raises(ValueError, match="mmap_threshold"):
        retain_freed_memory(mmap_threshold=MAX_MMAP_THRESHOLD + 1)
    with pytest.raises(ValueError, match="trim_threshold"):
        retain_freed_memory(trim_threshold=0)
