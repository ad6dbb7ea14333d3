"""Process settings for a steady frame loop.

Every frame allocates a few dozen full-image temporaries (numpy, OpenCV). glibc serves blocks this
large with fresh pages from the OS and hands them back when they are freed, so each frame pays a
page fault per 4 KiB it touches: on the 2-core AMD host that was 1,700 faults and ~4 ms of a 40 ms
stereo match, and a similar share of fusion and geometry. ``keep_freed_memory`` tells glibc to serve
them from the heap and keep freed memory there (the usual set-up of real-time Linux processes):
resident size then sits at the working set's peak from the first frames on instead of breathing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger("companion.realtime")

MMAP_THRESHOLD_BYTES = 32 << 20      # glibc's largest allowed on 64-bit: blocks below it come from the heap
TRIM_THRESHOLD_BYTES = 256 << 20     # free memory at the heap's top kept up to this
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3   # mallopt parameters, <malloc.h>

_state: str | None = None


def keep_freed_memory() -> str:
    """Apply once per process; returns what was done, in words (also logged). Not glibc: nothing."""
    global _state
    if _state is not None:
        return _state
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or None).mallopt
    except (OSError, AttributeError):
        _state = "allocator left as is (no glibc mallopt)"
    else:
        mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
        ok = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
        ok = mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1 and ok
        _state = (f"glibc keeps freed memory (mmap threshold {MMAP_THRESHOLD_BYTES >> 20} MiB, trim threshold "
                  f"{TRIM_THRESHOLD_BYTES >> 20} MiB)" if ok else "allocator left as is (mallopt refused)")
    log.info("%s", _state)
    return _state


def allocator_state() -> str:
    """What keep_freed_memory did in this process, without doing it."""
    return _state or "allocator left as is (not applied in this process)"


__all__ = ["keep_freed_memory", "allocator_state"]
