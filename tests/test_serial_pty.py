"""The serial path: the link on one end of a pseudo-terminal pair as DEVICE,BAUD,
a pymavlink encoder/decoder on the other (master) end."""

from __future__ import annotations

import os
import select
import time

import pytest

from companion.config import LinkConfig
from companion.link import MavlinkLink, new_mav
from tests.conftest import wait_for

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs POSIX pseudo-terminals")


class Master:
    """The autopilot's end of the pty: raw bytes in and out, real MAVLink 2."""

    def __init__(self):
        self.fd, slave = os.openpty()
        self.slave_name = os.ttyname(slave)
        os.close(slave)          # the link opens the slave itself, by name
        os.set_blocking(self.fd, False)
        self.mav = new_mav(1, 1)
        self.parser = new_mav(0, 0)
        self.got = []

    def send(self, name, **kw):
        os.write(self.fd, bytes(getattr(self.mav, name + "_encode")(**kw).pack(self.mav)))

    def heartbeat(self):
        self.send("heartbeat", type=2, autopilot=3, base_mode=0, custom_mode=0, system_status=3)

    def pump(self, timeout_s, until):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not until():
            r, _, _ = select.select([self.fd], [], [], 0.05)
            if not r:
                continue
            try:
                data = os.read(self.fd, 4096)
            except OSError:      # EIO while the slave is not open
                time.sleep(0.05)
                continue
            self.got += [(m, data) for m in self.parser.parse_buffer(data) or []]
        return until()

    def of(self, mtype):
        return [m for m, _ in self.got if m.get_type() == mtype]

    def close(self):
        os.close(self.fd)


def obstacle_kwargs(t_us):
    d = [65535] * 72
    d[0], d[1], d[71] = 250, 2001, 30
    return dict(time_usec=t_us, sensor_type=4, distances=d, increment=5, min_distance=30, max_distance=2000,
                increment_f=5.0, angle_offset=0.0, frame=12)


def test_heartbeats_and_obstacle_distance_both_ways_over_a_pty():
    m = Master()
    link = MavlinkLink(LinkConfig(url=f"{m.slave_name},921600")).open()
    got = []
    link.on_message("OBSTACLE_DISTANCE", lambda msg, t_s: got.append(msg))
    try:
        # serial: nothing is sent before the autopilot has been heard (no guessing the sysid)
        time.sleep(0.3)
        assert not m.pump(0.2, lambda: bool(m.got))
        m.heartbeat()
        assert wait_for(lambda: link.status().alive)
        assert link.status().autopilot == "ardupilot" and link.status().target_sysid == 1
        # companion -> autopilot: heartbeat and OBSTACLE_DISTANCE, MAVLink 2, extension fields intact
        kw = obstacle_kwargs(123456789)
        assert link.send("OBSTACLE_DISTANCE", **kw)
        assert m.pump(3.0, lambda: m.of("HEARTBEAT") and m.of("OBSTACLE_DISTANCE"))
        od = m.of("OBSTACLE_DISTANCE")[0]
        assert list(od.distances) == kw["distances"]
        assert (od.increment_f, od.angle_offset, od.frame, od.time_usec) == (5.0, 0.0, 12, 123456789)
        hb = m.of("HEARTBEAT")[0]
        assert (hb.type, hb.autopilot, hb.get_srcSystem(), hb.get_srcComponent()) == (18, 8, 1, 196)
        assert all(raw[0] == 0xFD for _, raw in m.got)
        # autopilot -> companion: OBSTACLE_DISTANCE (e.g. relayed from another sensor) decodes whole
        m.send("obstacle_distance", **obstacle_kwargs(42))
        assert wait_for(lambda: bool(got))
        assert got[0].time_usec == 42 and list(got[0].distances) == kw["distances"]
        assert link.status().rx_errors == 0
    finally:
        link.close()
        m.close()


def test_serial_port_lost_and_back_is_reopened(tmp_path):
    """The port disappears (USB unplugged / autopilot reset) and comes back under the same name."""
    dev = tmp_path / "ttyAUTOPILOT"
    m1 = Master()
    os.symlink(m1.slave_name, dev)
    link = MavlinkLink(LinkConfig(url=f"{dev},921600", link_timeout_s=1.0)).open()
    m2 = None
    try:
        m1.heartbeat()
        assert wait_for(lambda: link.status().alive)
        m1.close()                                   # hang up: reads on the slave fail
        assert wait_for(lambda: link.status().port_errors >= 1)
        # a send while the port is gone is counted, not raised
        link.send("HEARTBEAT", type=18, autopilot=8, base_mode=0, custom_mode=0, system_status=5)
        m2 = Master()                                # the device returns, same path
        dev.unlink()
        os.symlink(m2.slave_name, dev)
        assert wait_for(lambda: link.status().reconnects >= 1, 8.0)
        before = link.status().autopilot_heartbeats
        m2.heartbeat()
        assert wait_for(lambda: link.status().autopilot_heartbeats > before)
        assert m2.pump(3.0, lambda: bool(m2.of("HEARTBEAT")))
        assert all(t.is_alive() for t in link._threads)
    finally:
        link.close()
        if m2 is not None:
            m2.close()
