"""Writing a run folder (see the package doc), without ever holding up the frame path.

Durability: text files are flushed and fsync'ed about once a second by the
writer thread (at most once per second), and a frame chunk is closed after
about a second, so a crash or power cut loses at most about the last second.

Non-blocking: callers only put records on bounded queues. A full queue drops
the record and counts it (``stats``) instead of making the camera wait.
Two writer threads: one for text and tlog records (light), one for frames
(compression, heavy), so a slow card never delays the tlog or events.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import queue
import socket
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..config import Config, to_dict
from ..errors import LogError
from ..frame import Attitude, DepthFrame, RangeSample
from .frames import CHUNK_PERIOD_S, FrameStore
from .identity import model_identity, software_version
from .layout import (ARRAY_FIELDS, EVENTS_NAME, FRAMES_DIR, PIPELINE_NAME, RUN_NAME, TLOG_NAME, dumps, jsonable,
                     split_packets)

__all__ = ["RunRecorder", "NullRecorder", "frame_meta", "MB", "FRAME_QUEUE_SIZE", "FRAME_QUEUE_BYTES"]

FLUSH_PERIOD_S = 0.9          # fsync at most once per second; loses < ~1 s on a crash
RECORD_QUEUE_SIZE = 20000     # light records (tlog packets, events, pipeline calls)
FRAME_QUEUE_SIZE = 32         # frames waiting to be written ...
FRAME_QUEUE_BYTES = 64 * 2**20  # ... and at most this many bytes of them (2 s of 640x360 depth + greys)
MB = 1_000_000                # disk_budget_mb is in SI megabytes, like card sizes


def frame_meta(frame: DepthFrame) -> dict:
    """Everything in a DepthFrame except its arrays (those go to frames/): JSON-able."""
    return {"t_s": frame.t_s, "seq": frame.seq, "source": frame.source,
            "intrinsics": dataclasses.asdict(frame.intrinsics), "mount": dataclasses.asdict(frame.mount),
            "arrays": [name for name in ARRAY_FIELDS if getattr(frame, name) is not None]}


def _mode_from_argv(argv) -> str:
    for a in list(argv or [])[1:]:
        if not str(a).startswith("-"):
            return str(a)
    return "run"


# --- the recorder -------------------------------------------------------------------------
class RunRecorder:
    """Writes one run folder. Every public method is thread-safe and returns at once.

    Pipeline calls (for exact replay) — call each right before the matching
    Pipeline call, with the very same arguments:
        ``input_frame(frame, attitude, range_sample, now_s, autopilot)`` before ``on_frame``
        ``input_range(sample, now_s, time_boot_ms)``                   before ``on_range``
        ``input_tick(now_s)``                                          before ``on_tick``
    and ``output(kind, t_s, fields)`` for every message actually sent.
    ``input_attitude(att)`` records attitudes for inspection only.
    """

    def __init__(self, path: Path, cfg: Config, argv, mode: str, clock: Callable[[], float] = time.monotonic,
                 frame_queue: int = FRAME_QUEUE_SIZE):
        self.path = Path(path)
        self.cfg = cfg
        self.mode = mode
        self.clock = clock
        self.stats: dict[str, int] = {
            "records_dropped": 0, "frames_dropped": 0, "frames_stored": 0, "frames_stored_raw": 0,
            "frames_over_budget": 0,
            "frame_files_removed": 0, "chunks_removed": 0, "tlog_packets": 0, "tlog_bad_bytes": 0,
            "events": 0, "write_errors": 0}
        self._lock = threading.Lock()
        self._last_error: str | None = None
        self._last_camera = None
        self._frame_n = 0
        self._closed = False
        self._records: queue.Queue = queue.Queue(RECORD_QUEUE_SIZE)
        self._frames: queue.Queue = queue.Queue(frame_queue)
        self._frame_queue = frame_queue
        self._queued_bytes = 0          # bytes of frames waiting (under self._lock)
        self._store_frames = bool(getattr(cfg.log, "replay_frames", True))
        frames_dir = self.path / FRAMES_DIR
        frames_dir.mkdir(parents=True, exist_ok=True)
        self._store = FrameStore(frames_dir, int(cfg.log.disk_budget_mb * MB), cfg.log.depth_every_n,
                                  self.stats)
        try:
            self._tlog = open(self.path / TLOG_NAME, "wb")
            self._events = open(self.path / EVENTS_NAME, "w", encoding="utf-8")
            self._pipeline = open(self.path / PIPELINE_NAME, "w", encoding="utf-8")
        except OSError as exc:
            raise LogError(f"cannot create log files in '{self.path}': {exc.strerror}") from exc
        self._files = {"tlog": self._tlog, "event": self._events, "pipe": self._pipeline}
        self.started_unix_s = time.time()
        self.started_clock_s = clock()
        self._run_info = {
            "format": "companion-run/1", "mode": mode, "argv": [str(a) for a in (argv or [])],
            "started_utc": _dt.datetime.fromtimestamp(self.started_unix_s, _dt.timezone.utc).isoformat(),
            "started_unix_s": self.started_unix_s, "started_clock_s": self.started_clock_s,
            "host": socket.gethostname(), "version": software_version(), "config": to_dict(cfg),
            "model": model_identity(cfg),
            "replay_frames": self._store_frames, "disk_budget_bytes": self._store.budget,
        }
        self._write_run_json()
        self._threads = [threading.Thread(target=self._record_writer, name="recorder-records", daemon=True),
                         threading.Thread(target=self._frame_writer, name="recorder-frames", daemon=True)]
        for t in self._threads:
            t.start()
        self.event("start", self.started_clock_s, mode=mode, version=self._run_info["version"])

    @classmethod
    def create(cls, base_dir: str | Path, cfg: Config, argv, clock: Callable[[], float] = time.monotonic,
               mode: str | None = None, frame_queue: int = FRAME_QUEUE_SIZE) -> "RunRecorder":
        """Make ``base_dir/<UTC yyyymmddThhmmssZ>-<mode>/`` (a ``-2``.. suffix if taken) and start.

        ``frame_queue``: frames that may wait to be written before new ones are dropped
        (each holds a copy of the frame's arrays, about 1 MB at 640x360; at most
        ``FRAME_QUEUE_BYTES`` in all). When a quarter of either limit is waiting, frames are
        stored uncompressed until the writer has caught up.
        """
        mode = mode or _mode_from_argv(argv)
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        base = Path(base_dir)
        try:
            base.mkdir(parents=True, exist_ok=True)
            for k in range(1, 1000):
                path = base / (f"{stamp}-{mode}" + ("" if k == 1 else f"-{k}"))
                try:
                    path.mkdir()
                    break
                except FileExistsError:
                    continue
            else:
                raise LogError(f"cannot find a free run folder name in '{base}'")
        except OSError as exc:
            raise LogError(f"cannot create run folder in '{base}': {exc.strerror}") from exc
        return cls(path, cfg, argv, mode, clock, frame_queue)

    # --- what callers record ---------------------------------------------------------
    def _put(self, item: tuple) -> None:
        if self._closed:
            return
        try:
            self._records.put_nowait(item)
        except queue.Full:
            self.stats["records_dropped"] += 1

    def tap(self, direction: str, raw_bytes: bytes, wall_time_s: float) -> None:
        """One MAVLink packet sent (direction 'out') or received ('in') at UNIX time ``wall_time_s``."""
        self._put(("tlog", direction, bytes(raw_bytes), wall_time_s))

    def event(self, kind: str, t_s: float, **fields) -> None:
        """A companion record: health change, stage timings, fusion estimate, model used, ..."""
        self._put(("event", {"kind": kind, "t_s": t_s, **fields}))

    def input_frame(self, frame: DepthFrame, attitude: Attitude | None = None,
                    range_sample: RangeSample | None = None, now_s: float | None = None,
                    autopilot: str | None = None) -> None:
        """The arguments of one ``Pipeline.on_frame`` call (and the autopilot kind set before it)."""
        now_s = self.clock() if now_s is None else now_s
        with self._lock:
            n = self._frame_n
            self._frame_n += 1
            stored = False
            if self._store_frames and not self._closed:
                size = sum(np.asarray(getattr(frame, name)).nbytes for name in ARRAY_FIELDS
                           if getattr(frame, name) is not None)
                if self._queued_bytes + size <= FRAME_QUEUE_BYTES or self._queued_bytes == 0:
                    arrays = {name: np.array(getattr(frame, name), copy=True)  # sources may reuse buffers
                              for name in ARRAY_FIELDS if getattr(frame, name) is not None}
                    try:
                        self._frames.put_nowait((n, arrays, size))
                        self._queued_bytes += size
                        stored = True
                    except queue.Full:
                        pass
                if not stored:
                    self.stats["frames_dropped"] += 1
            meta = frame_meta(frame)
            # Intrinsics and mount are written when they change (first frame included), not per frame.
            cam = (frame.intrinsics, frame.mount)
            if cam == self._last_camera:
                del meta["intrinsics"], meta["mount"]
            self._last_camera = cam
            rec = {"k": "frame", "n": n, "now_s": now_s, "stored": stored, **meta,
                   "attitude": attitude, "range": range_sample, "autopilot": autopilot}
            self._put(("pipe", rec))

    def input_range(self, sample: RangeSample, now_s: float | None = None,
                    time_boot_ms: int | None = None) -> None:
        """The arguments of one ``Pipeline.on_range`` call."""
        now_s = self.clock() if now_s is None else now_s
        with self._lock:
            self._put(("pipe", {"k": "range", "now_s": now_s, "time_boot_ms": time_boot_ms, "sample": sample}))

    def input_tick(self, now_s: float) -> None:
        """One ``Pipeline.on_tick`` call (the staleness watchdog)."""
        with self._lock:
            self._put(("pipe", {"k": "tick", "now_s": now_s}))

    def input_landed(self, landed_state: int, now_s: float) -> None:
        """One ``Pipeline.on_landed_state`` call (the autopilot's EXTENDED_SYS_STATE)."""
        with self._lock:
            self._put(("pipe", {"k": "landed", "now_s": now_s, "landed_state": int(landed_state)}))

    def input_attitude(self, att: Attitude) -> None:
        """An attitude the link supplied (for inspection; replay uses the one given with the frame)."""
        with self._lock:
            self._put(("pipe", {"k": "attitude", "att": att}))

    def output(self, kind: str, t_s: float, fields: dict) -> None:
        """One message the pipeline produced and the daemon sent: its pymavlink kwargs."""
        with self._lock:
            self._put(("pipe", {"k": "out", "msg": kind, "t_s": t_s, "fields": dict(fields)}))

    # --- writer threads -------------------------------------------------------------
    def _record_writer(self) -> None:
        last_flush = time.monotonic()
        dirty = False
        while True:
            try:
                item = self._records.get(timeout=0.1)
            except queue.Empty:
                item = None
            if item is not None:
                try:
                    self._write_record(item)
                    dirty = True
                except Exception as exc:  # noqa: BLE001 - e.g. a full card; never kill the writer
                    self.stats["write_errors"] += 1
                    self._last_error = f"{type(exc).__name__}: {exc}"
            now = time.monotonic()
            if dirty and now - last_flush >= FLUSH_PERIOD_S:
                self._flush_files()
                last_flush, dirty = now, False
            if item is None and self._closed and self._records.empty():
                break
        self._flush_files()

    def _write_record(self, item: tuple) -> None:
        what = item[0]
        if what == "tlog":
            _, _direction, raw, wall_s = item
            packets, bad = split_packets(raw)
            self.stats["tlog_bad_bytes"] += bad
            usec = int(round(wall_s * 1e6)).to_bytes(8, "big")
            for p in packets:
                self._tlog.write(usec + p)
            self.stats["tlog_packets"] += len(packets)
        elif what == "event":
            self._events.write(dumps(item[1]) + "\n")
            self.stats["events"] += 1
        else:
            self._pipeline.write(dumps(item[1]) + "\n")

    def _flush_files(self) -> None:
        for f in self._files.values():
            try:
                f.flush()
                os.fsync(f.fileno())
            except (OSError, ValueError):
                self.stats["write_errors"] += 1

    def _frame_writer(self) -> None:
        while True:
            try:
                n, arrays, size = self._frames.get(timeout=0.2)
            except queue.Empty:
                if self._store.zf is not None and time.monotonic() - self._store.zf_opened_s >= CHUNK_PERIOD_S:
                    self._safe(self._store.close_chunk)
                if self._closed and self._frames.empty():
                    break
                continue
            # Behind (a quarter of the queue waiting): store raw rather than drop frames later.
            behind = (self._frames.qsize() >= max(self._frame_queue // 4, 1)
                      or self._queued_bytes > FRAME_QUEUE_BYTES // 4)
            self._safe(lambda: self._store.add(n, arrays, time.monotonic(), compress=not behind))
            with self._lock:
                self._queued_bytes -= size
        self._safe(self._store.close_chunk)

    def _safe(self, fn) -> None:
        try:
            fn()
        except Exception as exc:  # noqa: BLE001 - a full card or a bug must not kill the writer thread
            self.stats["write_errors"] += 1
            self._last_error = f"{type(exc).__name__}: {exc}"

    # --- life cycle -----------------------------------------------------------------
    def _write_run_json(self) -> None:
        tmp = self.path / (RUN_NAME + ".tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(json.dumps(jsonable(self._run_info), indent=1) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path / RUN_NAME)

    def close(self) -> None:
        """Drain the queues, close every file and write the final counters into run.json."""
        if self._closed:
            return
        self.event("stop", self.clock(), stats=dict(self.stats))
        self._closed = True
        for t in self._threads:
            t.join()
        for f in self._files.values():
            f.close()
        self._run_info["stopped_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat()
        self._run_info["stats"] = dict(self.stats)
        self._run_info["last_write_error"] = self._last_error
        self._run_info["frames_bytes"] = self._store.total_bytes()
        self._write_run_json()

    def __enter__(self) -> "RunRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class NullRecorder:
    """The recorder to pass when logging is off: same methods, records nothing."""

    path = None

    def tap(self, direction, raw_bytes, wall_time_s): pass
    def event(self, kind, t_s, **fields): pass
    def input_frame(self, frame, attitude=None, range_sample=None, now_s=None, autopilot=None): pass
    def input_range(self, sample, now_s=None, time_boot_ms=None): pass
    def input_tick(self, now_s): pass
    def input_landed(self, landed_state, now_s): pass
    def input_attitude(self, att): pass
    def output(self, kind, t_s, fields): pass
    def close(self): pass
