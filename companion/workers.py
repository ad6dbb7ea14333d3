"""One helper thread per stage that splits its per-frame work in two.

OpenCV releases the GIL, so a stage can hand part of its work to a helper thread and do the rest
itself: the geometry splits its rows ("geometry"); the stereo matcher runs SGBM's single-threaded
speckle filter beside the image statistics ("stereo"). A frame's geometry tables are built ahead in a
process of their own (companion/geometry/proc.py: numpy-heavy Python on a thread was serialised with
the fusion by the GIL); "geometry-tables" builds them only when that process is not available. Each has its own helper, so none waits behind another's work (the
uvc matcher runs in the camera thread while the geometry runs in the pipeline thread).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

_HELPERS: dict[str, ThreadPoolExecutor] = {}
_LOCK = threading.Lock()


def helper(stage: str) -> ThreadPoolExecutor:
    """The one-thread executor of ``stage`` (created on first use)."""
    with _LOCK:
        ex = _HELPERS.get(stage)
        if ex is None:
            ex = _HELPERS[stage] = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"companion-{stage}")
        return ex


def _forget_in_child() -> None:
    """A forked child inherits the executors but not their threads: work submitted there would never run."""
    global _LOCK
    _HELPERS.clear()
    _LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_in_child)

__all__ = ["helper"]
