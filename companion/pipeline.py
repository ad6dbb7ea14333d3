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

On the pad (``pad_ground_mask``): standing on its landing gear the camera is about 0.2 m above
the ground, inside the obstacle band (``obstacle.band_low_m`` = -0.3 m), so the whole ground
ahead is in the band and at grazing angles the fusion's depth-relative ground test lets much of
it through; ArduPilot then refuses to arm ("PreArm: Proximity ... (want > 0.6m)"). While the
vehicle is landed -- the autopilot's EXTENDED_SYS_STATE says ON_GROUND (``on_landed_state``), or
the downward laser puts the camera within ``|band_low_m| + PAD_BAND_MARGIN_M`` of the ground --
and the laser is fresh, the ground is the level plane the laser measures (while ON_GROUND, the
median of its last second: ``PAD_MEDIAN_S``): pixels of the depth before the fusion's scale whose levelled
height is within ``PAD_TOL_M + PAD_TOL_PER_M x range`` of it (or below it), and "too close" (-inf)
pixels on rays that meet it nearer than the camera's ``min_depth_m``, are ground and say nothing.
Anything standing on the ground (a box 1 m ahead) still is an obstacle. A sector whose only
returns were ground stays unknown: seeing the ground up to some range does not say the sector is
free out to max_distance, which is what "free" claims. Without a fresh laser the ground's height
is not known and nothing changes; in flight (camera higher than the band) nothing changes.

Staleness (see docs/architecture.md): when the newest depth is older than
``obstacle.stale_after_s`` the core emits ONE all-unknown OBSTACLE_DISTANCE
(every element UINT16_MAX) so both autopilots drop what they believed at
once, then stays silent until fresh depth arrives. Silence after that makes
ArduPilot report "proximity: no data" (visible to the pilot, instead of a
healthy-looking empty boundary) and makes PX4 stop; nothing stale is ever
re-sent as fresh.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
from concurrent.futures import TimeoutError as FuturesTimeout
from dataclasses import dataclass, field

import numpy as np

from . import geometry, messages
from .config import Config
from .fusion import ground_plane_camera
from .frame import Attitude, DepthFrame, Intrinsics, Mount, RangeSample, body_from_camera, down_in_camera, \
    level_from_body

from .motion_gate import MotionGate
from .messages import MAV_STATE_ACTIVE, MAV_STATE_CRITICAL, MAV_STATE_STANDBY  # noqa: F401 (re-export)

UINT16_MAX = 65535
RANGE_LOST_S = 0.5   # the autopilots' own rangefinder timeout
MAV_LANDED_STATE_ON_GROUND = 1
LANDED_FRESH_S = 3.0      # EXTENDED_SYS_STATE streams at 1 Hz: an older landed state is not believed
PAD_LASER_MAX_AGE_S = 0.2 # the laser's ground height is used only this fresh (relative to the frame)
PAD_BAND_MARGIN_M = 0.1   # the laser alone says "on the pad" with the camera this close to |band_low_m|
PAD_TOL_M = 0.05          # a pixel this close to the pad's ground plane (or under it) is ground ...
PAD_TOL_PER_M = 0.01      # ... plus this per metre of range: a 0.6-degree slope or attitude error
# Standing still on the ground (EXTENDED_SYS_STATE ON_GROUND) the pad's height is the median of the
# laser's last second: under 1 m a LIDAR-Lite sample is off by up to +-9 cm (sensors.md, its
# non-linearity; sitl/lidar.py), more than PAD_TOL_M, and one high sample would turn the ground
# ahead into an obstacle at 0.5-0.8 m, which ArduPilot's pre-arm check refuses.
PAD_MEDIAN_S = 1.0
PAD_MEDIAN_MIN_SAMPLES = 5


def pad_ground_mask(depth_m: np.ndarray, intrinsics: Intrinsics, mount: Mount, roll_rad: float,
                    pitch_rad: float, camera_height_m: float, min_depth_m: float) -> np.ndarray:
    """True on the pixels that are the level ground ``camera_height_m`` under the camera.

    Levelled height h and horizontal range r of each pixel (as companion.geometry computes them):
    ground when h <= -camera_height_m + PAD_TOL_M + PAD_TOL_PER_M * r. A "too close" pixel (-inf)
    is ground when its ray meets that plane (raised by PAD_TOL_M) nearer than ``min_depth_m``
    (optical-axis depth): the camera cannot see anything there but the ground. NaN and +inf pixels
    are never ground."""
    z = np.asarray(depth_m, dtype=np.float32)
    h, w = z.shape
    intr = intrinsics if (intrinsics.width, intrinsics.height) == (w, h) else intrinsics.scaled(w, h)
    r = (level_from_body(roll_rad, pitch_rad) @ body_from_camera(mount)).astype(np.float32)
    xn = ((np.arange(w, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx))[None, :]
    yn = ((np.arange(h, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy))[:, None]
    # the levelled ray per unit optical depth: (forward, right, down) = r @ (xn, yn, 1)
    fwd = r[0, 0] * xn + r[0, 1] * yn + r[0, 2]
    right = r[1, 0] * xn + r[1, 1] * yn + r[1, 2]
    down = r[2, 0] * xn + r[2, 1] * yn + r[2, 2]
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.isfinite(z)
        zf = np.where(finite, z, np.float32(0.0))
        height = -zf * down
        rng = zf * np.hypot(fwd, right)
        limit = np.float32(-camera_height_m + PAD_TOL_M) + np.float32(PAD_TOL_PER_M) * rng
        ground = finite & (zf > 0) & (height <= limit)
        # -inf ("nearer than the camera measures"): its ray meets the ground (raised by the tolerance,
        # as above) at depth (h - tol) / down; nearer than min_depth_m, -inf is that ground
        too_close = np.isneginf(z) & (down > 0) & (
            np.float32(camera_height_m - PAD_TOL_M) < np.float32(min_depth_m) * down)
    return ground | too_close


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
        self._landed: tuple[int, float] | None = None
        self._down_ranges: collections.deque = collections.deque(maxlen=256)   # (t_s, range_cm), valid, down
        self._gate = MotionGate() if cfg.obstacle.motion_gate else None
        self._gate_layout = None
        self.elements_held = 0                       # by the motion gate, over the run

    # --- what the autopilot tells ----------------------------------------------------
    def on_landed_state(self, landed_state: int, now_s: float) -> None:
        """EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE: 0 undefined, 1 on ground, 2 in air,
        3 takeoff, 4 landing) received at ``now_s``."""
        self._landed = (int(landed_state), now_s)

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
        unfused_depth = frame.depth_m
        if self.fusion is not None:
            fused = self.fusion.update(frame, range_sample, attitude, now_s)
            frame = fused.frame
            exclude = fused.ground_mask if self.cfg.fusion.ground_reject else None
            fusion_state, scale = fused.state, fused.scale
            acquiring = fused.reason.startswith("acquiring")
        pad_m = self.pad_height_m(range_sample, roll, pitch, frame.mount, capture_t_s)
        if pad_m is not None:        # on the pad: the ground the laser measures is no obstacle
            # judged on the depth before the fusion's scale: on the pad that scale comes from the laser
            # at 0.15 m, where a LIDAR-Lite reads centimetres long (sensors.md), and it would lift the
            # ground off the laser's own plane (a 0.39 m phantom that ArduPilot refuses to arm on)
            pad = pad_ground_mask(unfused_depth, frame.intrinsics, frame.mount, roll, pitch, pad_m,
                                  self.cfg.camera.min_depth_m)
            exclude = pad if exclude is None else (exclude | pad)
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
                camera_frame, fused, exclude is not None, roll, pitch, layout, pad_m))
        if self._gate is not None:
            if layout != self._gate_layout:          # new element bearings: the last frame says nothing
                self._gate.reset()
                self._gate_layout = layout
            g = self._gate.step(distances, layout.centres_deg(), layout.increment_deg,
                                self.cfg.obstacle.max_distance_cm, frame.t_s,
                                attitude.yaw_rad if attitude is not None else None,
                                attitude.speed_mps if attitude is not None else None)
            distances = g.distances_cm
            self.elements_held += int(g.held.sum())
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

    def pad_height_m(self, range_sample: RangeSample | None, roll: float, pitch: float, mount: Mount,
                     t_s: float) -> float | None:
        """The camera's height above the ground while the vehicle is on the pad (see the module doc),
        or None: in flight, without a fresh valid downward laser, or with ground rejection off."""
        if (not self.cfg.fusion.ground_reject or range_sample is None or not range_sample.valid
                or range_sample.orientation != 25 or self.cfg.rangefinder.orientation != "down"
                or abs(t_s - range_sample.t_s) > PAD_LASER_MAX_AGE_S):
            return None
        landed = (self._landed is not None and self._landed[0] == MAV_LANDED_STATE_ON_GROUND
                  and 0.0 <= t_s - self._landed[1] <= LANDED_FRESH_S)
        range_cm = float(range_sample.range_cm)
        if landed:                       # still on the ground: the median of the last second
            recent = [cm for ts, cm in self._down_ranges if t_s - PAD_MEDIAN_S <= ts <= t_s + PAD_LASER_MAX_AGE_S]
            if len(recent) >= PAD_MEDIAN_MIN_SAMPLES:
                range_cm = float(np.median(recent))
        r = self.cfg.rangefinder
        _, height_m = ground_plane_camera(range_cm / 100.0, roll, pitch,
                                          np.array([r.mount_x_m, r.mount_y_m, r.mount_z_m]), mount)
        if not height_m > 0.0:
            return None
        if landed or height_m < -self.cfg.obstacle.band_low_m + PAD_BAND_MARGIN_M:
            return height_m
        return None

    def _camera_distances(self, camera_frame: DepthFrame, fused, without_ground: bool, roll: float, pitch: float,
                          layout, pad_m: float | None = None) -> np.ndarray:
        """The distances of the camera's own depth, corrected and (``without_ground``: the enhanced depth's
        ground was taken out) with its own ground taken out, as the enhanced depth's were (the same frame,
        attitude and tables): what the sector guard compares against."""
        depth, exclude = camera_frame.depth_m, None
        if fused is not None:
            depth = fused.corrected(depth)
        if without_ground and fused is not None and self.cfg.fusion.ground_reject:
            exclude = self.fusion.ground_mask_for(camera_frame.depth_m)
        if pad_m is not None:        # on the uncorrected depth, as in on_frame
            pad = pad_ground_mask(camera_frame.depth_m, camera_frame.intrinsics, camera_frame.mount, roll, pitch, pad_m,
                                  self.cfg.camera.min_depth_m)
            exclude = pad if exclude is None else (exclude | pad)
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
        if sample.valid and sample.orientation == 25:
            self._down_ranges.append((sample.t_s, int(sample.range_cm)))
        if sample.orientation != 25 or self.cfg.rangefinder.source == "mavlink":
            return None  # forward: see above; mavlink: the autopilot has it already
        # ArduPilot applies a DISTANCE_SENSOR only when time_boot_ms changes: two samples in the
        # same millisecond (a source catching up) must still carry distinct, rising stamps.
        boot_ms = max(1, int(time_boot_ms), self._last_range_boot_ms + 1)
        self._last_range_boot_ms = boot_ms
        return messages.distance_sensor_kwargs(sample, boot_ms)
