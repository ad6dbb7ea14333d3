"""Garmin LIDAR-Lite v3 / v3HP / v4 over I2C (smbus2): a pure decoding core and a thin bus shell.

Per model (see ../shared/docs/sensors.md):
- v3:   measure with 0x04 (receiver bias correction) once every ``BIAS_EVERY`` readings, 0x03 otherwise;
        distance big-endian from 0x8f (0x0f high, 0x10 low, bit 7 = auto-increment); signal strength
        0x0e; no repeated START, so every register read is a pointer *write* transaction followed by a
        separate *read* transaction;
- v3HP: any non-zero command (0x04 used); the same registers;
- v4:   0x04; distance little-endian from 0x10 (low) / 0x11 (high); no signal strength read (0 = unknown).

The shell uses separate transactions on every model (safe everywhere), polls STATUS bit 0 with a
timeout, retries errno 121 (NACK) / 5 (bus fault) / 6 a bounded number of times, then resets the device
(0x00 = 0x00, ~22 ms) and re-applies the configuration; a run of ``STUCK_ZEROS`` zero readings (as PX4)
also resets it. 1 cm means no return; a high byte with its top bit set is invalid; one-sample jumps of
``JUMP_CM`` or more are dropped once (as ArduPilot), so a real step is accepted on the next reading.
"""

from __future__ import annotations

import errno
import time
from dataclasses import dataclass

from ..config import RangefinderConfig
from ..errors import SourceError, SourceUnavailable
from ..frame import RangeSample

BIAS_EVERY = 100
STUCK_ZEROS = 20
JUMP_CM = 100
RETRIES = 3                 # failed transactions in a row before a reset
MAX_RESETS = 3              # resets in a row without a good reading before giving up
RESET_WAIT_S = 0.025
BUSY_TIMEOUT_S = 0.02
POLL_S = 0.0005
TRANSIENT_ERRNOS = (errno.EREMOTEIO, errno.EIO, errno.ENXIO, errno.ETIMEDOUT, errno.EAGAIN)

REG_COMMAND, REG_STATUS, REG_SIGNAL = 0x00, 0x01, 0x0e


@dataclass(frozen=True)
class ModelSpec:
    bias_cmd: int
    fast_cmd: int
    dist_reg: int              # pointer written before the 2-byte distance read
    little_endian: bool
    signal_reg: int | None
    max_cm: int
    config: tuple[tuple[int, int], ...]   # (register, value) written after power-up / reset


MODELS = {
    # v3 "balanced" defaults: SIG_COUNT_VAL 0x80, ACQ_CONFIG 0x08, THRESHOLD_BYPASS 0x00 (auto)
    "v3": ModelSpec(0x04, 0x03, 0x8f, False, REG_SIGNAL, 4000, ((0x02, 0x80), (0x04, 0x08), (0x1c, 0x00))),
    "v3hp": ModelSpec(0x04, 0x04, 0x8f, False, REG_SIGNAL, 4000, ((0x02, 0x80), (0x04, 0x08), (0x1c, 0x00))),
    "v4": ModelSpec(0x04, 0x04, 0x10, True, None, 1000, ()),
}


@dataclass(frozen=True)
class Reading:
    """One decoded measurement. ``kind``: ok | no_return | out_of_range | zero | invalid | jump."""

    kind: str
    range_cm: int | None
    signal_quality: int


class LidarLiteCore:
    """Pure state of the driver: which command next, how to decode, when to reset. No I/O."""

    def __init__(self, model: str, min_cm: int, max_cm: int):
        if model not in MODELS:
            raise SourceError(f"LIDAR-Lite model {model!r}: must be one of {', '.join(MODELS)}")
        self.spec = MODELS[model]
        self.model = model
        self.min_cm, self.max_cm = min_cm, min(max_cm, self.spec.max_cm)
        self.count = 0
        self.zeros = 0
        self.last_cm: int | None = None

    def next_command(self) -> int:
        cmd = self.spec.bias_cmd if self.count % BIAS_EVERY == 0 else self.spec.fast_cmd
        self.count += 1
        return cmd

    @property
    def needs_reset(self) -> bool:
        return self.zeros >= STUCK_ZEROS

    def after_reset(self) -> None:
        self.count, self.zeros, self.last_cm = 0, 0, None

    def decode(self, raw: bytes, signal: int | None = None) -> Reading:
        """Two distance bytes as read (model byte order) and the signal strength byte, if read."""
        lo, hi = (raw[0], raw[1]) if self.spec.little_endian else (raw[1], raw[0])
        if hi & 0x80:
            return Reading("invalid", None, 1)
        cm = (hi << 8) | lo
        if cm == 0:
            self.zeros += 1
            return Reading("zero", None, 1)
        self.zeros = 0
        if cm == 1:
            return Reading("no_return", None, 1)
        last, self.last_cm = self.last_cm, cm
        if last is not None and abs(cm - last) >= JUMP_CM:
            return Reading("jump", None, 1)
        quality = 0 if signal is None else max(2, min(100, round(2 + 98 * signal / 255)))
        if not self.min_cm <= cm <= self.max_cm:
            return Reading("out_of_range", cm, quality)
        return Reading("ok", cm, quality)


def _transient(exc: OSError) -> bool:
    return exc.errno in TRANSIENT_ERRNOS or isinstance(exc, TimeoutError)


class LidarLiteSource:
    """Range source: ``open()``, ``read(timeout_s) -> RangeSample | None``, ``close()``.

    ``bus``: an smbus2.SMBus-like object (tests pass ``sitl.fake_smbus.FakeSMBus``); None opens
    ``/dev/i2c-<cfg.i2c_bus>``. ``sleep`` is used for pacing and waits (a SimClock's in tests).
    """

    name = "lidarlite"
    forward_to_autopilot = True          # we drive the sensor: DISTANCE_SENSOR goes to the autopilot

    def __init__(self, cfg: RangefinderConfig, clock=time.monotonic, bus=None, sleep=time.sleep):
        self.cfg = cfg
        self.clock, self.sleep = clock, sleep
        self.bus = bus
        self._own_bus = bus is None
        self.core = LidarLiteCore(cfg.model, cfg.min_cm, cfg.max_cm)
        self.addr = cfg.i2c_address
        self.period_s = 1.0 / cfg.rate_hz
        self._next_t: float | None = None
        self._trigger_t = 0.0
        self._opened = False
        self.stats = {"readings": 0, "errors": 0, "resets": 0, "no_return": 0, "invalid": 0, "jumps": 0,
                      "zeros": 0, "busy_timeouts": 0}
        self._where = f"LIDAR-Lite {cfg.model} on I2C bus {cfg.i2c_bus} address 0x{cfg.i2c_address:02x}"

    # --- lifecycle --------------------------------------------------------------------------
    def open(self) -> None:
        if self.bus is None:
            try:
                import smbus2
            except ImportError as exc:     # pragma: no cover - smbus2 is a dependency
                raise SourceUnavailable("smbus2 is not installed: pip install smbus2") from exc
            try:
                self.bus = smbus2.SMBus(self.cfg.i2c_bus)
            except FileNotFoundError as exc:
                raise SourceUnavailable(f"{self._where}: /dev/i2c-{self.cfg.i2c_bus} does not exist (is the "
                                        f"bus enabled? rangefinder.i2c_bus)") from exc
            except PermissionError as exc:
                raise SourceError(f"{self._where}: no permission on /dev/i2c-{self.cfg.i2c_bus} (add the "
                                  f"user to the i2c group)") from exc
            except OSError as exc:
                raise SourceError(f"{self._where}: cannot open the bus: {exc.strerror}") from exc
        try:
            self._with_retries(self._configure)
        except OSError as exc:
            raise SourceError(f"{self._where}: no answer ({_describe(exc)}); check wiring, power and "
                              f"rangefinder.i2c_address") from exc
        self._opened = True

    def close(self) -> None:
        self._opened = False
        if self.bus is not None and self._own_bus:
            try:
                self.bus.close()
            except OSError:
                pass
        if self._own_bus:
            self.bus = None

    # --- bus transactions (separate write and read: no repeated START) -----------------------
    def _write(self, reg: int, value: int) -> None:
        self.bus.write_byte_data(self.addr, reg, value)

    def _read(self, reg: int, n: int) -> bytes:
        self.bus.write_byte(self.addr, reg)
        if n == 1:
            return bytes([self.bus.read_byte(self.addr)])
        from smbus2 import i2c_msg
        msg = i2c_msg.read(self.addr, n)
        self.bus.i2c_rdwr(msg)
        return bytes(msg)

    def _configure(self) -> None:
        for reg, value in self.core.spec.config:
            self._write(reg, value)
        self._read(REG_STATUS, 1)          # proves the device answers

    def _reset(self) -> None:
        """0x00 = 0x00; the write often NACKs as the device goes down, so that NACK is expected."""
        self.stats["resets"] += 1
        try:
            self._write(REG_COMMAND, 0x00)
        except OSError as exc:
            if not _transient(exc):
                raise
        self.sleep(RESET_WAIT_S)
        self.core.after_reset()
        self._configure()

    def _with_retries(self, op):
        last: OSError | None = None
        for attempt in range(RETRIES):
            try:
                return op()
            except OSError as exc:
                if not _transient(exc):
                    raise
                last = exc
                self.stats["errors"] += 1
                self.sleep(POLL_S)
        raise last

    # --- one measurement --------------------------------------------------------------------
    def _measure(self) -> tuple[Reading, float]:
        self._trigger_t = self.clock()
        self._write(REG_COMMAND, self.core.next_command())
        deadline = self.clock() + BUSY_TIMEOUT_S
        self.bus.write_byte(self.addr, REG_STATUS)
        while self.bus.read_byte(self.addr) & 0x01:     # the pointer stays on STATUS while polling
            if self.clock() > deadline:
                self.stats["busy_timeouts"] += 1
                raise TimeoutError(errno.ETIMEDOUT, "busy flag did not clear")
            self.sleep(POLL_S)
        t_s = self.clock()
        raw = self._read(self.core.spec.dist_reg, 2)
        signal = self._read(self.core.spec.signal_reg, 1)[0] if self.core.spec.signal_reg is not None else None
        return self.core.decode(raw, signal), t_s

    def read(self, timeout_s: float) -> RangeSample | None:
        """The next reading at ``rangefinder.rate_hz``; None when none came within ``timeout_s``.

        Raises SourceError when the device stays silent through ``MAX_RESETS`` resets.
        """
        if not self._opened:
            raise SourceError(f"{self._where}: read() before open()")
        deadline = self.clock() + timeout_s
        if self._next_t is not None:
            wait = self._next_t - self.clock()
            if wait > 0:
                if self.clock() + wait > deadline:
                    self.sleep(max(0.0, deadline - self.clock()))
                    return None
                self.sleep(wait)
        failures, resets = 0, 0
        while True:
            try:
                reading, t_s = self._measure()
            except OSError as exc:
                if not _transient(exc):
                    raise SourceError(f"{self._where}: {_describe(exc)}") from exc
                self.stats["errors"] += 1
                failures += 1
                if failures >= RETRIES:
                    failures = 0
                    resets += 1
                    if resets > MAX_RESETS:
                        raise SourceError(f"{self._where}: not responding after {MAX_RESETS} resets "
                                          f"({_describe(exc)})") from exc
                    try:
                        self._reset()
                    except OSError:
                        pass            # counted; the next loop tries again or gives up
            else:
                # Cadence from the trigger, so the measurement time does not stretch the period.
                self._next_t = self._trigger_t + self.period_s
                sample = self._sample(reading, t_s)
                if self.core.needs_reset:
                    try:
                        self._reset()
                    except OSError:
                        pass
                if sample is not None:
                    return sample
            if self.clock() >= deadline:
                return None

    def _sample(self, reading: Reading, t_s: float) -> RangeSample | None:
        kind = reading.kind
        if kind in ("zero", "invalid", "jump"):
            self.stats[{"zero": "zeros", "invalid": "invalid", "jump": "jumps"}[kind]] += 1
            return None
        self.stats["readings"] += 1
        if kind == "no_return":
            self.stats["no_return"] += 1
        cm = reading.range_cm
        # Datasheet accuracy: +-2.5 cm under 5 m, +-10 cm beyond (as a variance in cm^2).
        cov = 255 if cm is None else (7 if cm < 500 else 100)
        return RangeSample(t_s, cm, self.core.min_cm, self.core.max_cm,
                           orientation=25 if self.cfg.orientation == "down" else 0,
                           signal_quality=reading.signal_quality, sensor_id=self.cfg.sensor_id,
                           covariance_cm2=cov, source="lidarlite")


def _describe(exc: OSError) -> str:
    if exc.errno == errno.EREMOTEIO:
        return "errno 121, the device did not acknowledge (NACK)"
    if exc.errno == errno.EIO:
        return "errno 5, I2C bus fault"
    if isinstance(exc, TimeoutError):
        return "busy flag never cleared"
    return f"errno {exc.errno}, {exc.strerror}"


__all__ = ["LidarLiteSource", "LidarLiteCore", "Reading", "MODELS", "BIAS_EVERY", "STUCK_ZEROS", "JUMP_CM"]
