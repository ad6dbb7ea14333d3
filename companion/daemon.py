"""The daemon: the thin threaded shell around the pure pipeline.

Threads, each supervised (an exception is counted, logged and retried with
backoff; it never stops the others):
    link       (companion.link)  heartbeat timer + receive loop, its own threads
    camera     source.read() -> a one-slot mailbox; a new frame replaces an
               unprocessed one, so the pipeline never lags behind the camera
    pipeline   mailbox -> Pipeline.on_frame -> OBSTACLE_DISTANCE
    range      range source -> DISTANCE_SENSOR on every sample
    watchdog   (the caller's thread) staleness, heartbeat system_status, status line

The heartbeat and DISTANCE_SENSOR never wait for the enhancer: they run in
other threads and the frame path only ever holds the newest frame.
"""

from __future__ import annotations

import collections
import signal
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from . import geometry
from .config import Config
from .errors import SourceError
from .frame import Attitude, DepthFrame, RangeSample
from .pipeline import Pipeline

UINT16_MAX = 65535
STAGE_HEALTHY_S = 10.0     # a stage that ran this long before failing restarts with the first backoff
CAMERA_STALL_S = 1.0       # no frame for this long (and 10 frame periods): close and reopen the camera


class SystemdNotifier:
    """sd_notify(3) over $NOTIFY_SOCKET without a dependency; a no-op when not under systemd."""

    def __init__(self, address: str | None):
        self.address = address
        if address and address.startswith("@"):
            self.address = "\0" + address[1:]   # abstract socket namespace

    def notify(self, message: str) -> None:
        if not self.address:
            return
        import socket
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
                s.sendto(message.encode(), self.address)
        except OSError:
            pass  # systemd gone: nothing to tell


class Mailbox:
    """A one-slot queue that keeps only the newest item (and counts what it dropped)."""

    def __init__(self):
        self._cv = threading.Condition()
        self._item = None
        self.dropped = 0

    def put(self, item) -> None:
        with self._cv:
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self._cv.notify()

    def get(self, timeout_s: float):
        with self._cv:
            if self._item is None:
                self._cv.wait(timeout_s)
            item, self._item = self._item, None
            return item


@dataclass
class Stats:
    """Counters the status line and the summary read. Written by one thread each."""

    frames: int = 0
    frames_refused: int = 0
    frames_still: int = 0           # the vehicle known still: the enhancer averaged over frames
    obstacle_sent: int = 0
    unknown_sent: int = 0
    range_sent: int = 0
    range_invalid: int = 0
    errors: collections.Counter = field(default_factory=collections.Counter)
    latencies_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=2000))
    nearest_cm: int | None = None
    last_fusion: str = "off"
    last_fusion_acquiring: bool = False
    last_scale: float = 1.0
    stage_ms: dict = field(default_factory=dict)


class Daemon:
    """Wires sources, pipeline and link together; ``run(duration_s)`` blocks."""

    def __init__(self, cfg: Config, pipeline: Pipeline, link, depth_source, range_source=None,
                 recorder=None, clock=time.monotonic, status_line=None, notifier=None):
        self.cfg, self.pipeline, self.link = cfg, pipeline, link
        self.depth_source, self.range_source = depth_source, range_source
        self.recorder, self.clock, self.status_line = recorder, clock, status_line
        self.stats = Stats()
        self.boot_s = clock()
        self._stop = threading.Event()
        self._mailbox = Mailbox()
        self._latest_range: RangeSample | None = None
        self._threads: list[threading.Thread] = []
        self._send_lock = threading.Lock()
        # on_frame and on_tick share the core's state; one lock keeps them (and the order the
        # recorder sees them in, which replay reproduces) serial. on_range has state of its own.
        self._core_lock = threading.Lock()
        self._health = None
        self._layout_override_logged = False
        self._fov_drop_logged = False
        self.notifier = notifier or SystemdNotifier(None)

    # --- helpers -------------------------------------------------------------------
    def _event(self, kind: str, **fields) -> None:
        if self.recorder is not None:
            self.recorder.event(kind, self.clock(), **fields)

    def _error(self, where: str, exc: BaseException) -> None:
        self.stats.errors[where] += 1
        self._event("error", stage=where, error=f"{type(exc).__name__}: {exc}")

    def _send(self, name: str, kwargs: dict) -> bool:
        """Send one message; False when the link could not (no autopilot yet, port down)."""
        if self.recorder is not None:
            self.recorder.output(name, self.clock(), kwargs)
        with self._send_lock:
            return bool(self.link.send(name, **kwargs))

    def on_landed_state(self, landed_state: int, _t_s: float = 0.0) -> None:
        """EXTENDED_SYS_STATE from the link's thread: landed, the pad's ground is no obstacle."""
        with self._core_lock:                 # the core's state; recorded in the order replay repeats
            now = self.clock()
            if self.recorder is not None:
                self.recorder.input_landed(landed_state, now)
            self.pipeline.on_landed_state(landed_state, now)

    def _attitude_at(self, t_s: float) -> Attitude | None:
        return self.link.attitude_at(t_s)

    def _supervise(self, name: str, body, backoff_s=(0.1, 0.2, 0.5, 1.0, 2.0)):
        """Run ``body`` until stopped; on an exception count it, back off and run it again."""
        def loop():
            failures = 0
            while not self._stop.is_set():
                started_s = time.monotonic()
                try:
                    body()
                    failures = 0
                except Exception as exc:  # noqa: BLE001 - a stage fault never ends the daemon
                    self._error(name, exc)
                    if time.monotonic() - started_s >= STAGE_HEALTHY_S:
                        failures = 0   # a fault after a good spell starts the backoff afresh
                    self._stop.wait(backoff_s[min(failures, len(backoff_s) - 1)])
                    failures += 1
        t = threading.Thread(target=loop, name=f"companion-{name}", daemon=True)
        self._threads.append(t)
        return t

    # --- stage bodies --------------------------------------------------------------
    def _camera_body(self) -> None:
        src = self.depth_source
        try:
            src.open()
            self._event("source_open", source=getattr(src, "name", "?"))
            stall_s = max(CAMERA_STALL_S, 10.0 / self.cfg.camera.fps)
            last_frame_s = time.monotonic()
            while not self._stop.is_set():
                frame = src.read(0.1)
                if frame is not None:
                    self._mailbox.put(frame)
                    last_frame_s = time.monotonic()
                elif (time.monotonic() - last_frame_s > stall_s
                      and not getattr(src, "finished", False)):   # a file source at its end is done
                    raise SourceError(f"camera '{getattr(src, 'name', '?')}' gave no frame for "
                                      f"{stall_s:.1f} s: reopening it")
        finally:
            try:
                src.close()
            except Exception as exc:  # noqa: BLE001
                self._error("camera-close", exc)

    def _pipeline_body(self) -> None:
        while not self._stop.is_set():
            frame: DepthFrame | None = self._mailbox.get(0.1)
            if frame is None:
                continue
            autopilot = self.link.status().autopilot
            self.pipeline.set_autopilot(autopilot)
            if self.pipeline.layout_overridden and not self._layout_override_logged:
                self._layout_override_logged = True
                self._event("layout_override", configured=self.cfg.obstacle.layout, used="px4",
                            reason="PX4 misreads elements narrower than 5 degrees")
            attitude = self._attitude_at(frame.t_s)
            rng = self._latest_range
            with self._core_lock:
                now_s = self.clock()
                if self.recorder is not None:   # exactly the arguments of the call, for replay
                    self.recorder.input_frame(frame, attitude, rng, now_s, autopilot)
                try:
                    result = self.pipeline.on_frame(frame, attitude, rng, now_s)
                except Exception as exc:  # noqa: BLE001 - one bad frame: count it, take the next
                    result = None
                    self._error("pipeline", exc)
            self.stats.frames += 1
            if result is None:
                continue
            if result.refused:
                self.stats.frames_refused += 1
                self._event("frame_refused", reason=result.refused, seq=frame.seq)
                continue
            self.stats.stage_ms = result.timings_ms
            self.stats.last_fusion, self.stats.last_scale = result.fusion_state, result.scale
            self.stats.last_fusion_acquiring = result.fusion_acquiring
            self.stats.frames_still += result.still
            if result.obstacle is not None:
                if self.pipeline.layout_kind == "fov" and (
                        autopilot != "ardupilot" or self.link.status().autopilot != "ardupilot"):
                    # narrow 'fov' elements only to an autopilot known to be ArduPilot: PX4 reads
                    # past them, and it may be identified while this frame is processed
                    if not self._fov_drop_logged:     # once: a pinned sysid may wait long
                        self._fov_drop_logged = True
                        self._event("frame_dropped", reason="fov layout before ArduPilot was heard",
                                    seq=frame.seq)
                    continue
                if self._send("OBSTACLE_DISTANCE", result.obstacle):
                    self.stats.obstacle_sent += 1
                self.stats.latencies_ms.append((self.clock() - frame.t_s) * 1e3)
                d = result.distances_cm
                seen = d[d <= self.cfg.obstacle.max_distance_cm]
                self.stats.nearest_cm = int(seen.min()) if seen.size else None

    def _range_body(self) -> None:
        src = self.range_source
        try:
            src.open()
            self._event("source_open", source=getattr(src, "name", "?"))
            while not self._stop.is_set():
                sample = src.read(0.1)
                if sample is None:
                    continue
                self._latest_range = sample
                if not sample.valid:
                    self.stats.range_invalid += 1
                boot_ms = int((sample.t_s - self.boot_s) * 1000) + 1
                now_s = self.clock()
                if self.recorder is not None:
                    self.recorder.input_range(sample, now_s, boot_ms)
                kwargs = self.pipeline.on_range(sample, now_s, boot_ms)
                if kwargs is not None:
                    if self._send("DISTANCE_SENSOR", kwargs):
                        self.stats.range_sent += 1
        finally:
            try:
                src.close()
            except Exception as exc:  # noqa: BLE001
                self._error("range-close", exc)

    def _watchdog_once(self) -> None:
        with self._core_lock:
            now = self.clock()
            if self.recorder is not None:
                self.recorder.input_tick(now)
            unknown = self.pipeline.on_tick(now)
        if unknown is not None:
            if self._send("OBSTACLE_DISTANCE", unknown):
                self.stats.unknown_sent += 1
            self._event("stale", age_s=None)
        # The systemd watchdog is fed only while every stage thread is alive.
        if all(t.is_alive() for t in self._threads):
            self.notifier.notify("WATCHDOG=1")
        status = self.pipeline.system_status(now)
        self.link.set_system_status(status)
        if status != self._health:
            self._event("health", system_status=status)
            self._health = status

    # --- lifecycle -----------------------------------------------------------------
    def start(self) -> None:
        self.link.open()
        self._supervise("camera", self._camera_body)
        self._supervise("pipeline", self._pipeline_body)
        if self.range_source is not None:
            self._supervise("range", self._range_body)
        for t in self._threads:
            t.start()
        self.notifier.notify("READY=1")

    def stop(self) -> None:
        self.notifier.notify("STOPPING=1")
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        self.link.close()
        if self.recorder is not None:
            self.recorder.close()

    def run(self, duration_s: float | None = None, tick_s: float = 0.02, status_every_s: float = 0.5) -> None:
        """Block until ``duration_s`` passes or SIGINT/SIGTERM; the watchdog runs here."""
        previous_sigterm = None
        if threading.current_thread() is threading.main_thread():
            # every command that runs the daemon stops cleanly on SIGTERM (systemd, docker, kill)
            previous_sigterm = signal.signal(signal.SIGTERM, self.request_stop)
        self.start()
        end = None if duration_s is None else self.clock() + duration_s
        next_status = self.clock()
        try:
            while not self._stop.is_set() and (end is None or self.clock() < end):
                try:
                    self._watchdog_once()
                except Exception as exc:  # noqa: BLE001
                    self._error("watchdog", exc)
                if self.status_line is not None and self.clock() >= next_status:
                    self.status_line(self)
                    next_status += status_every_s
                self._stop.wait(tick_s)
        finally:
            self.stop()
            if previous_sigterm is not None:
                signal.signal(signal.SIGTERM, previous_sigterm)

    def request_stop(self, *_args) -> None:
        self._stop.set()

    def summary(self) -> dict:
        lat = np.array(self.stats.latencies_ms) if self.stats.latencies_ms else np.array([np.nan])
        return {
            "frames": self.stats.frames, "frames_refused": self.stats.frames_refused,
            "frames_still": self.stats.frames_still,
            "frames_dropped": self._mailbox.dropped,
            "obstacle_distance_sent": self.stats.obstacle_sent, "unknown_sent": self.stats.unknown_sent,
            "distance_sensor_sent": self.stats.range_sent,
            "latency_p50_ms": float(np.nanpercentile(lat, 50)),
            "latency_p99_ms": float(np.nanpercentile(lat, 99)),
            "errors": dict(self.stats.errors),
        }


HEALTH_NAMES = {3: "STANDBY", 4: "ACTIVE", 5: "CRITICAL"}


def make_pipeline(cfg: Config) -> Pipeline:
    """The pure core as configured: enhancer, fusion, geometry. Replay builds it the same way."""
    enhancer = None
    if cfg.enhancer.name != "none":
        from .enhance import make_enhancer
        enhancer = make_enhancer(cfg.enhancer.name, cfg.enhancer)
    fusion = None
    if cfg.fusion.enabled and cfg.rangefinder.source != "none":
        from .fusion import ScaleFusion
        fusion = ScaleFusion(cfg.fusion, cfg.rangefinder, cfg.camera)
    from .sources.files import output_size
    width, height = output_size(cfg.camera)
    geometry.start_table_process((height, width))     # ready before the first frame
    return Pipeline(cfg, enhancer, fusion)


def build(cfg: Config, recorder=None, clock=time.monotonic, world=None, mode: str = "run"):
    """Compose a daemon from configuration: the composition root.

    On failure the recorder is closed, so a run that never started leaves a closed run folder
    whose events say why.
    """
    from . import sources
    from .link import MavlinkLink

    try:
        pipeline = make_pipeline(cfg)
        tap = recorder.tap if recorder is not None else None
        link = MavlinkLink(cfg.link, clock=clock, tap=tap)
        world = world or sources.make_world(cfg)      # one world for the simulated camera and laser
        depth = sources.open_depth_source(cfg, clock, world=world)
        rng = sources.open_range_source(cfg, clock, link=link, world=world)
        sources.follow_autopilot(world, link)
    except Exception as exc:
        if recorder is not None:
            recorder.event("start_failed", clock(), error=str(exc))
            recorder.close()
        raise
    daemon = Daemon(cfg, pipeline, link, depth, rng, recorder, clock)
    link.watch_landed_state(daemon.on_landed_state)     # ON_GROUND: the pad rule (pipeline.py)
    return daemon


def status_line(d: Daemon) -> None:
    s = d.stats
    link = d.link.status()
    nearest = f"{s.nearest_cm / 100:.2f} m" if s.nearest_cm is not None else "none"
    lat = np.median(s.latencies_ms) if s.latencies_ms else float("nan")
    health = HEALTH_NAMES.get(d._health, "?")
    print(f"\r[{d.clock() - d.boot_s:6.1f} s] frames {s.frames:5d} obstacle {s.obstacle_sent:5d} "
          f"range {s.range_sent:5d} nearest {nearest:>8} latency {lat:5.1f} ms "
          f"autopilot {link.autopilot or '-'}{'' if link.alive else ' (no heartbeat)'} "
          f"fusion {s.last_fusion}{' (acquiring)' if s.last_fusion_acquiring else ''} {health}   ",
          end="", flush=True)


def open_recorder(cfg: Config, argv, mode: str, clock=time.monotonic):
    if not cfg.log.enabled:
        return None
    from .recorder import RunRecorder
    return RunRecorder.create(cfg.log.dir, cfg, argv, clock=clock, mode=mode)
