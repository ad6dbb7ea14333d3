"""Replaying a recorded run (``companion replay RUN``): re-run the pipeline on it and compare its messages.

The run folder's ``pipeline.jsonl`` holds every call the daemon made into the
pure core (``on_frame`` with its frame, attitude, range sample, time and
autopilot kind; ``on_range``; ``on_tick``) and every message it sent. Replay
rebuilds the pipeline from the recorded configuration (``run.json``), makes the
same calls in the same order and compares the OBSTACLE_DISTANCE and
DISTANCE_SENSOR messages it produces with the reference:

- ``RUN/reference.json`` when the run has been blessed (a regression test:
  reference outputs, named ignored fields, tolerances, the model they were made with);
- otherwise the messages recorded during the run itself.

Messages of one kind are compared in order: count, then field by field; the
report names the first differing message and every field that differs.
``--bless`` writes ``reference.json`` from this replay (the only way it changes).

Limits, said plainly:
- A run whose oldest frame chunks were rotated out (``log.disk_budget_mb``) can be
  replayed only from its oldest kept frame; the comparison starts there. Filters with
  memory (fusion scale, temporal enhancers) then start cold, so early messages may differ
  from the live ones: bless such runs from a replay, not from the live messages.
- Frames the recorder had to drop (``stored: false``) leave holes; each is reported.
- Identical results need the same model and configuration; a different model is reported.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from ..config import Config, config_from_dict
from ..errors import ConfigError, LogError
from ..recorder import (FRAMES_DIR, PIPELINE_NAME, dumps, git_commit, load_frame_arrays, model_identity, read_jsonl,
                       read_run_info, rebuild_attitude, rebuild_frame, rebuild_range)

REFERENCE_NAME = "reference.json"
KINDS = ("OBSTACLE_DISTANCE", "DISTANCE_SENSOR")


def make_pipeline(cfg: Config):
    """The pipeline the daemon builds for ``cfg`` (enhancer + fusion + core), without any I/O."""
    from ..daemon import make_pipeline as daemon_make_pipeline   # one recipe, so the two never drift
    return daemon_make_pipeline(cfg)


# --- comparison ----------------------------------------------------------------------------
@dataclass
class Difference:
    kind: str
    index: int                  # message number within its kind (0-based)
    field: str                  # "distances[12]" for an array element
    expected: Any
    actual: Any


@dataclass
class KindReport:
    kind: str
    expected_count: int
    actual_count: int
    compared: int
    differing_messages: int
    first_differing: int | None
    differences: list[Difference] = field(default_factory=list)   # of the first few differing messages
    fields: dict[str, int] = field(default_factory=dict)          # field -> differing messages
    missing: list[int] = field(default_factory=list)              # expected messages with no partner
    extra: list[int] = field(default_factory=list)                # replayed messages with no partner

    @property
    def ok(self) -> bool:
        return not self.missing and not self.extra and self.differing_messages == 0


def _normalise(msg: dict) -> dict:
    """The JSON form of a message (numpy values to plain ones), as the recorder stored it."""
    return json.loads(dumps(msg))


def _within(a, b, tol: float) -> bool:
    if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, (int, float)) \
            or not isinstance(b, (int, float)):
        return a == b
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b or abs(a - b) <= tol


# Messages are matched by their own timestamp when it is unique on both sides, so a frame the
# recorder lost shows up as one missing message instead of shifting every message after it.
MATCH_KEYS = {"OBSTACLE_DISTANCE": "time_usec", "DISTANCE_SENSOR": "time_boot_ms"}


def _pairs(expected: list[dict], actual: list[dict], key: str | None):
    """(pairs of indices, expected indices unmatched, actual indices unmatched)."""
    if key is not None:
        ek = [m.get(key) for m in expected]
        ak = [m.get(key) for m in actual]
        if None not in ek and None not in ak and len(set(ek)) == len(ek) and len(set(ak)) == len(ak):
            where = {k: j for j, k in enumerate(ak)}
            pairs = [(i, where[k]) for i, k in enumerate(ek) if k in where]
            matched = {j for _i, j in pairs}
            return (pairs, [i for i, k in enumerate(ek) if k not in where],
                    [j for j in range(len(ak)) if j not in matched])
    n = min(len(expected), len(actual))
    return [(i, i) for i in range(n)], list(range(n, len(expected))), list(range(n, len(actual)))


def compare_messages(kind: str, expected: list[dict], actual: list[dict], ignore: set[str],
                     tolerance: dict[str, float], keep: int = 3) -> KindReport:
    """Compare two message lists of one kind. ``tolerance``: field -> absolute, '*' = any field.

    Messages are paired by ``MATCH_KEYS[kind]`` when that field is compared and unique on both
    sides, else in order. Message numbers in the report are positions in ``expected``.
    """
    key = MATCH_KEYS.get(kind)
    pairs, missing, extra = _pairs(expected, actual, None if key in ignore else key)
    rep = KindReport(kind, len(expected), len(actual), len(pairs), 0, None, missing=missing, extra=extra)
    default_tol = tolerance.get("*", 0.0)
    for i, j in pairs:
        e, a = expected[i], actual[j]
        diffs: list[Difference] = []
        for name in sorted(set(e) | set(a)):
            if name in ignore:
                continue
            tol = tolerance.get(name, default_tol)
            ev, av = e.get(name, "<missing>"), a.get(name, "<missing>")
            if isinstance(ev, list) and isinstance(av, list) and len(ev) == len(av):
                for k, (x, y) in enumerate(zip(ev, av)):
                    if not _within(x, y, tol):
                        diffs.append(Difference(kind, i, f"{name}[{k}]", x, y))
            elif not _within(ev, av, tol):
                diffs.append(Difference(kind, i, name, ev, av))
        if diffs:
            rep.differing_messages += 1
            if rep.first_differing is None:
                rep.first_differing = i
            for base in {d.field.split("[")[0] for d in diffs}:
                rep.fields[base] = rep.fields.get(base, 0) + 1
            if rep.differing_messages <= keep:
                rep.differences += diffs[:20]
    return rep


# --- the replay ------------------------------------------------------------------------------
@dataclass
class ReplayResult:
    run_dir: Path
    outputs: dict[str, list[dict]]            # replayed messages per kind (normalised)
    recorded: dict[str, list[dict]]           # messages the run sent (from the start frame on)
    outputs_t_s: dict[str, list[float]]       # companion time of each replayed message
    start_frame: int | None                   # oldest frame replayed (None: no frame at all)
    frames_replayed: int
    frames_skipped: int                       # before the oldest kept chunk (rotated out)
    holes: list[int]                          # frames missing after the start (dropped or unreadable)
    warnings: list[str]
    model: dict
    recorded_to: Path | None = None           # the replay's own run folder, if recorded


class _FrameIndex:
    """Frame arrays by frame number, reading one chunk at a time."""

    def __init__(self, run_dir: Path, warnings: list[str]):
        self.where: dict[int, Path] = {}
        self._chunk: Path | None = None
        self._arrays: dict = {}
        for chunk in sorted((run_dir / FRAMES_DIR).glob("chunk-*.npz")):
            try:
                for n in load_frame_arrays(chunk):
                    self.where[n] = chunk
            except LogError as exc:
                warnings.append(f"{exc} (skipped)")

    def get(self, n: int):
        chunk = self.where.get(n)
        if chunk is None:
            return None
        if chunk != self._chunk:
            self._arrays, self._chunk = load_frame_arrays(chunk), chunk
        return self._arrays.get(n)


def recorded_config(info: dict, run_dir: Path) -> Config:
    conf = info.get("config", {})
    enh = conf.get("enhancer") if isinstance(conf, dict) else None
    if isinstance(enh, dict):
        enh = dict(enh)
        # Recorded before the sector guard existed: its messages were the enhancer's own sectors.
        enh.setdefault("guard", False)
        # ... or before the hover stage: its frames never averaged over time (nor carried the speed).
        enh.setdefault("hover", False)
        resolved = (info.get("model") or {}).get("resolved")
        if enh.get("name", "default") == "default" and isinstance(resolved, str) and resolved:
            # 'default' ran as whatever the manifest named then (none until 2026-12-17, consensus
            # since): replay that enhancer, not today's default.
            enh["name"] = resolved
        conf = {**conf, "enhancer": enh}
    try:
        return config_from_dict(conf)
    except ConfigError as exc:
        raise LogError(f"'{run_dir}': its recorded configuration is not valid for this version: {exc}") from exc


class _Encoder:
    """pymavlink MAVLink 2 packets of replayed messages, for the replay's own .tlog."""

    def __init__(self, cfg: Config):
        from pymavlink.dialects.v20 import ardupilotmega as dialect
        self.dialect = dialect
        self.mav = dialect.MAVLink(None, srcSystem=cfg.link.sysid or 1, srcComponent=cfg.link.compid)

    def pack(self, kind: str, kwargs: dict) -> bytes:
        cls = getattr(self.dialect, f"MAVLink_{kind.lower()}_message")
        return bytes(cls(**kwargs).pack(self.mav))


def replay_run(run_dir: str | Path, pipeline_factory: Callable[[Config], Any] = make_pipeline,
               record_to: str | Path | None = None, argv=None) -> ReplayResult:
    """Re-run the recorded pipeline calls.

    ``record_to``: also record the replay as a run folder (mode 'replay') under this folder,
    with the same pipeline calls, the replayed messages and a .tlog of them stamped on the
    original run's time line, so ``companion inspect`` can show both side by side.
    """
    run_dir = Path(run_dir)
    info = read_run_info(run_dir)
    cfg = recorded_config(info, run_dir)
    records, bad = read_jsonl(run_dir / PIPELINE_NAME)
    warnings: list[str] = []
    if bad:
        warnings.append(f"{PIPELINE_NAME}: {bad} unreadable lines skipped (torn by a crash?)")
    if not records:
        raise LogError(f"'{run_dir}' has no pipeline calls to replay ({PIPELINE_NAME} is missing or empty)")
    frames = _FrameIndex(run_dir, warnings)
    frame_recs = [r for r in records if r.get("k") == "frame"]
    stored = [r["n"] for r in frame_recs if r["n"] in frames.where]
    start = min(stored) if stored else None
    if frame_recs and start is None:
        warnings.append("no stored frame: only DISTANCE_SENSOR can be replayed (log.replay_frames off?)")
    skipped = sum(1 for r in frame_recs if start is None or r["n"] < start)
    rotated = ((info.get("stats") or {}).get("chunks_removed", 0) or 0) > 0
    if start is not None and start > frame_recs[0]["n"] and not rotated:
        warnings.append(f"frames before #{start} were not stored (dropped by the recorder or unreadable): "
                        f"replay starts at the oldest stored frame")
    elif start is not None and start > frame_recs[0]["n"]:
        warnings.append(f"frames before #{start} were rotated out of the disk budget: replay starts at the "
                        f"oldest kept frame (t = {next(r['t_s'] for r in frame_recs if r['n'] == start):.3f} s); "
                        f"filters start cold there")
    pipeline = pipeline_factory(cfg)
    recorder = encoder = None
    if record_to is not None:
        from ..config import replace
        from ..recorder import RunRecorder
        first_now = next((r["now_s"] for r in records if isinstance(r.get("now_s"), (int, float))), 0.0)
        # The replay's clock starts at the recorded run's first call, so its run.json maps the
        # recorded companion times to wall time consistently.
        recorder = RunRecorder.create(record_to, replace(cfg, log={"replay_frames": False}), argv or [],
                                      clock=lambda: first_now, mode="replay")
        recorder.event("replay_of", first_now, run=str(run_dir.resolve()))
        encoder = _Encoder(cfg)
    try:
        return _replay(run_dir, info, cfg, records, frames, frame_recs, start, skipped, warnings, pipeline,
                       recorder, encoder)
    finally:
        if recorder is not None:
            recorder.close()


def _replay(run_dir, info, cfg, records, frames, frame_recs, start, skipped, warnings, pipeline, recorder,
            encoder) -> ReplayResult:
    outputs = {k: [] for k in KINDS}
    outputs_t = {k: [] for k in KINDS}
    recorded = {k: [] for k in KINDS}
    holes: list[int] = []
    started = False          # OBSTACLE_DISTANCE is compared from the start frame on
    replayed = 0

    def emit(kind: str, kwargs: dict | None, now_s: float) -> None:
        if kwargs is None:
            return
        outputs[kind].append(_normalise(kwargs))
        outputs_t[kind].append(now_s)
        if recorder is not None:
            recorder.output(kind, now_s, kwargs)
            wall_s = recorder.started_unix_s + (now_s - recorder.started_clock_s)
            recorder.tap("out", encoder.pack(kind, kwargs), wall_s)

    camera: dict = {}
    for rec in records:
        k = rec.get("k")
        if k == "frame":
            if "intrinsics" in rec:
                camera = {"intrinsics": rec["intrinsics"], "mount": rec["mount"]}
            if start is None or rec["n"] < start:
                continue
            started = True
            arrays = frames.get(rec["n"])
            if arrays is None:
                holes.append(rec["n"])
                continue
            frame = rebuild_frame(rec, arrays, camera)
            att, rng = rebuild_attitude(rec.get("attitude")), rebuild_range(rec.get("range"))
            if rec.get("autopilot") is not None and hasattr(pipeline, "set_autopilot"):
                pipeline.set_autopilot(rec["autopilot"])
            if recorder is not None:
                recorder.input_frame(frame, att, rng, rec["now_s"], rec.get("autopilot"))
            result = pipeline.on_frame(frame, att, rng, rec["now_s"])
            replayed += 1
            emit("OBSTACLE_DISTANCE", getattr(result, "obstacle", None), rec["now_s"])
        elif k == "range":
            sample = rebuild_range(rec["sample"])
            if recorder is not None:
                recorder.input_range(sample, rec["now_s"], rec.get("time_boot_ms"))
            emit("DISTANCE_SENSOR", pipeline.on_range(sample, rec["now_s"], rec.get("time_boot_ms")), rec["now_s"])
        elif k == "landed":              # state, not output: applied before the first replayed frame too
            if recorder is not None:
                recorder.input_landed(rec["landed_state"], rec["now_s"])
            pipeline.on_landed_state(rec["landed_state"], rec["now_s"])
        elif k == "tick":
            if not started:
                continue
            if recorder is not None:
                recorder.input_tick(rec["now_s"])
            emit("OBSTACLE_DISTANCE", pipeline.on_tick(rec["now_s"]), rec["now_s"])
        elif k == "out" and rec.get("msg") in KINDS:
            if rec["msg"] == "OBSTACLE_DISTANCE" and not started:
                continue
            recorded[rec["msg"]].append(_normalise(rec["fields"]))
    if holes:
        warnings.append(f"{len(holes)} frames missing after the start (dropped by the recorder or unreadable): "
                        f"#{', #'.join(map(str, holes[:10]))}{' ...' if len(holes) > 10 else ''}")
    recorded_model = info.get("model") or {}
    now_model = model_identity(cfg)
    if recorded_model and recorded_model.get("sha256") != now_model.get("sha256"):
        warnings.append(f"the model differs from the recorded one ({recorded_model.get('resolved')} "
                        f"{str(recorded_model.get('sha256'))[:12]} then, {now_model.get('resolved')} "
                        f"{str(now_model.get('sha256'))[:12]} now): differences are expected")
    then_git, now_git = (info.get("version") or {}).get("git"), git_commit()
    if then_git and now_git and then_git != now_git:     # unknown on installs: nothing to compare
        warnings.append(f"recorded with commit {then_git[:12]}, replayed with {now_git[:12]}: a change of the "
                        f"code since (an enhancer's, the geometry's) may change the messages")
    return ReplayResult(run_dir, outputs, recorded, outputs_t, start, replayed, skipped, holes, warnings, now_model,
                        recorder.path if recorder is not None else None)


# --- reference files -----------------------------------------------------------------------------
def read_reference(run_dir: Path) -> dict | None:
    path = Path(run_dir) / REFERENCE_NAME
    if not path.exists():
        return None
    try:
        ref = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise LogError(f"reference '{path}' cannot be read: {exc}") from exc
    if not isinstance(ref, dict) or not isinstance(ref.get("outputs"), dict):
        raise LogError(f"reference '{path}' has no 'outputs' table: not a reference file")
    return ref


def write_reference(result: ReplayResult, ignore: list[str], tolerance: dict[str, float]) -> Path:
    from .. import __version__
    ref = {"format": "companion-reference/1",
           "blessed_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
           "version": __version__, "model": result.model, "start_frame": result.start_frame,
           "ignore": sorted(ignore), "tolerance": tolerance,
           "outputs": {k: result.outputs[k] for k in KINDS}}
    path = result.run_dir / REFERENCE_NAME
    tmp = path.with_suffix(".json.tmp")
    try:
        tmp.write_text(json.dumps(ref, indent=None, separators=(",", ":")) + "\n", encoding="utf-8")
        tmp.replace(path)
    except OSError as exc:
        raise LogError(f"cannot write reference '{path}': {exc.strerror}") from exc
    return path


def parse_tolerance(items: list[str]) -> dict[str, float]:
    """``["2"]`` -> {'*': 2.0}; ``["distances=1", "time_usec=100"]`` -> per-field absolute tolerances."""
    out: dict[str, float] = {}
    for item in items:
        key, sep, value = item.rpartition("=") if "=" in item else ("*", "=", item)
        try:
            tol = float(value)
        except ValueError as exc:
            raise ConfigError(f"--tolerance '{item}': expected NUMBER or FIELD=NUMBER") from exc
        if not math.isfinite(tol) or tol < 0:
            raise ConfigError(f"--tolerance '{item}': must be a finite number >= 0")
        out[key or "*"] = tol
    return out


def check(result: ReplayResult, ignore: set[str], tolerance: dict[str, float]) -> tuple[str, list[KindReport]]:
    """Compare against reference.json if the run has one, else against the recorded messages."""
    ref = read_reference(result.run_dir)
    if ref is not None:
        ignore = set(ref.get("ignore", [])) | ignore
        tolerance = {**ref.get("tolerance", {}), **tolerance}
        expected = {k: ref["outputs"].get(k, []) for k in KINDS}
        if ref.get("start_frame") != result.start_frame:
            result.warnings.append(f"the reference starts at frame #{ref.get('start_frame')}, this replay at "
                                   f"#{result.start_frame}")
        if (ref.get("model") or {}).get("sha256") != result.model.get("sha256"):
            result.warnings.append("the model differs from the one the reference was blessed with")
        against = f"{REFERENCE_NAME} (blessed {ref.get('blessed_utc')})"
    else:
        expected = result.recorded
        against = "the messages recorded during the run"
    return against, [compare_messages(k, expected[k], result.outputs[k], ignore, tolerance) for k in KINDS]


def format_report(result: ReplayResult, against: str, reports: list[KindReport]) -> str:
    L = [f"replay    {result.run_dir}: {result.frames_replayed} frames replayed"
         + (f" from #{result.start_frame}" if result.start_frame else "")
         + (f", {result.frames_skipped} before it skipped" if result.frames_skipped else ""),
         f"against   {against}"]
    L += [f"WARNING   {w}" for w in result.warnings]
    for r in reports:
        status = "identical" if r.ok else "DIFFERENT"
        L.append(f"{r.kind:18s} expected {r.expected_count}, replayed {r.actual_count}: {status}")
        if r.expected_count != r.actual_count:
            L.append(f"  count differs by {r.actual_count - r.expected_count:+d}")
        key = MATCH_KEYS.get(r.kind, "")
        if r.missing:
            L.append(f"  {len(r.missing)} expected messages not replayed: #{', #'.join(map(str, r.missing[:8]))}"
                     + (" ..." if len(r.missing) > 8 else ""))
        if r.extra:
            L.append(f"  {len(r.extra)} replayed messages not expected (replayed #"
                     f"{', #'.join(map(str, r.extra[:8]))}{' ...' if len(r.extra) > 8 else ''}; matched by {key})")
        if r.differing_messages:
            L.append(f"  {r.differing_messages} of {r.compared} messages differ; first at #{r.first_differing}; "
                     "fields: " + ", ".join(f"{k} ({v})" for k, v in sorted(r.fields.items())))
            for d in r.differences[:12]:
                L.append(f"    #{d.index} {d.field}: expected {d.expected!r}, replayed {d.actual!r}")
    return "\n".join(L)
