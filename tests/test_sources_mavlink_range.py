"""Rangefinder on the Pixhawk: DISTANCE_SENSOR read through the real link from the fake autopilot (UDP)."""

from __future__ import annotations

import socket
import time

import pytest

from companion.config import LinkConfig, RangefinderConfig
from companion.errors import SourceError
from companion.link import MavlinkLink
from companion.sources.mavlink_range import MavlinkRangeSource
from sitl.fake_autopilot import FakeAutopilot


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def laser_cm(t_s: float):
    return None if 0.6 < (t_s % 1.0) < 0.7 else 180 + int(10 * t_s)


@pytest.fixture
def pair():
    port = free_udp_port()
    fake = FakeAutopilot(f"udpin:127.0.0.1:{port}", flavour="ardupilot", sysid=3, rangefinder=laser_cm,
                         rangefinder_hz=40.0, echo_hz=10.0).start()
    link = MavlinkLink(LinkConfig(url=f"udpout:127.0.0.1:{port}")).open()
    yield fake, link
    link.close()
    fake.stop()


def test_reads_the_autopilots_distance_sensor_and_never_sends_one(pair):
    fake, link = pair
    src = MavlinkRangeSource(link, RangefinderConfig(source="mavlink", rate_hz=40.0))
    src.open()
    samples, end = [], time.monotonic() + 3.0
    while time.monotonic() < end and len(samples) < 60:
        s = src.read(0.5)
        if s is not None:
            samples.append(s)
    assert len(samples) >= 40
    assert all(s.source == "mavlink" and s.orientation == 25 and s.sensor_id == 1 for s in samples)
    valid = [s for s in samples if s.range_cm is not None]
    assert valid and all(180 <= s.range_cm <= 230 and s.valid for s in valid)
    assert [s.t_s for s in samples] == sorted(s.t_s for s in samples)
    # asked for the stream with MAV_CMD_SET_MESSAGE_INTERVAL (511) for message 132
    cmds = [m for _, m in fake.messages("COMMAND_LONG") if m.command == 511]
    assert any(int(m.param1) == 132 and m.param2 == pytest.approx(1e6 / 40.0) for m in cmds)
    assert fake.count("DISTANCE_SENSOR") == 0                  # never echoed back to the autopilot
    assert src.forward_to_autopilot is False
    src.close()
    with pytest.raises(SourceError, match="before open"):
        src.read(0.1)


def obstacle_ahead_kwargs(t_us: int) -> dict:
    """An ArduPilot-layout OBSTACLE_DISTANCE with a wall 3 m straight ahead, free elsewhere."""
    inc = 87.0 / 72
    return dict(time_usec=t_us, sensor_type=4, distances=[300] * 72, increment=1, min_distance=30,
                max_distance=2000, increment_f=inc, angle_offset=-43.5 + inc / 2, frame=12)


def test_forward_orientation_ignores_the_proximity_echo(pair):
    fake, link = pair
    src = MavlinkRangeSource(link, RangefinderConfig(source="mavlink", orientation="forward"))
    src.open()
    assert link.wait_connected(3.0)
    got, end = [], time.monotonic() + 2.0
    while time.monotonic() < end:
        link.send("OBSTACLE_DISTANCE", **obstacle_ahead_kwargs(int(time.monotonic() * 1e6)))
        s = src.read(0.05)
        if s is not None:
            got.append(s)
    # ArduPilot echoed our obstacle as DISTANCE_SENSOR orientation 0 (id 10): not a forward laser.
    assert src.ignored > 0
    assert got == []


def test_needs_a_link():
    with pytest.raises(SourceError, match="needs the MAVLink link"):
        MavlinkRangeSource(None, RangefinderConfig(source="mavlink")).open()
