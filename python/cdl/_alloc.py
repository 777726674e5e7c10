"""Allocator settings for training processes.

One CDL update allocates and frees tensors of up to ~30 MiB many times (the feature blocks of
every prediction step and of the CMI evaluation). glibc's malloc serves blocks that large with a
fresh ``mmap`` and returns them with ``munmap`` on free, so every use of such a tensor first
page-faults and zero-fills thousands of pages. :func:`keep_freed_memory` raises the mmap
threshold to 32 MiB (the largest value glibc's own adaptive threshold reaches on 64-bit) and
stops the heap from being trimmed, so freed blocks are reused: 13 - 15% more updates per second
at the ``--fast`` sizes on this project's machine (BENCHMARKS.md). Results are unchanged: only
where memory comes from changes.
"""

from __future__ import annotations

import ctypes
import platform
import sys

__all__ = ["keep_freed_memory", "keep_freed_memory_called"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD_MAX = 32 * 1024 * 1024
_TRIM_THRESHOLD = 2**31 - 1

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Apply the settings above once per process; ``True`` where they took effect.

    A no-op (``False``) outside Linux with glibc. The process's resident memory then stays at
    its peak instead of shrinking between updates, which a training process reaches anyway.
    """
    global _applied
    if _applied is None:
        _applied = False
        if sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc":
            try:
                libc = ctypes.CDLL(None)
                mallopt = libc.mallopt
            except (OSError, AttributeError):
                return False
            mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
            mallopt.restype = ctypes.c_int
            ok = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX) == 1
            ok &= mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1
            _applied = bool(ok)
    return _applied


def keep_freed_memory_called() -> bool:
    """Whether :func:`keep_freed_memory` has run in this process (benchmarks use it to time the
    default allocator first)."""
    return _applied is not None
