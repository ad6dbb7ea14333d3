"""Tables built ahead, beside the caller's other work: in the table process (companion/geometry/proc.py)
once it runs, else on the geometry's table thread."""

from __future__ import annotations

import atexit
import logging
import os
import threading
from concurrent.futures import Future

from ..config import ObstacleConfig
from ..frame import Intrinsics, Mount
from ..workers import helper
from .cache import CACHE, CACHE_SIZE, LOCK, drop_shared, keep, table_key, workspace
from .sectors import SectorLayout
from .tables import BLOCK_ROWS, PARTS, Scratch, TableBuilder, Tables, bins_per_element, build_tables, row_halves

log = logging.getLogger("companion.geometry")

_AHEAD_LOCK = threading.Lock()     # one build ahead at a time: they share the workspace's ``ahead`` scratch


def prepare_tables(intrinsics: Intrinsics, mount: Mount, roll_rad: float, pitch_rad: float,
                   layout: SectorLayout, cfg: ObstacleConfig) -> bool:
    """Build and cache the per-pixel tables a later :func:`obstacle_distances_cm` call with the same
    camera, attitude, layout and band will use; True if built, False if they were cached already.

    In flight the attitude is new on most frames, and the build is half the geometry's cost: done
    ahead, beside other work, it leaves the call only the per-frame histogram. The tables are the same
    bit for bit as those the call builds itself (the same rows in the same blocks), so calling this or
    not never changes a result. Safe to call from any thread.
    """
    key = table_key(intrinsics, mount, roll_rad, pitch_rad, layout, cfg)
    shape = (intrinsics.height, intrinsics.width)
    nbins = bins_per_element(cfg)
    with _AHEAD_LOCK:
        with LOCK:
            if key in CACHE:
                return False
            w = workspace(shape)
            t = w.new_tables(nbins)
            if w.ahead is None:
                w.ahead = Scratch((min(BLOCK_ROWS, shape[0]), shape[1]))
        build_tables(TableBuilder(intrinsics, mount, roll_rad, pitch_rad, layout, cfg, nbins), w.ahead, t,
                     row_halves(*shape))
    with LOCK:
        if key in CACHE:                    # the call came first and built its own
            w.spare.append(t)
            return False
        keep(w, key, t)
    return True


# The table process (companion/geometry/proc.py): one per process, started with the pipeline
# (start_table_process) or by the first build ahead.
_PROC_LOCK = threading.Lock()
_PROC = None                # TableProcess, or None
_PROC_WANTED = True         # use_table_process(False): build ahead on the thread instead
_PROC_SLOTS = CACHE_SIZE + 2   # shared slots (12 bytes a pixel each): a full cache of them, one in flight
AHEAD_WAIT_S = 0.5          # a build ahead not back by then is given up on (the call builds its own)


def use_table_process(enabled: bool) -> None:
    """Build tables ahead in a process of their own (the default) or on a thread of this one."""
    global _PROC, _PROC_WANTED
    with _PROC_LOCK:
        _PROC_WANTED = enabled
        proc, _PROC = _PROC, None
    if proc is not None:
        proc.close()


def start_table_process(shape: tuple[int, int]) -> None:
    """Start the table process for images of ``shape`` (height, width) now, so that it is ready by the
    first frame (its start-up, 0.3 s of a core, then does not land on the first frames). Does nothing
    on one core, when turned off, or when one runs already."""
    if PARTS >= 2:
        _table_process(shape)


def _table_process(shape: tuple[int, int]):
    """The running table process for images of ``shape``, starting it if need be; None: build on the
    thread (turned off, one core, another image size, not ready yet, or it could not start or died)."""
    global _PROC, _PROC_WANTED
    with _PROC_LOCK:
        if not _PROC_WANTED:
            return None
        if _PROC is None:
            from .proc import TableProcess
            try:
                _PROC = TableProcess(shape, _PROC_SLOTS)
            except OSError as e:
                log.warning("geometry table process could not start (%s): tables are built on a thread", e)
                _PROC_WANTED = False
                return None
        proc = _PROC
    return proc if proc.shape == shape and proc.ready.is_set() and not proc.dead else None


def ahead_state() -> dict:
    """Where tables are built ahead now: {"where": "process" | "thread" | "none", "pid"} (the worker's
    pid when it is a process)."""
    if PARTS < 2:
        return {"where": "none", "pid": None}
    with _PROC_LOCK:
        proc = _PROC
    if proc is None or proc.dead or not proc.ready.is_set():
        return {"where": "thread", "pid": None}
    return {"where": "process", "pid": proc.pid}


def _close_process() -> None:
    with _PROC_LOCK:
        proc = _PROC
    if proc is not None:
        proc.close()


def _forget_process_in_child() -> None:
    """A forked child shares the parent's worker pipes and slots: it must not use them (it starts its
    own worker), nor keep tables in slots the parent's worker will overwrite. Only this thread runs in
    the child, so the cache is edited without its lock."""
    global _PROC, _PROC_LOCK
    _PROC, _PROC_LOCK = None, threading.Lock()
    drop_shared()


atexit.register(_close_process)
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_process_in_child)


def _install(proc, key: tuple, shape: tuple[int, int], nbins: int, done: Future, outer: Future) -> None:
    """The table process's reply: cache the slot's tables (or give the slot back), then tell the waiter."""
    installed = False
    try:
        ok, slot, err = done.result()
        with LOCK:
            if ok and key not in CACHE:
                base, k100, r_band = proc.tables[slot]
                keep(workspace(shape), key, Tables(base, k100, r_band, nbins, slot=(proc, slot)))
                installed = True
            elif slot is not None:
                proc.release(slot)
        if not ok:
            log.debug("geometry table process: %s", err)
    except Exception:  # noqa: BLE001 - never leave the waiter hanging; the call builds its own tables
        log.exception("geometry table process reply")
    finally:
        outer.set_result(installed)


def _prepare_quietly(*args) -> bool:
    try:
        return prepare_tables(*args)
    except Exception:  # noqa: BLE001 - only ahead of time: obstacle_distances_cm reports bad inputs itself
        return False


def prepare_tables_async(intrinsics: Intrinsics, mount: Mount, roll_rad: float, pitch_rad: float,
                         layout: SectorLayout, cfg: ObstacleConfig) -> "Future[bool] | None":
    """:func:`prepare_tables` beside the caller's other work (the pipeline's enhancer and fusion): in the
    table process (companion/geometry/proc.py) once it runs, else on the geometry's table thread. Wait
    on the future before the call; True once the tables are cached. None on one core, where there is
    nothing to run it beside. Never raises: a failed build is simply not cached."""
    if PARTS < 2:
        return None
    shape = (intrinsics.height, intrinsics.width)
    proc = _table_process(shape)
    if proc is not None:
        key = table_key(intrinsics, mount, roll_rad, pitch_rad, layout, cfg)
        with LOCK:
            cached = key in CACHE
        if cached:
            outer: Future = Future()
            outer.set_result(False)
            return outer
        done = proc.submit((intrinsics, mount, float(roll_rad), float(pitch_rad), layout, cfg, row_halves(*shape)))
        if done is not None:
            outer = Future()
            done.add_done_callback(lambda d: _install(proc, key, shape, bins_per_element(cfg), d, outer))
            return outer
    return helper("geometry-tables").submit(_prepare_quietly, intrinsics, mount, roll_rad, pitch_rad, layout, cfg)
