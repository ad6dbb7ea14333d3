"""The MAVLink link against a hand-driven peer on a real UDP socket (127.0.0.1)."""

from __future__ import annotations

import math
import os
import socket
import threading
import time

import pytest

from companion.config import LinkConfig
from companion.errors import LinkError
from companion.link import MavlinkLink, new_mav, parse_url
from tests.conftest import wait_for


class Peer:
    """A bare MAVLink endpoint on a UDP socket: what a test writes, the link reads."""

    def __init__(self, sysid=1, compid=1):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.mav = new_mav(sysid, compid)
        self.parser = new_mav(0, 0)
        self.addr = None
        self.got: list = []      # (monotonic receive time, msg, raw datagram)

    def send(self, name, sysid=None, compid=None, **kw):
        if sysid is not None:
            self.mav.srcSystem = sysid
        if compid is not None:
            self.mav.srcComponent = compid
        msg = getattr(self.mav, name + "_encode")(**kw)
        self.sock.sendto(bytes(msg.pack(self.mav)), self.addr)

    def pump(self, duration_s, until=None):
        """Receive for up to duration_s (or until until() is true)."""
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            try:
                data, addr = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            self.addr = addr
            for m in self.parser.parse_buffer(data) or []:
                self.got.append((time.monotonic(), m, data))
            if until is not None and until():
                return True
        return until() if until is not None else True

    def of(self, mtype):
        return [m for _, m, _ in self.got if m.get_type() == mtype]

    def close(self):
        self.sock.close()


@pytest.fixture
def peer():
    p = Peer()
    yield p
    p.close()


def heartbeat(p, sysid=1, compid=1, type=2, autopilot=3):
    p.send("heartbeat", sysid=sysid, compid=compid, type=type, autopilot=autopilot, base_mode=0, custom_mode=0,
           system_status=3)


def open_link(peer, **cfg):
    link = MavlinkLink(LinkConfig(url=f"udpout:127.0.0.1:{peer.port}", **cfg)).open()
    assert peer.pump(2.0, until=lambda: peer.addr is not None), "the link never spoke first on udpout"
    return link


# -- connection strings --------------------------------------------------------------

def test_parse_url_accepts_the_pymavlink_forms():
    assert parse_url("/dev/ttyTHS0,921600") == ("serial", "/dev/ttyTHS0", 921600)
    assert parse_url("/dev/ttyACM0") == ("serial", "/dev/ttyACM0", 115200)
    assert parse_url("udpout:10.0.0.2:14550") == ("udpout", "10.0.0.2", 14550)
    assert parse_url("udpin:0.0.0.0:14540") == ("udpin", "0.0.0.0", 14540)
    assert parse_url("tcp:127.0.0.1:5760") == ("tcp", "127.0.0.1", 5760)


@pytest.mark.parametrize("bad, hint", [("/dev/ttyTHS0:921600", "comma"), ("udpin:14550", "HOST:PORT"),
                                       ("udpout:host:99999", "HOST:PORT"), ("/dev/ttyS0,fast", "baud"),
                                       ("serial:/dev/ttyS0", "not understood")])
def test_parse_url_refuses_with_a_clear_message(bad, hint):
    with pytest.raises(LinkError, match=hint) as e:
        parse_url(bad)
    assert bad in str(e.value)


def test_open_names_the_port_that_cannot_be_opened(tmp_path):
    missing = tmp_path / "ttyNOPE"
    link = MavlinkLink(LinkConfig(url=f"{missing},57600"))
    with pytest.raises(LinkError, match="ttyNOPE"):
        link.open()
    retrying = MavlinkLink(LinkConfig(url=f"{missing},57600")).open(retry=True)
    try:
        time.sleep(0.3)
        st = retrying.status()
        assert not st.connected and st.reconnects == 0 and "ttyNOPE" in st.last_error
    finally:
        retrying.close()


def test_mavlink2_is_forced_for_the_whole_process():
    assert os.environ["MAVLINK20"] == "1"
    from pymavlink import mavutil
    assert mavutil.mavlink.WIRE_PROTOCOL_VERSION == "2.0"


# -- identity, heartbeat --------------------------------------------------------------

def test_learns_sysid_from_the_autopilot_heartbeat_and_ignores_others(peer):
    with open_link(peer) as link:
        # before anything is heard: only a provisional heartbeat, everything else held back
        assert link.send("OBSTACLE_DISTANCE", time_usec=1, sensor_type=4, distances=[65535] * 72, increment=5,
                         min_distance=30, max_distance=2000, increment_f=5.0, angle_offset=0.0, frame=12) is False
        assert link.status().tx_no_target == 1
        heartbeat(peer, sysid=255, compid=190, type=6, autopilot=8)     # a GCS
        heartbeat(peer, sysid=4, compid=196, type=18, autopilot=8)     # another companion
        heartbeat(peer, sysid=5, compid=154, type=26, autopilot=3)     # a gimbal-ish component, not compid 1
        time.sleep(0.3)
        st = link.status()
        assert st.target_sysid == 0 and not st.alive and st.autopilot is None
        heartbeat(peer, sysid=7, compid=1, type=2, autopilot=12)
        assert link.wait_connected(2.0)
        st = link.status()
        assert (st.target_sysid, st.sysid, st.compid, st.autopilot, st.autopilot_code) == (7, 7, 196, "px4", 12)
        peer.got.clear()
        heartbeat(peer, sysid=7)
        peer.pump(1.5, until=lambda: len(peer.of("HEARTBEAT")) >= 1)
        hb = peer.of("HEARTBEAT")[-1]
        assert (hb.get_srcSystem(), hb.get_srcComponent(), hb.type, hb.autopilot, hb.base_mode) == (7, 196, 18, 8, 0)
        # every packet the link wrote was MAVLink 2 framed
        assert all(raw[0] == 0xFD for _, _, raw in peer.got)


def test_system_status_follows_set_system_status(peer):
    with open_link(peer, compid=191) as link:
        heartbeat(peer, sysid=1)
        link.wait_connected(2.0)
        link.set_system_status("critical")
        peer.got.clear()
        peer.pump(2.5, until=lambda: len(peer.of("HEARTBEAT")) >= 1)
        hb = peer.of("HEARTBEAT")[-1]
        assert hb.system_status == 5 and hb.get_srcComponent() == 191
        with pytest.raises(LinkError, match="system status"):
            link.set_system_status("sleepy")


def test_configured_sysid_ignores_other_vehicles(peer):
    with open_link(peer, sysid=3) as link:
        heartbeat(peer, sysid=7)
        time.sleep(0.3)
        assert not link.status().alive and link.status().sysid == 3
        heartbeat(peer, sysid=3)
        assert link.wait_connected(2.0)


# -- timesync, attitude, requests ---------------------------------------------------------

def test_answers_timesync_requests_and_requests_streams(peer):
    with open_link(peer) as link:
        heartbeat(peer, sysid=1)
        link.wait_connected(2.0)
        peer.send("timesync", tc1=0, ts1=123456789)
        peer.pump(2.0, until=lambda: any(m.ts1 == 123456789 and m.tc1 != 0 for m in peer.of("TIMESYNC")))
        reply = [m for m in peer.of("TIMESYNC") if m.ts1 == 123456789 and m.tc1 != 0]
        assert len(reply) == 1
        assert abs(reply[0].tc1 * 1e-9 - time.monotonic()) < 1.0      # our clock, in ns
        # one SET_MESSAGE_INTERVAL in flight at a time (an ACK does not say which message it answers);
        # unanswered, it is asked again
        peer.pump(2.5, until=lambda: len(peer.of("COMMAND_LONG")) >= 2)
        first, again = peer.of("COMMAND_LONG")[:2]
        assert (first.command, int(first.param1), first.param2) == (511, 30, pytest.approx(1e6 / 50.0))
        assert (again.command, int(again.param1)) == (511, 30)
        assert (first.target_system, first.target_component) == (1, 1)
        peer.send("command_ack", command=511, result=0)
        # acknowledged: the next one (SYSTEM_TIME at 1 Hz) follows without waiting for a timeout
        peer.pump(0.5, until=lambda: any(int(c.param1) == 2 for c in peer.of("COMMAND_LONG")))
        st_req = [c for c in peer.of("COMMAND_LONG") if int(c.param1) == 2]
        assert st_req and st_req[0].param2 == pytest.approx(1e6)
        peer.send("command_ack", command=511, result=0)
        wait_for(lambda: len(link.status().intervals_acked) >= 2, 1)
        assert set(link.status().intervals_acked) == {"ATTITUDE", "SYSTEM_TIME"}


def connected_attitude_stamps(link, peer) -> list[float]:
    """Connect the link to the peer as autopilot; the list fills with each ATTITUDE's receive time."""
    stamps: list[float] = []
    link.on_message("ATTITUDE", lambda msg, t_s: stamps.append(t_s))
    heartbeat(peer, sysid=1)
    link.wait_connected(2.0)
    return stamps


def test_attitude_history_interpolates_at_capture_time(peer):
    with open_link(peer) as link:
        stamps = connected_attitude_stamps(link, peer)
        peer.send("attitude", time_boot_ms=1000, roll=0.0, pitch=0.1, yaw=3.1, rollspeed=0, pitchspeed=0, yawspeed=0)
        time.sleep(0.05)
        peer.send("attitude", time_boot_ms=1050, roll=0.2, pitch=0.3, yaw=-3.1, rollspeed=0, pitchspeed=0,
                  yawspeed=0)
        wait_for(lambda: len(stamps) >= 2, 2)
        t1, t2 = stamps
        assert t2 > t1
        mid = link.attitude_at((t1 + t2) / 2)
        assert mid.roll_rad == pytest.approx(0.1, abs=1e-6)
        assert mid.pitch_rad == pytest.approx(0.2, abs=1e-6)
        assert abs(abs(mid.yaw_rad) - math.pi) < 0.01      # through +-pi, not through 0
        assert link.attitude_at(t1 - 0.01) is None          # before the history: unknown
        assert link.attitude_at(t2 + 0.1).roll_rad == pytest.approx(0.2, abs=1e-6)   # held briefly
        assert link.attitude_at(t2 + 0.5) is None           # then unknown, never extrapolated
        st = link.status()
        assert st.attitude.roll_rad == pytest.approx(0.2, abs=1e-6) and st.attitude_count == 2


def ack_interval_requests(peer, n):
    """Accept the link's SET_MESSAGE_INTERVAL requests n times (it sends one at a time)."""
    for _ in range(n):
        peer.pump(1.5, until=lambda: bool(peer.of("COMMAND_LONG")))
        peer.send("command_ack", command=511, result=0)
        peer.pump(0.3)


def test_attitude_carries_body_rate_and_the_velocity_that_says_still(peer):
    with open_link(peer) as link:
        stamps = connected_attitude_stamps(link, peer)
        # asked for LOCAL_POSITION_NED at velocity_hz (after ATTITUDE and SYSTEM_TIME, one at a time)
        ack_interval_requests(peer, 3)
        asked = {int(c.param1): c.param2 for c in peer.of("COMMAND_LONG")}
        assert asked[32] == pytest.approx(1e6 / 10.0)
        peer.send("attitude", time_boot_ms=1000, roll=0.0, pitch=0.0, yaw=0.0, rollspeed=0.03, pitchspeed=0.0,
                  yawspeed=0.04)
        peer.pump(0.05)
        peer.send("attitude", time_boot_ms=1050, roll=0.0, pitch=0.0, yaw=0.0, rollspeed=0.0, pitchspeed=0.0,
                  yawspeed=0.0)
        wait_for(lambda: len(stamps) >= 2, 2)
        t1, t2 = stamps
        mid = link.attitude_at((t1 + t2) / 2)
        assert mid.rate_rad_s == pytest.approx(0.05, abs=1e-6)   # the larger of the two around it
        assert mid.speed_mps is None                              # no velocity heard: not known, never still
        peer.send("local_position_ned", time_boot_ms=1040, x=1.0, y=2.0, z=-1.0, vx=0.3, vy=0.4, vz=0.0)
        peer.send("local_position_ned", time_boot_ms=1045, x=1.0, y=2.0, z=-1.0, vx=float("nan"),
                  vy=0.0, vz=0.0)    # an autopilot without an estimate: no sample
        wait_for(lambda: link.attitude_at(t2) is None or link.attitude_at(t2).speed_mps is not None, 2)
        assert link.attitude_at(t2).speed_mps == pytest.approx(0.5, abs=1e-6)
        assert link.attitude_at(t2).rate_rad_s == pytest.approx(0.0, abs=1e-9)
        assert link.attitude_at(t2 + 0.1).speed_mps == pytest.approx(0.5, abs=1e-6)   # within 0.25 s


def test_velocity_is_not_asked_for_when_turned_off(peer):
    with open_link(peer, velocity_hz=0.0) as link:
        heartbeat(peer, sysid=1)
        link.wait_connected(2.0)
        ack_interval_requests(peer, 3)
        assert {int(c.param1) for c in peer.of("COMMAND_LONG")} == {30, 2}


def test_distance_sensor_callback_gives_range_samples(peer):
    with open_link(peer) as link:
        samples = []
        link.on_distance_sensor(samples.append, orientation=25)
        heartbeat(peer, sysid=1)
        link.wait_connected(2.0)
        ds = dict(min_distance=5, max_distance=4000, type=0, id=2, covariance=255)
        peer.send("distance_sensor", time_boot_ms=10, current_distance=250, orientation=25, signal_quality=90, **ds)
        peer.send("distance_sensor", time_boot_ms=20, current_distance=300, orientation=0, signal_quality=90, **ds)
        peer.send("distance_sensor", time_boot_ms=30, current_distance=0, orientation=25, signal_quality=1, **ds)
        wait_for(lambda: len(samples) >= 2, 2)
        assert [s.range_cm for s in samples] == [250, None]
        assert samples[0].valid and samples[0].sensor_id == 2 and samples[0].source == "mavlink"
        assert not samples[1].valid


# -- robustness ------------------------------------------------------------------------------

def test_send_errors_are_counted_never_raised(peer):
    with open_link(peer, sysid=1) as link:
        with pytest.raises(LinkError, match="NOT_A_MESSAGE"):
            link.send("NOT_A_MESSAGE")
        with pytest.raises(LinkError, match="DISTANCE_SENSOR"):
            link.send("DISTANCE_SENSOR", time_boot_ms=1, min_distance=5, max_distance=4000,
                      current_distance=70000, type=0, id=1, orientation=25, covariance=255)
        # the port goes away under the link: sends fail quietly and are counted
        with link._io_lock:
            link._transport.close()
        assert link.send("HEARTBEAT", type=18, autopilot=8, base_mode=0, custom_mode=0, system_status=4) is False
        assert link.status().send_errors >= 1


def test_garbage_and_a_failing_tap_do_not_stop_the_link(peer):
    calls = []

    def tap(direction, raw, wall_s):
        calls.append((direction, bytes(raw)))
        if len(calls) == 3:
            raise RuntimeError("recorder bug")

    with MavlinkLink(LinkConfig(url=f"udpout:127.0.0.1:{peer.port}"), tap=tap).open() as link:
        peer.pump(2.0, until=lambda: peer.addr is not None)
        peer.sock.sendto(b"\xfd\x09\x00\x00garbage-that-is-not-mavlink" * 3, peer.addr)
        heartbeat(peer, sysid=1)
        assert link.wait_connected(2.0)
        peer.pump(1.5, until=lambda: len(peer.of("HEARTBEAT")) >= 2)
        st = link.status()
        assert st.rx_errors >= 1 and st.callback_errors == 1 and st.alive
        assert all(t.is_alive() for t in link._threads)
        # the tap saw whole packets both ways
        assert {d for d, _ in calls} == {"tx", "rx"}
        parser = new_mav(0, 0)
        for _, raw in calls:
            msgs = parser.parse_buffer(raw)
            assert msgs and len(msgs) == 1 and msgs[0].get_type() != "BAD_DATA"


def test_signing_key_must_be_private_and_signs_outgoing(peer, tmp_path):
    key = tmp_path / "key"
    key.write_bytes(bytes(range(32)))
    key.chmod(0o644)
    with pytest.raises(LinkError, match="chmod 600"):
        MavlinkLink(LinkConfig(url=f"udpout:127.0.0.1:{peer.port}", signing_key_file=str(key)))
    key.chmod(0o600)
    with MavlinkLink(LinkConfig(url=f"udpout:127.0.0.1:{peer.port}", signing_key_file=str(key))).open() as link:
        peer.pump(2.0, until=lambda: peer.addr is not None)
        assert peer.got and all(raw[2] & 0x01 for _, _, raw in peer.got)   # MAVLINK_IFLAG_SIGNED


def test_injected_clock_stamps_everything(peer):
    offset = 1000.0
    with MavlinkLink(LinkConfig(url=f"udpout:127.0.0.1:{peer.port}"),
                     clock=lambda: time.monotonic() + offset).open() as link:
        peer.pump(2.0, until=lambda: peer.addr is not None)
        heartbeat(peer)
        link.wait_connected(2.0)
        peer.send("attitude", time_boot_ms=5, roll=0.0, pitch=0.0, yaw=0.0, rollspeed=0, pitchspeed=0, yawspeed=0)
        wait_for(lambda: link.status().attitude is not None, 2)
        assert link.status().attitude.t_s > offset
        assert 0 <= link.status().heartbeat_age_s < 2.0


def test_threads_stop_on_close(peer):
    link = open_link(peer)
    threads = list(link._threads)
    link.close()
    link.close()
    assert not any(t.is_alive() for t in threads)
    assert threading.active_count() >= 1


def test_tcp_client_talks_and_reconnects_after_the_server_drops_it():
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen(2)
    srv.settimeout(3.0)
    port = srv.getsockname()[1]
    ap, parser = new_mav(1, 1), new_mav(0, 0)
    hb = bytes(ap.heartbeat_encode(2, 3, 0, 0, 3).pack(ap))
    with MavlinkLink(LinkConfig(url=f"tcp:127.0.0.1:{port}")).open() as link:
        conn, _ = srv.accept()
        conn.sendall(hb)
        assert link.wait_connected(2.0)
        conn.settimeout(2.0)
        got = []
        while not any(m.get_type() == "HEARTBEAT" for m in got):   # tcp: the link speaks first
            got += parser.parse_buffer(conn.recv(4096)) or []
        conn.close()                                   # the server drops us
        n = link.status().autopilot_heartbeats
        conn2, _ = srv.accept()                        # ... and the link comes back by itself
        conn2.sendall(hb)
        wait_for(lambda: link.status().autopilot_heartbeats > n, 2)
        st = link.status()
        assert st.autopilot_heartbeats > n and st.reconnects >= 1 and st.port_errors >= 1
        conn2.close()
        srv.close()
