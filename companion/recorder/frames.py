"""frames/: the depth frames of a run, in zip chunks of about a second, rotated within a byte budget.

Frames are stored exactly: each array is kept in its own dtype; float32
arrays are byte-shuffled (four byte planes, uint8 ``4 x H x W``) before
deflate, which halves compression time and improves the ratio on depth.
:func:`load_frame_arrays` undoes the shuffle; NaN and +-inf survive bit for bit.
"""

from __future__ import annotations

import time
import zipfile
from collections import deque
from pathlib import Path

import numpy as np

from ..errors import LogError

__all__ = ["FrameStore", "load_frame_arrays", "CHUNK_PERIOD_S"]

CHUNK_PERIOD_S = 1.0          # a frame chunk is closed (readable) after this long
SHUFFLE_SUFFIX = ".f4shuffle"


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


class FrameStore:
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
