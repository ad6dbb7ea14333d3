"""A register-level fake of a Garmin LIDAR-Lite (v3, v3HP, v4) behind an smbus2-like bus.

Faithful to the behaviour in ../shared/docs/sensors.md, so that a driver that works here has dealt
with what the real device does:

- writing ACQ_COMMAND (0x00) starts a measurement (v3: 0x04 with receiver bias correction, 0x03
  without; v3HP: any non-zero value; v4: 0x04); STATUS (0x01) bit 0 is set while busy; reading the
  distance while busy returns the *previous* value;
- distance in cm: v3/v3HP big-endian at 0x0f (high) / 0x10 (low), auto-increment only when the
  register pointer has bit 7 set (0x8f); v4 little-endian at 0x10 (low) / 0x11 (high), auto-increment;
- the v3 does not support a repeated START: in a combined write-then-read (``read_byte_data``,
  ``read_i2c_block_data``, an ``i2c_rdwr`` with a write and a read) the pointer write is lost and the
  read comes from wherever the pointer already was; v3HP and v4 handle it;
- writing 0x00 to 0x00 resets the device: registers return to their defaults and it does not answer
  for ``RESET_S`` (about 22 ms); the reset write itself NACKs (``reset_write_nacks``);
- a NACK is ``OSError(121)`` (EREMOTEIO), a bus fault ``OSError(5)`` (EIO);
- no return: the distance reads 1 cm (and v3 STATUS bit 3, signal invalid);
- failure modes to switch on: ``nack_next`` / ``bus_fault_next`` (next N transactions),
  ``nack_prob`` / ``bus_fault_prob``, ``stuck_zero`` (distance reads 0 until a reset clears it), ``busy_stuck``
  (busy never clears until a reset), ``spike_prob`` with ``spike_cm``, ``invalid_high_next`` (next N
  results have the high byte's top bit set), ``unplugged`` (nothing answers).

The true range comes from ``range_m_fn(t_s) -> metres | None`` (None or inf: no return), so the
simulator can plug in its beam. Time comes from ``clock()``; when the clock has ``advance(dt)`` (like
``SimClock``) every transaction advances it by its duration on a 400 kHz bus, so busy polling ends.
"""

from __future__ import annotations

import ctypes
import math
from typing import Callable

import numpy as np

EREMOTEIO = 121
EIO = 5
RESET_S = 0.022
BUS_HZ = 400_000.0

MODEL_SPECS = {
    #        little-endian, dist low reg, dist high reg, max range cm, measure time s (bias, fast)
    "v3": dict(little=False, lo=0x10, hi=0x0f, max_cm=4000, t_bias=0.0040, t_fast=0.0020, repeated_start=False),
    "v3hp": dict(little=False, lo=0x10, hi=0x0f, max_cm=4000, t_bias=0.0010, t_fast=0.0010, repeated_start=True),
    "v4": dict(little=True, lo=0x10, hi=0x11, max_cm=1000, t_bias=0.0020, t_fast=0.0020, repeated_start=True),
}
# Power-on values of the registers a driver configures (v3 manual defaults).
DEFAULTS = {0x02: 0x80, 0x04: 0x08, 0x1c: 0x00}


class SimClock:
    """A manual monotonic clock: ``clock()`` reads it, ``sleep``/``advance`` move it forward."""

    def __init__(self, t0_s: float = 100.0):
        self.t_s = t0_s

    def __call__(self) -> float:
        return self.t_s

    def advance(self, dt_s: float) -> None:
        self.t_s += max(0.0, dt_s)

    def sleep(self, dt_s: float) -> None:
        self.advance(dt_s)


class FakeLidarLite:
    """One LIDAR-Lite's registers and timing. Talk to it through ``FakeSMBus``."""

    def __init__(self, model: str = "v3", range_m_fn: Callable[[float], float | None] = lambda t: 2.0,
                 clock: Callable[[], float] | None = None, noise_cm: float = 0.0, seed: int = 0):
        if model not in MODEL_SPECS:
            raise ValueError(f"fake LIDAR-Lite model {model!r}: one of {', '.join(MODEL_SPECS)}")
        self.model, self.spec = model, MODEL_SPECS[model]
        self.range_m_fn = range_m_fn
        self.clock = clock or SimClock()
        self.noise_cm = noise_cm
        self.rng = np.random.default_rng(seed)
        # failure switches
        self.nack_next = 0
        self.bus_fault_next = 0
        self.nack_prob = 0.0
        self.bus_fault_prob = 0.0
        self.stuck_zero = False
        self.busy_stuck = False
        self.spike_prob = 0.0
        self.spike_cm = 3000
        self.invalid_high_next = 0
        self.unplugged = False
        self.reset_write_nacks = True
        # bookkeeping a test can look at
        self.commands: list[int] = []
        self.resets = 0
        self.combined_transactions = 0
        self.writes: list[tuple[int, int]] = []
        self._power_on()

    def _power_on(self) -> None:
        self.regs = bytearray(256)
        for reg, val in DEFAULTS.items():
            self.regs[reg] = val
        self.pointer = 0
        self.busy_until: float | None = None
        self.pending_cm: int | None = None
        self.unavailable_until = -math.inf

    # --- what the bus calls --------------------------------------------------------------
    def _now(self) -> float:
        return self.clock()

    def _check_answer(self) -> None:
        """Raise the OSError of a transaction that fails before the device takes it."""
        if self.unplugged or self._now() < self.unavailable_until:
            raise OSError(EREMOTEIO, "Remote I/O error")
        if self.bus_fault_next > 0:
            self.bus_fault_next -= 1
            raise OSError(EIO, "Input/output error")
        if self.nack_next > 0:
            self.nack_next -= 1
            raise OSError(EREMOTEIO, "Remote I/O error")
        if self.bus_fault_prob and self.rng.random() < self.bus_fault_prob:
            raise OSError(EIO, "Input/output error")
        if self.nack_prob and self.rng.random() < self.nack_prob:
            raise OSError(EREMOTEIO, "Remote I/O error")

    def _settle(self) -> None:
        """Latch a finished measurement into the distance registers."""
        if self.busy_until is not None and self._now() >= self.busy_until and not self.busy_stuck:
            self._latch(self.pending_cm)
            self.busy_until, self.pending_cm = None, None

    def _latch(self, cm: int) -> None:
        s = self.spec
        hi, lo = (cm >> 8) & 0xFF, cm & 0xFF
        if self.invalid_high_next > 0:
            self.invalid_high_next -= 1
            hi |= 0x80
        self.regs[s["hi"]], self.regs[s["lo"]] = hi, lo

    def _measure(self, bias: bool) -> None:
        t = self._now()
        r = self.range_m_fn(t)
        no_return = r is None or not math.isfinite(r) or r * 100.0 > self.spec["max_cm"] * 1.05
        if self.stuck_zero:
            cm = 0
        elif no_return:
            cm = 1
        else:
            cm = int(round(r * 100.0 + (self.rng.normal(0.0, self.noise_cm) if self.noise_cm else 0.0)))
            if self.spike_prob and self.rng.random() < self.spike_prob:
                cm = self.spike_cm
            cm = max(2, min(cm, 0x7FFF))
        status = 0x01
        if self.model == "v3" and no_return:
            status |= 0x08                      # signal not valid
        self.regs[0x01] = status
        self.regs[0x0e] = 0 if no_return else max(1, min(255, int(2500 / max(r, 0.1))))
        self.pending_cm = cm
        self.busy_until = t + (self.spec["t_bias"] if bias else self.spec["t_fast"])

    def _status(self) -> int:
        busy = self.busy_until is not None and (self.busy_stuck or self._now() < self.busy_until)
        return (self.regs[0x01] & ~0x01) | (0x01 if busy else 0x00)

    def write(self, data: bytes) -> None:
        """One write transaction: register pointer, then data bytes (auto-incrementing)."""
        self._check_answer()
        self._settle()
        if not data:
            return
        self.pointer = data[0]
        for i, val in enumerate(data[1:]):
            reg = (self.pointer & 0x7F) + i
            self.writes.append((reg, val))
            if reg == 0x00:
                if val == 0x00:
                    self.resets += 1
                    self.stuck_zero = False         # what PX4's reset after 20 zeros relies on
                    self._power_on()
                    self.unavailable_until = self._now() + RESET_S
                    if self.reset_write_nacks:
                        raise OSError(EREMOTEIO, "Remote I/O error")
                    return
                self.commands.append(val)
                if self.model == "v3" and val not in (0x03, 0x04):
                    continue                    # not an acquisition command on the v3
                if self.model == "v4" and val != 0x04:
                    continue
                self._measure(bias=(val == 0x04))
            else:
                self.regs[reg] = val

    def read(self, n: int) -> bytes:
        """One read transaction of ``n`` bytes from the current pointer."""
        self._check_answer()
        self._settle()
        out = bytearray()
        base = self.pointer & 0x7F
        inc = self.spec["little"] or (self.pointer & 0x80)
        for i in range(n):
            reg = base + i if inc else base
            out.append(self._status() if reg == 0x01 else self.regs[reg & 0xFF])
        return bytes(out)

    def combined(self, wdata: bytes, n: int) -> bytes:
        """Write then read joined by a repeated START."""
        self.combined_transactions += 1
        if not self.spec["repeated_start"]:
            # v3: the pointer write is lost; the read comes from the old pointer.
            self._check_answer()
            return self.read(n)
        self.write(wdata)
        return self.read(n)


class FakeSMBus:
    """The part of ``smbus2.SMBus`` a LIDAR-Lite driver uses, wired to fake devices by address."""

    def __init__(self, devices: dict[int, FakeLidarLite] | FakeLidarLite, bus: int = 8):
        self.devices = devices if isinstance(devices, dict) else {0x62: devices}
        self.bus = bus
        self.closed = False
        self.transactions = 0

    def _dev(self, addr: int, nbytes: int) -> FakeLidarLite:
        if self.closed:
            raise OSError(EIO, "bus closed")
        self.transactions += 1
        dev = self.devices.get(addr)
        clock = dev.clock if dev is not None else next(iter(self.devices.values())).clock
        advance = getattr(clock, "advance", None)
        if advance is not None:             # address + bytes, 9 bits each, at 400 kHz
            advance((1 + nbytes) * 9 / BUS_HZ + 20e-6)
        if dev is None:
            raise OSError(EREMOTEIO, "Remote I/O error")
        return dev

    # plain transactions
    def write_byte(self, addr: int, value: int) -> None:
        self._dev(addr, 1).write(bytes([value]))

    def read_byte(self, addr: int) -> int:
        return self._dev(addr, 1).read(1)[0]

    def write_byte_data(self, addr: int, reg: int, value: int) -> None:
        self._dev(addr, 2).write(bytes([reg, value]))

    def write_i2c_block_data(self, addr: int, reg: int, data: list[int]) -> None:
        self._dev(addr, 1 + len(data)).write(bytes([reg, *data]))

    # combined (repeated START) transactions
    def read_byte_data(self, addr: int, reg: int) -> int:
        return self._dev(addr, 2).combined(bytes([reg]), 1)[0]

    def read_i2c_block_data(self, addr: int, reg: int, length: int) -> list[int]:
        return list(self._dev(addr, 1 + length).combined(bytes([reg]), length))

    def i2c_rdwr(self, *msgs) -> None:
        """smbus2 ``i2c_msg`` list; messages in one call are joined by repeated STARTs."""
        i = 0
        while i < len(msgs):
            m = msgs[i]
            dev = self._dev(m.addr, m.len)
            if m.flags & 0x0001:                     # I2C_M_RD
                _fill(m, dev.read(m.len))
                i += 1
            elif i + 1 < len(msgs) and msgs[i + 1].flags & 0x0001:
                rd = msgs[i + 1]
                _fill(rd, dev.combined(bytes(m), rd.len))
                i += 2
            else:
                dev.write(bytes(m))
                i += 1

    def close(self) -> None:
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _fill(msg, data: bytes) -> None:
    ctypes.memmove(msg.buf, data, len(data))


__all__ = ["FakeLidarLite", "FakeSMBus", "SimClock", "MODEL_SPECS", "RESET_S", "EREMOTEIO", "EIO"]
