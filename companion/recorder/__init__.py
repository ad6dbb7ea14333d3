"""Record every run to a run folder, without ever holding up the frame path, and read it back.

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

The modules: layout.py (file names, tlog framing, JSON records), writer.py (``RunRecorder``,
``NullRecorder``), frames.py (frames/, written and read), identity.py (what run.json says the run
was made with), reader.py (the records read back and the pipeline's inputs rebuilt, for replay).
"""

from __future__ import annotations

from .frames import load_frame_arrays
from .identity import git_commit, model_identity
from .layout import (ARRAY_FIELDS, EVENTS_NAME, FRAMES_DIR, PIPELINE_NAME, RUN_NAME, TLOG_NAME, dumps, jsonable,
                     packet_length, split_packets)
from .reader import (finite_or_none, is_run_dir, read_jsonl, read_run_info, rebuild_attitude, rebuild_frame,
                     rebuild_range)
from .writer import MB, NullRecorder, RunRecorder, frame_meta

__all__ = ["RunRecorder", "NullRecorder", "MB", "load_frame_arrays", "git_commit", "model_identity",
           "TLOG_NAME", "EVENTS_NAME", "PIPELINE_NAME", "RUN_NAME", "FRAMES_DIR", "ARRAY_FIELDS",
           "packet_length", "split_packets", "jsonable", "dumps", "frame_meta",
           "read_jsonl", "read_run_info", "is_run_dir", "rebuild_frame", "rebuild_range", "rebuild_attitude",
           "finite_or_none"]
