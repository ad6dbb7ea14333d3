"""Autopilot-side faults against the whole daemon over real UDP: silence, reboot, a new sysid,
garbage, truncated and bad-CRC packets, other systems and unknown messages on the same port.

The daemon must keep running and send valid OBSTACLE_DISTANCE to the returned (or new)
autopilot soon after it is back; the measured recovery times are printed (docs/reliability.md).
"""

from __future__ import annotations

import struct
import threading
import time

from companion.daemon import build
from companion.link import mavlink2, new_mav
from sitl.fake_autopilot import FakeAutopilot
from tests.conftest import wait_for
from tests.test_daemon import free_port, sim_cfg

UINT16_MAX = 65535


def start_daemon(cfg, seconds):
    daemon = build(cfg)
    t = threading.Thread(target=daemon.run, args=(seconds,), daemon=True)
    t.start()
    return daemon, t


def informative_after(fake, t0, sysid):
    """Receive times of valid, informative OBSTACLE_DISTANCE from ``sysid`` received at or after t0."""
    return [t for t, m in fake.messages("OBSTACLE_DISTANCE")
            if t >= t0 and m.get_srcSystem() == sysid and any(v != UINT16_MAX for v in m.distances)]


def stages_alive(daemon):
    return all(t.is_alive() for t in daemon._threads) and all(t.is_alive() for t in daemon.link._threads)


def test_silence_reboot_and_new_sysid_recover_quickly():
    port = free_port()
    recoveries = {}
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="ardupilot", sysid=1) as fake:
        daemon, thread = start_daemon(sim_cfg(port), 12.0)
        try:
            assert wait_for(lambda: informative_after(fake, 0, 1), 3.0), "never started"
            for name, down_s, new_sysid in (("silence", 1.5, None), ("reboot", 1.5, None),
                                            ("reboot_new_sysid", 3.2, 9)):
                if name == "silence":
                    fake.silence(down_s)
                else:
                    fake.reboot(down_s)
                    if new_sysid:
                        fake.set_sysid(new_sysid)
                back_s = time.monotonic() + down_s
                sysid = new_sysid or 1
                assert wait_for(lambda: informative_after(fake, back_s, sysid), down_s + 3.0), name
                recoveries[name] = informative_after(fake, back_s, sysid)[0] - back_s
                # the attitude stream the link asked for comes back too (re-requested after a reboot)
                assert wait_for(lambda: (daemon.link.status().attitude is not None
                                         and daemon.link.status().attitude_age_s < 0.2), 3.0), name
                recoveries[name + "_attitude"] = time.monotonic() - back_s
                assert stages_alive(daemon), name
            st = daemon.link.status()
            assert st.target_sysid == 9 and st.sysid == 9 and st.reboots >= 1
            violations = fake.violations()
        finally:
            daemon.request_stop()
            thread.join(5)
    print("recovery after the autopilot is back (s):", {k: round(v, 3) for k, v in recoveries.items()})
    assert not thread.is_alive()
    assert daemon.stats.errors == {}
    assert violations == [], violations[:5]
    for name in ("silence", "reboot", "reboot_new_sysid"):
        assert recoveries[name] < 2.0, recoveries      # the requirement: resumes within 2 s


def raw_packet(sysid, compid, msgid, payload, crc_extra, seq=0):
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, sysid, compid, msgid & 0xFFFF,
                         msgid >> 16)
    crc = mavlink2.x25crc(header[1:] + payload)
    crc.accumulate(struct.pack("B", crc_extra))
    return header + payload + struct.pack("<H", crc.crc)


def noise_burst(i):
    """One burst of what a busy link carries besides our autopilot."""
    other = new_mav(42, 1)               # a second vehicle, an autopilot too
    gcs = new_mav(255, 190)              # a ground station
    good = bytes(new_mav(1, 1).attitude_encode(i, 0.0, 0.0, 0.0, 0, 0, 0).pack(new_mav(1, 1)))
    out = [
        bytes(other.heartbeat_encode(2, 12, 81, 0, 4).pack(other)),
        bytes(other.attitude_encode(i, 1.2, -0.9, 0.0, 0, 0, 0).pack(other)),  # must never tilt our rays
        bytes(gcs.heartbeat_encode(6, 8, 0, 0, 4).pack(gcs)),
        good[:len(good) // 2],                                              # truncated
        good[:-1] + bytes([good[-1] ^ 0x5A]),                               # bad CRC
        raw_packet(1, 1, 54321, bytes(range(20)), 0),                      # unknown message
        raw_packet(1, 1, 0, bytes(9), 0),                                  # heartbeat, wrong CRC_EXTRA
    ]
    return out


def test_garbage_other_systems_and_unknown_messages_on_the_same_port():
    port = free_port()
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="px4", sysid=1) as fake:
        fake.faults["garbage_every_s"] = 0.02          # a noisy line: 48 random bytes every 20 ms
        daemon, thread = start_daemon(sim_cfg(port), 4.0)
        try:
            assert wait_for(lambda: informative_after(fake, 0, 1), 3.0)
            t_noise = time.monotonic()
            i = 0
            while time.monotonic() - t_noise < 2.5:
                for pkt in noise_burst(i):
                    fake._write(pkt, "NOISE")         # through the autopilot's own socket: same port
                i += 1
                time.sleep(0.01)
            st = daemon.link.status()
            att = st.attitude
        finally:
            thread.join(6)
        during = informative_after(fake, t_noise, 1)
        violations = fake.violations()
        obstacles = fake.messages("OBSTACLE_DISTANCE")
    assert not thread.is_alive() and daemon.stats.errors == {}
    print(f"noise: {i} bursts, link rx {st.rx} rx_errors {st.rx_errors}; {len(during)} obstacle messages "
          "during the noise")
    assert st.target_sysid == 1 and st.autopilot == "px4"        # never switched to the other vehicle
    assert st.rx_errors >= 2 * i                                  # truncated + bad CRC at least
    assert att is not None and abs(att.roll_rad) < 0.01 and abs(att.pitch_rad) < 0.01
    assert len(during) >= 30                                      # kept flowing (about 30 Hz for 2.5 s)
    assert all(m.get_srcSystem() == 1 for _, m in obstacles)
    assert violations == [], violations[:5]


def test_serial_port_vanishes_and_returns_while_the_other_stages_keep_going(tmp_path):
    """The pseudo-terminal pair is torn down and recreated under the same name (USB unplugged)."""
    import os

    from tests.test_serial_pty import Master

    dev = tmp_path / "ttyACM-autopilot"
    master = Master()
    os.symlink(master.slave_name, dev)
    cfg = sim_cfg(0, **{"link.url": f"{dev},921600"})
    daemon, thread = start_daemon(cfg, 9.0)
    stop = threading.Event()
    box = {"m": master}

    def autopilot():                      # heartbeat at 1 Hz and read whatever comes back
        next_hb = 0.0
        while not stop.is_set():
            m = box["m"]
            if m is not None and time.monotonic() >= next_hb:
                try:
                    m.heartbeat()
                except OSError:
                    pass
                next_hb = time.monotonic() + 1.0
            if m is not None:
                try:
                    m.pump(0.05, lambda: False)
                except OSError:
                    time.sleep(0.05)
            else:
                time.sleep(0.05)

    pump = threading.Thread(target=autopilot, daemon=True)
    pump.start()
    try:
        assert wait_for(lambda: master.of("OBSTACLE_DISTANCE"), 4.0), "no traffic over the pty"
        box["m"] = None
        master.close()                    # unplugged: reads on the slave fail
        assert wait_for(lambda: daemon.link.status().port_errors >= 1, 3.0)
        frames0, range0 = daemon.stats.frames, daemon._latest_range.t_s
        time.sleep(1.5)                   # the port stays gone for a while
        frames_gone = daemon.stats.frames - frames0
        range_gone = daemon._latest_range.t_s - range0
        t_back = time.monotonic()
        m2 = Master()
        dev.unlink()
        os.symlink(m2.slave_name, dev)
        box["m"] = m2
        assert wait_for(lambda: daemon.link.status().reconnects >= 1, 6.0)
        assert wait_for(lambda: m2.of("OBSTACLE_DISTANCE"), 4.0)
        recovery_s = time.monotonic() - t_back
        assert wait_for(lambda: m2.of("HEARTBEAT"), 2.5)
        assert stages_alive(daemon)
        st = daemon.link.status()
    finally:
        daemon.request_stop()
        thread.join(5)
        stop.set()
        pump.join(2)
        if box["m"] is not None:
            box["m"].close()
    print(f"serial: {frames_gone} frames and {range_gone:.2f} s of laser while the port was gone; "
          f"reconnected and sending {recovery_s:.2f} s after it came back; {st.port_errors} port errors, "
          f"{st.reconnects} reconnects")
    assert not thread.is_alive() and daemon.stats.errors == {}
    assert frames_gone >= 20 and range_gone >= 1.0     # camera and laser never waited for the port
    assert m2.of("DISTANCE_SENSOR") and recovery_s < 2.0
