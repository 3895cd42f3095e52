"""Opt-in glibc malloc tuning that keeps freed tensor memory in the process instead of unmapping it.

On small CPU machines, large tensors come from fresh mmap pages whose page faults can cost more than
the arithmetic; keeping freed memory avoids them (figures in docs/benchmarks.md, "Measurements behind
the code"). Call once at program start; process-wide, not undone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3


def retain_freed_memory(
    mmap_threshold: int = 1 << 30, trim_threshold: int = 1 << 31, top_pad: int = 64 << 20
) -> bool:
    """Serve allocations below `mmap_threshold` from the heap and trim it rarely; True if glibc took it.

    The same as setting MALLOC_MMAP_THRESHOLD_, MALLOC_TRIM_THRESHOLD_ and MALLOC_TOP_PAD_ before start.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl or another libc without mallopt
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    settings = (
        (_M_MMAP_THRESHOLD, mmap_threshold),
        (_M_TRIM_THRESHOLD, trim_threshold),
        (_M_TOP_PAD, top_pad),
    )
    return all(mallopt(option, min(value, 2**31 - 1)) == 1 for option, value in settings)
