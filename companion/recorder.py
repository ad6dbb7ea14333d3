"""Record every run to a run folder, without ever holding up the frame path.

A run folder ``<log.dir>/<UTC time>-<mode>/`` holds (see docs/logs.md)::

    run.json        configuration, argv, software version, clocks; rewritten with counters at close
    mavlink.tlog    every MAVLink packet sent and received, in the standard telemetry-log format
                    (per record: uint64 big-endian UNIX time in microseconds, then the raw packet)
    events.jsonl    the companion's own records: {"kind", "t_s", ...} one JSON object per line
    pipeline.jsonl  every call into the pipeline and every message it produced, in call order:
                    what ``companion replay`` needs to re-run the run exactly
    frames/         depth frames given to the pipeline, in zip chunks ``chunk-NNNNNN.npz`` of about
                    one second, rotated within ``log.disk_budget_mb`` (oldest chunk removed first);
                    optional 16-bit PNG previews in millimetres ``preview-NNNNNNNN.png``

Durability: text files are flushed and fsync'ed about once a second by the
writer thread (at most once per second), and a frame chunk is closed after
about a second, so a crash or power cut loses at most about the last second.

Non-blocking: callers only put records on bounded queues. A full queue drops
the record and counts it (``stats``) instead of making the camera wait.
Two writer threads: one for text and tlog records (light), one for frames
(compression, heavy), so a slow card never delays the tlog or events.

Frames are stored exactly: each array is kept in its own dtype; float32
arrays are byte-shuffled (four byte planes, uint8 ``4 x H x W``) before
deflate, which halves compression time and improves the ratio on depth.
:func:`load_frame_arrays` undoes the shuffle; NaN and +-inf survive bit for bit.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
import queue
import socket
import sys
import threading
import time
import zipfile
from collections import deque
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .config import Config, to_dict
from .errors import LogError
from .frame import Attitude, DepthFrame, Intrinsics, Mount, RangeSample

TLOG_NAME = "mavlink.tlog"
EVENTS_NAME = "events.jsonl"
PIPELINE_NAME = "pipeline.jsonl"
RUN_NAME = "run.json"
FRAMES_DIR = "frames"

FLUSH_PERIOD_S = 0.9          # fsync at most once per second; loses < ~1 s on a crash
CHUNK_PERIOD_S = 1.0          # a frame chunk is closed (readable) after this long
RECORD_QUEUE_SIZE = 20000     # light records (tlog packets, events, pipeline calls)
FRAME_QUEUE_SIZE = 32         # frames waiting to be written ...
FRAME_QUEUE_BYTES = 64 * 2**20  # ... and at most this many bytes of them (2 s of 640x360 depth + greys)
MB = 1_000_000                # disk_budget_mb is in SI megabytes, like card sizes

ARRAY_FIELDS = ("depth_m", "left_grey", "right_grey", "confidence")
SHUFFLE_SUFFIX = ".f4shuffle"


# --- MAVLink framing ------------------------------------------------------------------
def packet_length(buf: bytes | bytearray | memoryview, i: int) -> int | None:
    """Length in bytes of the MAVLink packet starting at ``buf[i]``, or None if no magic there.

    MAVLink 2: magic 0xFD, 10-byte header, payload, 2-byte CRC, 13-byte signature
    when incompat_flags bit 0 is set. MAVLink 1: magic 0xFE, 6-byte header.
    Needs at least 3 bytes after ``i`` (returns None when fewer).
    """
    if i + 3 > len(buf):
        return None
    magic = buf[i]
    if magic == 0xFD:
        return 12 + buf[i + 1] + (13 if buf[i + 2] & 0x01 else 0)
    if magic == 0xFE:
        return 8 + buf[i + 1]
    return None


def split_packets(raw: bytes) -> tuple[list[bytes], int]:
    """Split bytes handed to :meth:`RunRecorder.tap` into whole packets; returns (packets, bad bytes)."""
    packets, i, bad = [], 0, 0
    while i < len(raw):
        n = packet_length(raw, i)
        if n is None or i + n > len(raw):
            nxt = min((j for j in (raw.find(b"\xfd", i + 1), raw.find(b"\xfe", i + 1)) if j >= 0),
                      default=len(raw))
            bad += nxt - i
            i = nxt
            continue
        packets.append(bytes(raw[i:i + n]))
        i += n
    return packets, bad


# --- JSON helpers -----------------------------------------------------------------------
def jsonable(value: Any) -> Any:
    """Plain JSON types for numpy scalars/arrays, dataclasses, tuples and bytes (floats stay exact)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (bytes, bytearray)):
        return value.hex()
    if isinstance(value, Path):
        return str(value)
    return value


def dumps(record: dict) -> str:
    # repr-exact floats; NaN/inf are written as NaN/Infinity (Python's json reads them back).
    return json.dumps(jsonable(record), separators=(",", ":"))


def _software_version() -> dict:
    from . import __version__
    out: dict[str, Any] = {"companion": __version__, "python": sys.version.split()[0]}
    try:
        import pymavlink
        out["pymavlink"] = getattr(pymavlink, "__version__", None)
    except ImportError:  # pragma: no cover - pymavlink is a dependency
        pass
    out["numpy"] = np.__version__
    out["git"] = git_commit()
    return out


def git_commit(root: Path = Path(__file__).resolve().parent.parent) -> str | None:
    """The checked-out commit of this code, read from .git directly (no subprocess; None on installs).

    ``.git`` is a folder in a plain clone and a file (``gitdir: PATH``) in a submodule or a
    ``git worktree``; a worktree keeps its HEAD in its own folder and the branches in the common one."""
    try:
        dot = root / ".git"
        git_dir = dot
        if dot.is_file():
            text = dot.read_text().strip()
            if not text.startswith("gitdir: "):
                return None
            git_dir = (root / text[8:]).resolve()               # an absolute PATH stays as it is
        common = git_dir
        if (git_dir / "commondir").is_file():
            common = (git_dir / (git_dir / "commondir").read_text().strip()).resolve()
        head = (git_dir / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        for folder in (git_dir, common):
            if (folder / ref).is_file():
                return (folder / ref).read_text().strip()
        for line in (common / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split()[0]
    except OSError:
        return None
    return None


def model_identity(cfg: Config) -> dict:
    """Which enhancer and weights this configuration runs, read from the model manifest.

    Reads ``manifest.json`` directly (no torch import at start-up); the same resolution as
    ``companion.enhance.make_enhancer``: 'default' is the manifest's "default" entry.
    """
    e = cfg.enhancer
    folder = Path(e.weights_dir) if e.weights_dir else Path(__file__).resolve().parent.parent / "models"
    out: dict[str, Any] = {"name": e.name, "resolved": e.name, "file": None, "sha256": None}
    try:
        manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        out["error"] = f"no readable manifest in '{folder}': {exc}"
        return out
    if e.name == "default":
        out["resolved"] = manifest.get("default", "none")
    entry = (manifest.get("models") or {}).get(out["resolved"])
    if isinstance(entry, dict):
        out["file"] = str(folder / entry.get("file", ""))
        out["sha256"] = entry.get("sha256")
    return out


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


# --- frame storage ----------------------------------------------------------------------
def _write_array(zf: zipfile.ZipFile, name: str, arr: np.ndarray, compress: bool = True) -> None:
    if arr.dtype == np.float32:
        # Byte planes compress far better than interleaved float bytes; exact round trip.
        arr = np.ascontiguousarray(arr).view(np.uint8).reshape(arr.shape + (4,))
        arr = np.ascontiguousarray(np.moveaxis(arr, -1, 0))
        name += SHUFFLE_SUFFIX
    info = zipfile.ZipInfo(name + ".npy", date_time=time.gmtime()[:6])
    info.compress_type = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    # Level 1: most of deflate's gain on shuffled depth at a fraction of its time
    # (Python 3.11 names the slot _compresslevel; 3.13 adds compress_level).
    setattr(info, "compress_level" if hasattr(zipfile.ZipInfo, "compress_level") else "_compresslevel", 1)
    with zf.open(info, "w", force_zip64=True) as f:
        np.lib.format.write_array(f, np.ascontiguousarray(arr), allow_pickle=False)


def load_frame_arrays(chunk_path: str | Path) -> dict[int, dict[str, np.ndarray]]:
    """Arrays of every frame in one chunk: ``{n: {"depth_m": float32 HxW, ...}}``.

    Raises LogError for a chunk that cannot be read (e.g. cut by a power loss).
    """
    out: dict[int, dict[str, np.ndarray]] = {}
    try:
        with np.load(chunk_path, allow_pickle=False) as z:
            for key in z.files:
                n_text, _, name = key.partition("_")
                arr = z[key]
                if name.endswith(SHUFFLE_SUFFIX):
                    name = name[: -len(SHUFFLE_SUFFIX)]
                    arr = np.ascontiguousarray(np.moveaxis(arr, 0, -1)).view(np.float32)[..., 0]
                out.setdefault(int(n_text), {})[name] = arr
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise LogError(f"frame chunk '{chunk_path}' cannot be read: {exc}") from exc
    return out


def _preview_png(path: Path, depth_m: np.ndarray) -> None:
    import cv2
    mm = np.where(np.isfinite(depth_m), np.clip(depth_m * 1000.0, 0, 65535), 0).astype(np.uint16)
    if not cv2.imwrite(str(path), mm):
        raise OSError(f"cannot write {path}")


class _FrameStore:
    """Chunked, rotated frame storage inside a byte budget. Used by the frame writer thread only."""

    def __init__(self, folder: Path, budget_bytes: int, preview_every_n: int, stats: dict):
        self.folder = folder
        self.budget = budget_bytes
        self.preview_every_n = preview_every_n
        self.stats = stats
        self.files: deque[tuple[Path, int]] = deque()  # closed files, oldest first
        self.closed_bytes = 0
        self.zf: zipfile.ZipFile | None = None
        self.zf_path: Path | None = None
        self.zf_opened_s = 0.0
        self.chunk_index = 0
        self.last_frame_bytes = 0
        # A chunk is at most an eighth of the budget so rotation can always make room.
        self.max_chunk_bytes = max(budget_bytes // 8, 1)

    def _open_bytes(self) -> int:
        """Bytes of the open chunk, counting the zip directory its close will add."""
        if self.zf is None or self.zf.fp is None:
            return 0
        return self.zf.fp.tell() + 22 + 160 * len(self.zf.filelist)

    def close_chunk(self) -> None:
        if self.zf is None:
            return
        self.zf.close()
        size = self.zf_path.stat().st_size
        self.files.append((self.zf_path, size))
        self.closed_bytes += size
        self.zf, self.zf_path = None, None
        self._rotate(0)

    def _rotate(self, need_bytes: int) -> None:
        """Remove the oldest closed files until everything plus ``need_bytes`` fits."""
        while self.files and self.closed_bytes + self._open_bytes() + need_bytes > self.budget:
            path, size = self.files.popleft()
            try:
                path.unlink()
            except FileNotFoundError:
                pass
            self.closed_bytes -= size
            self.stats["frame_files_removed"] += 1
            if path.name.startswith("chunk-"):
                self.stats["chunks_removed"] += 1

    def add(self, n: int, arrays: dict[str, np.ndarray], now_s: float, compress: bool = True) -> None:
        """Store one frame; ``compress=False`` when behind (storing raw is several times faster)."""
        raw = sum(a.nbytes for a in arrays.values())
        # Estimate this frame's compressed size from the last one (raw size for the first),
        # with a margin for the zip directory written at close.
        estimate = int((self.last_frame_bytes if compress and self.last_frame_bytes else raw) * 1.2) + 4096
        if estimate > self.budget:
            self.stats["frames_over_budget"] += 1
            return
        if self.zf is not None and (self._open_bytes() + estimate > self.max_chunk_bytes
                                    or now_s - self.zf_opened_s >= CHUNK_PERIOD_S):
            self.close_chunk()
        self._rotate(estimate)
        if self.closed_bytes + self._open_bytes() + estimate > self.budget:
            self.close_chunk()  # the open chunk itself must go to make room
            self._rotate(estimate)
        if self.zf is None:
            self.zf_path = self.folder / f"chunk-{self.chunk_index:06d}.npz"
            self.chunk_index += 1
            self.zf = zipfile.ZipFile(self.zf_path, "w", zipfile.ZIP_DEFLATED, compresslevel=1)
            self.zf_opened_s = now_s
        before = self._open_bytes()
        for name, arr in arrays.items():
            _write_array(self.zf, f"{n}_{name}", arr, compress)
        self.zf.fp.flush()
        if compress:
            self.last_frame_bytes = self._open_bytes() - before
        else:
            self.stats["frames_stored_raw"] += 1
        self.stats["frames_stored"] += 1
        self._rotate(0)  # the frame came out larger than estimated
        if self.preview_every_n and n % self.preview_every_n == 0 and "depth_m" in arrays:
            path = self.folder / f"preview-{n:08d}.png"
            _preview_png(path, arrays["depth_m"])
            size = path.stat().st_size
            self.files.append((path, size))
            self.closed_bytes += size
            self._rotate(0)

    def total_bytes(self) -> int:
        return self.closed_bytes + self._open_bytes()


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
        self._store = _FrameStore(frames_dir, int(cfg.log.disk_budget_mb * MB), cfg.log.depth_every_n,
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
            "host": socket.gethostname(), "version": _software_version(), "config": to_dict(cfg),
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
    def input_attitude(self, att): pass
    def output(self, kind, t_s, fields): pass
    def close(self): pass


# --- reading a run folder back -------------------------------------------------------------
def read_jsonl(path: Path) -> tuple[list[dict], int]:
    """Records of a JSON-lines file and the number of unreadable lines (a torn last line after a crash)."""
    records, bad = [], 0
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                line = line.strip()
                if not line:
                    continue
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    bad += 1
                    continue
                if isinstance(rec, dict):
                    records.append(rec)
                else:
                    bad += 1
    except FileNotFoundError:
        return [], 0
    except OSError as exc:
        raise LogError(f"cannot read '{path}': {exc.strerror}") from exc
    return records, bad


def read_run_info(run_dir: Path) -> dict:
    path = Path(run_dir) / RUN_NAME
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise LogError(f"'{run_dir}' is not a run folder: no {RUN_NAME}") from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise LogError(f"'{path}' cannot be read: {exc}") from exc


def is_run_dir(path: str | Path) -> bool:
    p = Path(path)
    return p.is_dir() and (p / RUN_NAME).exists()


def rebuild_frame(rec: dict, arrays: dict[str, np.ndarray], camera: dict | None = None) -> DepthFrame:
    """The DepthFrame of a ``pipeline.jsonl`` frame record with its stored arrays.

    ``camera``: the latest ``{"intrinsics", "mount"}`` seen in earlier records, used when this
    record has none (they are written only when they change).
    """
    intr = rec.get("intrinsics") or (camera or {}).get("intrinsics")
    mount = rec.get("mount") or (camera or {}).get("mount")
    if intr is None or mount is None:
        raise LogError(f"frame record #{rec.get('n')} has no intrinsics and none came before it")
    return DepthFrame(t_s=rec["t_s"], depth_m=arrays["depth_m"], intrinsics=Intrinsics(**intr),
                      mount=Mount(**mount), source=rec.get("source", ""), seq=rec.get("seq", 0),
                      left_grey=arrays.get("left_grey"), right_grey=arrays.get("right_grey"),
                      confidence=arrays.get("confidence"))


def rebuild_range(d: dict | None) -> RangeSample | None:
    return None if d is None else RangeSample(**d)


def rebuild_attitude(d: dict | None) -> Attitude | None:
    return None if d is None else Attitude(**d)


def finite_or_none(x: float) -> float | None:
    return x if isinstance(x, (int, float)) and math.isfinite(x) else None
