"""The tables and scratch arrays kept between frames: a few attitudes' tables, a few image sizes'
workspaces, all guarded by one lock."""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from ..config import ObstacleConfig
from ..frame import Intrinsics, Mount
from .sectors import SectorLayout
from .tables import BLOCK_ROWS, PARTS, Scratch, Tables


class Workspace:
    """Scratch arrays for one image size, reused every frame.

    The image is processed in blocks of rows, and its two halves by two threads (``PARTS``), each
    with its own block temporaries; nothing is allocated per frame (a fresh 1 MB array costs a page
    fault per 4 KiB). Guarded by ``LOCK``.
    """

    def __init__(self, shape: tuple[int, int]):
        self.shape = shape
        blk = (min(BLOCK_ROWS, shape[0]), shape[1])
        self.parts = [Scratch(blk) for _ in range(PARTS)]
        self.keys = np.empty(shape, np.float32)
        self.take = np.empty(shape, np.uint8)
        self.spare: list[Tables] = []                     # evicted tables, buffers to reuse
        self.ahead: Scratch | None = None                 # prepare_tables' block temporaries

    def new_tables(self, nbins: int) -> Tables:
        if self.spare:
            t = self.spare.pop()
            return Tables(t.base, t.k100, t.r_band, nbins)
        return Tables(*(np.empty(self.shape, np.float32) for _ in range(3)), nbins)


LOCK = threading.Lock()
CACHE: "OrderedDict[tuple, Tables]" = OrderedDict()
CACHE_SIZE = 4
_WORK: "OrderedDict[tuple[int, int], Workspace]" = OrderedDict()   # a few image sizes
_WORK_SIZE = 3


def clear_cache() -> None:
    """Forget the cached per-pixel tables and scratch arrays (tests; a new calibration)."""
    with LOCK:
        for t in CACHE.values():
            _release(t)
        CACHE.clear()
        _WORK.clear()


def _release(t: Tables) -> None:
    """A dropped table's shared slot goes back to its process (caller holds LOCK)."""
    if t.slot is not None:
        t.slot[0].release(t.slot[1])


def table_key(intrinsics: Intrinsics, mount: Mount, roll_rad: float, pitch_rad: float, layout: SectorLayout,
              cfg: ObstacleConfig) -> tuple:
    """What the tables depend on: the cache's key."""
    return (intrinsics, mount, float(roll_rad), float(pitch_rad), layout, cfg.band_low_m, cfg.band_high_m,
            cfg.min_distance_cm, cfg.max_distance_cm)


def workspace(shape: tuple[int, int]) -> Workspace:
    """The scratch arrays for this image size (caller holds LOCK)."""
    w = _WORK.get(shape)
    if w is None:
        w = _WORK[shape] = Workspace(shape)
        if len(_WORK) > _WORK_SIZE:          # e.g. evaluation over data sets of many sizes
            _WORK.popitem(last=False)
    else:
        _WORK.move_to_end(shape)
    return w


def keep(w: Workspace, key: tuple, t: Tables) -> None:
    """Cache new tables, the oldest making way (caller holds LOCK)."""
    CACHE[key] = t
    if len(CACHE) > CACHE_SIZE:
        _, old = CACHE.popitem(last=False)
        if old.slot is not None:
            _release(old)
        elif old.k100.shape == w.shape:
            w.spare.append(old)


def drop_shared() -> None:
    """Forget the tables that live in a table process's shared slots (a forked child: the parent's
    worker will overwrite them). Only the forking thread runs in the child, so without the lock."""
    for key in [k for k, t in CACHE.items() if t.slot is not None]:
        del CACHE[key]
