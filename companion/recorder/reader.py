"""Reading a run folder back: its JSON-lines records, run.json, and the pipeline's inputs rebuilt
(``companion replay``, ``companion inspect``). The frames' arrays: ``frames.load_frame_arrays``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import LogError
from ..frame import Attitude, DepthFrame, Intrinsics, Mount, RangeSample
from .layout import RUN_NAME

__all__ = ["read_jsonl", "read_run_info", "is_run_dir", "rebuild_frame", "rebuild_range", "rebuild_attitude",
           "finite_or_none"]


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
