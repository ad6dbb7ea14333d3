"""The run folder's file names and how its records are framed: what the writer and the readers share."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["TLOG_NAME", "EVENTS_NAME", "PIPELINE_NAME", "RUN_NAME", "FRAMES_DIR", "ARRAY_FIELDS",
           "packet_length", "split_packets", "jsonable", "dumps"]

TLOG_NAME = "mavlink.tlog"
EVENTS_NAME = "events.jsonl"
PIPELINE_NAME = "pipeline.jsonl"
RUN_NAME = "run.json"
FRAMES_DIR = "frames"

ARRAY_FIELDS = ("depth_m", "left_grey", "right_grey", "confidence")   # the DepthFrame arrays in frames/


# --- MAVLink framing (mavlink.tlog) --------------------------------------------------------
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


# --- JSON records (events.jsonl, pipeline.jsonl, run.json) ------------------------------------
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
