"""The pure core of the companion: one depth frame in, one OBSTACLE_DISTANCE out.

No threads, no sockets, no clock reads except ``perf_counter`` for stage
timings (which never change an output). Time is passed in, so the same code
runs live, in lock-step simulation and in replay, and gives the same
messages for the same inputs.

Stages, each in its own module:
    enhance  (companion.enhance)   depth in -> better depth + confidence
    fuse     (companion.fusion)    laser-corrected depth scale, ground mask
    geometry (companion.geometry)  72 sector distances, exact per-pixel geometry; with an
                                   enhancer, guarded by the camera's own depth's distances
                                   (geometry.guard_distances: unobserved stays unknown, observed
                                   only comes nearer)
    messages (companion.messages)  pymavlink kwargs, contract values

Staleness (see docs/architecture.md): when the newest depth is older than
``obstacle.stale_after_s`` the core emits ONE all-unknown OBSTACLE_DISTANCE
(every element UINT16_MAX) so both autopilots drop what they believed at
once, then stays silent until fresh depth arrives. Silence after that makes
ArduPilot report "proximity: no data" (visible to the pilot, instead of a
healthy-looking empty boundary) and makes PX4 stop; nothing stale is ever
re-sent as fresh.
"""

from __future__ import annotations

import dataclasses
import math
import time
from concurrent.futures import TimeoutError as FuturesTimeout
from dataclasses import dataclass, field

import numpy as np

from . import geometry, messages
from .config import Config
from .frame import Attitude, DepthFrame, RangeSample, down_in_camera

from .messages import MAV_STATE_ACTIVE, MAV_STATE_CRITICAL, MAV_STATE_STANDBY  # noqa: F401 (re-export)

UINT16_MAX = 65535
RANGE_LOST_S = 0.5   # the autopilots' own rangefinder timeout


@dataclass(frozen=True)
class FrameResult:
    """What the core made of one frame."""

    t_s: float                         # capture time of the frame
    obstacle: dict | None              # OBSTACLE_DISTANCE kwargs, None if not sent
    distances_cm: np.ndarray | None    # uint16[72] as computed (also when rate-capped)
    refused: str | None = None         # why the frame was refused, if it was
    fusion_state: str = "off"
    scale: float = 1.0
    timings_ms: dict = field(default_factory=dict)
    fusion_acquiring: bool = False     # fused, but corrected only where nearer until confident
    still: bool = False                # the vehicle was known still: the enhancer averaged over frames


def is_still(attitude: Attitude | None, cfg) -> bool:
    """Whether the vehicle is known to be still at capture (``cfg`` = EnhancerConfig): its speed
    (LOCAL_POSITION_NED) and body rate (ATTITUDE) both reported and under ``still_speed_mps`` and
    ``still_rate_dps``. Unknown is never still: averaging over frames while the camera moves would
    put last frame's depth where the scene has moved on."""
    return (cfg.hover and attitude is not None and attitude.speed_mps is not None
            and attitude.rate_rad_s is not None and attitude.speed_mps <= cfg.still_speed_mps
            and math.degrees(attitude.rate_rad_s) <= cfg.still_rate_dps)


# A capture time this far after the processing time is a broken clock: accepted, it would keep
# the depth "fresh" until then and refuse every real frame before it.
FUTURE_TOLERANCE_S = 0.05


def _check_frame(frame: DepthFrame, last_t_s: float | None, now_s: float | None = None) -> str | None:
    """Why a frame cannot be used, or None. Bad frames never become 'clear'.

    A frame without one finite depth (all NaN: the lens covered, the SDK failed; all +inf:
    "everything farther than the camera sees" in ZED terms) is refused: a real scene in the
    obstacle band always holds something at a finite range (the ground, at least), so an
    all-inf frame is a failure signature and must not become 72 "free" sectors."""
    d = frame.depth_m
    if not isinstance(d, np.ndarray) or d.ndim != 2:
        return f"depth is not a 2-D array (got {type(d).__name__} {getattr(d, 'shape', '')})"
    if d.dtype != np.float32:
        return f"depth dtype is {d.dtype}, expected float32"
    if d.shape != (frame.intrinsics.height, frame.intrinsics.width):
        return (f"depth shape {d.shape} does not match intrinsics "
                f"{frame.intrinsics.height}x{frame.intrinsics.width}")
    if not (math.isfinite(frame.t_s) and frame.t_s > 0):
        return f"capture time {frame.t_s!r} s is not a positive finite number"
    if last_t_s is not None and frame.t_s <= last_t_s:
        return f"capture time {frame.t_s:.6f} s does not advance (last {last_t_s:.6f} s)"
    if now_s is not None and frame.t_s > now_s + FUTURE_TOLERANCE_S:
        return f"capture time {frame.t_s:.6f} s is in the future (now {now_s:.6f} s)"
    if not np.isfinite(d).any():
        return "no finite depth in the frame (all NaN/inf: a camera failure, not free space)"
    return None


class Pipeline:
    """Frame -> enhancer -> fusion -> geometry -> message kwargs.

    ``layout_kind`` is 'fov' or 'px4'; with config layout 'auto' the daemon
    calls :meth:`set_autopilot` when the heartbeat tells which autopilot it is.
    Until then the core uses 'px4' (5-degree elements over 360 degrees), the
    one layout both autopilots read correctly.
    """

    def __init__(self, cfg: Config, enhancer=None, fusion=None):
        self.cfg = cfg
        self.enhancer = enhancer
        self.fusion = fusion
        # enhancer.guard: sectors from the enhanced depth only ever lower what the camera's own observe.
        self._guarded = (enhancer is not None and getattr(enhancer, "name", None) != "none"
                         and cfg.enhancer.guard)
        self._autopilot: str | None = None
        self._layout_cache: dict = {}
        self._last_frame_t_s: float | None = None
        self._last_sent_t_s: float | None = None     # capture time of the last frame sent
        self._last_time_usec = 0
        self._send_tokens = 2.0                      # rate cap: a token bucket of depth 2
        self._tokens_at_s: float | None = None
        self._stale_announced = False
        self._last_range_t_s: float | None = None
        self._last_range_boot_ms = 0
        self._last_valid_range_t_s: float | None = None
        self.frames_in = 0
        self.frames_refused = 0

    # --- configuration from the link ------------------------------------------------
    def set_autopilot(self, kind: str | None) -> None:
        if kind in ("ardupilot", "px4"):
            self._autopilot = kind

    @property
    def layout_kind(self) -> str:
        """'px4' for PX4 whatever the configuration says: PX4 misreads elements narrower than
        5 degrees in BODY_FRD (it reads past the array), so 'fov' is refused once PX4 is heard."""
        if self._autopilot == "px4":
            return "px4"
        if self.cfg.obstacle.layout == "auto":
            return "fov" if self._autopilot == "ardupilot" else "px4"
        return self.cfg.obstacle.layout

    @property
    def layout_overridden(self) -> bool:
        return self._autopilot == "px4" and self.cfg.obstacle.layout == "fov"

    def layout_for(self, frame: DepthFrame) -> "geometry.SectorLayout":
        key = (self.layout_kind, frame.intrinsics, frame.mount)
        layout = self._layout_cache.get(key)
        if layout is None:
            layout = geometry.make_layout(self.layout_kind, [(frame.intrinsics, frame.mount)])
            self._layout_cache = {key: layout}
        return layout

    # --- the frame path ------------------------------------------------------------
    def on_frame(self, frame: DepthFrame, attitude: Attitude | None,
                 range_sample: RangeSample | None, now_s: float) -> FrameResult:
        """Process one frame. ``attitude`` is the vehicle's at capture time."""
        self.frames_in += 1
        reason = _check_frame(frame, self._last_frame_t_s, now_s)
        if reason is not None:
            self.frames_refused += 1
            return FrameResult(frame.t_s, None, None, refused=reason)
        capture_t_s = frame.t_s
        timings: dict[str, float] = {}
        roll = attitude.roll_rad if attitude is not None else 0.0
        pitch = attitude.pitch_rad if attitude is not None else 0.0
        # The geometry's per-pixel tables for this attitude (new on most frames in flight) are built in the
        # geometry's table process (or, failing that, on its thread) while the enhancer and the fusion
        # run; the results are the same either way.
        tables = geometry.prepare_tables_async(frame.intrinsics, frame.mount, roll, pitch,
                                               self.layout_for(frame), self.cfg.obstacle)
        t0 = time.perf_counter()

        camera_frame = frame
        still = is_still(attitude, self.cfg.enhancer)
        if self.enhancer is not None:
            # What the vehicle knows and a camera does not: whether it is still, and which way is down.
            down = down_in_camera(roll, pitch, frame.mount) if attitude is not None else None
            frame = self.enhancer.enhance(dataclasses.replace(frame, still=still, down=down))
        t1 = time.perf_counter()
        timings["enhance"] = (t1 - t0) * 1e3

        exclude, fused = None, None
        fusion_state, scale, acquiring = "off", 1.0, False
        if self.fusion is not None:
            fused = self.fusion.update(frame, range_sample, attitude, now_s)
            frame = fused.frame
            exclude = fused.ground_mask if self.cfg.fusion.ground_reject else None
            fusion_state, scale = fused.state, fused.scale
            acquiring = fused.reason.startswith("acquiring")
        t2 = time.perf_counter()
        timings["fusion"] = (t2 - t1) * 1e3

        layout = self.layout_for(frame)
        if tables is not None:
            try:
                tables.result(timeout=geometry.AHEAD_WAIT_S)
            except FuturesTimeout:    # a stuck build ahead: the call builds its own tables
                pass
        distances = geometry.obstacle_distances_cm(frame.depth_m, frame.intrinsics, frame.mount,
                                                   roll, pitch, layout, self.cfg.obstacle,
                                                   exclude_mask=exclude)
        if self._guarded:
            distances = geometry.guard_distances(distances, self._camera_distances(
                camera_frame, fused, exclude is not None, roll, pitch, layout))
        t3 = time.perf_counter()
        timings["geometry"] = (t3 - t2) * 1e3
        # Fresh only once the frame made it through every stage: a stage that raises on
        # every frame must let the depth go stale (unknown, CRITICAL), not look healthy.
        self._last_frame_t_s = capture_t_s

        obstacle = None
        age_s = now_s - frame.t_s
        if age_s > self.cfg.obstacle.stale_after_s:
            pass  # too old already: never sent as fresh; the watchdog handles staleness
        elif self._take_send_token(now_s):
            obstacle = messages.obstacle_distance_kwargs(distances, layout, self.cfg.obstacle,
                                                         self._stamp_us(frame.t_s))
            self._last_sent_t_s = frame.t_s
            self._stale_announced = False
        timings["encode"] = (time.perf_counter() - t3) * 1e3
        return FrameResult(frame.t_s, obstacle, distances, None, fusion_state, scale, timings, acquiring, still)

    def _camera_distances(self, camera_frame: DepthFrame, fused, without_ground: bool, roll: float, pitch: float,
                          layout) -> np.ndarray:
        """The distances of the camera's own depth, corrected and (``without_ground``: the enhanced depth's
        ground was taken out) with its own ground taken out, as the enhanced depth's were (the same frame,
        attitude and tables): what the sector guard compares against."""
        depth, exclude = camera_frame.depth_m, None
        if fused is not None:
            depth = fused.corrected(depth)
        if without_ground:
            exclude = self.fusion.ground_mask_for(camera_frame.depth_m)
        return geometry.obstacle_distances_cm(depth, camera_frame.intrinsics, camera_frame.mount, roll, pitch,
                                              layout, self.cfg.obstacle, exclude_mask=exclude)

    def _take_send_token(self, now_s: float) -> bool:
        """Rate cap at obstacle.rate_cap_hz. A bucket two tokens deep absorbs camera jitter
        (a 30 fps camera under a 30 Hz cap sends every frame) while the average stays capped."""
        rate = self.cfg.obstacle.rate_cap_hz
        if self._tokens_at_s is not None:
            self._send_tokens = min(2.0, self._send_tokens + (now_s - self._tokens_at_s) * rate)
        self._tokens_at_s = now_s
        if self._send_tokens >= 1.0:
            self._send_tokens -= 1.0
            return True
        return False

    def on_tick(self, now_s: float) -> dict | None:
        """Staleness watchdog: the all-unknown message to send once when depth goes stale."""
        if self.depth_fresh(now_s) or self._stale_announced or self._last_sent_t_s is None:
            return None
        self._stale_announced = True
        layout = next(iter(self._layout_cache.values()), None)
        if layout is None:
            return None
        return messages.unknown_obstacle_kwargs(layout, self.cfg.obstacle, self._stamp_us(now_s))

    def _stamp_us(self, t_s: float) -> int:
        """time_usec for the next OBSTACLE_DISTANCE: the capture time, but strictly rising.
        The all-unknown message is stamped when it is decided; a frame captured just before
        that and processed just after must not step time backwards."""
        us = max(int(round(t_s * 1e6)), self._last_time_usec + 1)
        self._last_time_usec = us
        return us

    def depth_fresh(self, now_s: float) -> bool:
        t = self._last_frame_t_s
        return t is not None and now_s - t <= self.cfg.obstacle.stale_after_s

    def range_fresh(self, now_s: float) -> bool:
        """A valid laser sample within RANGE_LOST_S (or no rangefinder configured)."""
        if self.cfg.rangefinder.source == "none":
            return True
        t = self._last_valid_range_t_s
        return t is not None and now_s - t <= RANGE_LOST_S

    def system_status(self, now_s: float) -> int:
        """MAV_STATE for our heartbeat: STANDBY before the first frame; CRITICAL when depth is
        stale or the laser is lost (a sensor is gone); ACTIVE otherwise."""
        t = self._last_frame_t_s
        return messages.system_status_for(None if t is None else now_s - t, self.range_fresh(now_s),
                                          self.cfg.obstacle.stale_after_s)

    # --- the rangefinder path -------------------------------------------------------
    def on_range(self, sample: RangeSample, now_s: float, time_boot_ms: int) -> dict | None:
        """DISTANCE_SENSOR kwargs for a downward sample; None for samples we must not send.

        A forward laser is never sent as DISTANCE_SENSOR: it would fight the
        OBSTACLE_DISTANCE boundary in ArduPilot's proximity library. A laser read
        from the autopilot (rangefinder.source = mavlink) is not sent back.
        """
        if self._last_range_t_s is not None and sample.t_s <= self._last_range_t_s:
            return None  # a repeated sample is not news
        self._last_range_t_s = sample.t_s
        if sample.valid:
            self._last_valid_range_t_s = sample.t_s
        if sample.orientation != 25 or self.cfg.rangefinder.source == "mavlink":
            return None  # forward: see above; mavlink: the autopilot has it already
        # ArduPilot applies a DISTANCE_SENSOR only when time_boot_ms changes: two samples in the
        # same millisecond (a source catching up) must still carry distinct, rising stamps.
        boot_ms = max(1, int(time_boot_ms), self._last_range_boot_ms + 1)
        self._last_range_boot_ms = boot_ms
        return messages.distance_sensor_kwargs(sample, boot_ms)
