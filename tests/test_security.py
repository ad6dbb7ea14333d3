"""Security: MAVLink 2 signing (key file rules, never logged, the unsigned-traffic policy, a
pymavlink peer verifying our signatures), listening only where configured, and configuration
that would make flight unsafe refused with a reason."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from companion.config import LinkConfig, load_config
from companion.daemon import build
from companion.errors import ConfigError
from companion.link import MavlinkLink, new_mav
from companion.recorder import RunRecorder
from sitl.fake_autopilot import FakeAutopilot
from tests.test_daemon import free_port, sim_cfg
from tests.test_process import run_dirs

KEY = bytes.fromhex("5a" * 8 + "c3" * 8 + "17" * 8 + "e9" * 8)


def key_file(tmp_path, mode=0o600, hex_text=True):
    p = tmp_path / "mavlink.key"
    p.write_text(KEY.hex() + "\n") if hex_text else p.write_bytes(KEY)
    p.chmod(mode)
    return p


def signing_mav(sysid, compid, key, allow_unsigned):
    mav = new_mav(sysid, compid)
    mav.signing.secret_key = key
    mav.signing.link_id = 3
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    mav.signing.allow_unsigned_callback = lambda _m, _id: allow_unsigned
    return mav


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o660, 0o644])
def test_group_or_world_readable_key_files_are_refused(tmp_path, mode):
    p = key_file(tmp_path, mode)
    with pytest.raises(ConfigError, match="chmod 600") as err:
        MavlinkLink(LinkConfig(url="udpout:127.0.0.1:9", signing_key_file=str(p)))
    assert KEY.hex() not in str(err.value) and str(p) in str(err.value)


def test_bad_key_files_name_the_file_never_the_key(tmp_path):
    missing = tmp_path / "nope.key"
    with pytest.raises(ConfigError, match="nope.key"):
        MavlinkLink(LinkConfig(url="udpout:127.0.0.1:9", signing_key_file=str(missing)))
    short = tmp_path / "short.key"
    short.write_text(KEY.hex()[:40])
    short.chmod(0o600)
    with pytest.raises(ConfigError, match="32 raw bytes or 64 hex") as err:
        MavlinkLink(LinkConfig(url="udpout:127.0.0.1:9", signing_key_file=str(short)))
    assert KEY.hex()[:40] not in str(err.value)
    for raw in (True, False):
        p = key_file(tmp_path, 0o400, hex_text=not raw)
        assert MavlinkLink(LinkConfig(url="udpout:127.0.0.1:9", signing_key_file=str(p)))._signing_key == KEY


class SignedPeer:
    """A pymavlink endpoint on UDP with the same (or another) key."""

    def __init__(self, key, allow_unsigned=False):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.parser = signing_mav(0, 0, key, allow_unsigned) if key else new_mav(0, 0)
        self.addr = None
        self.got = []

    def pump(self, seconds, until=None):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, self.addr = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            self.got += [(m, data) for m in self.parser.parse_buffer(data) or []]
            if until and until():
                return True
        return bool(until and until())

    def close(self):
        self.sock.close()


def test_outgoing_packets_are_signed_and_verify_with_the_key_only(tmp_path):
    p = key_file(tmp_path)
    good, wrong = SignedPeer(KEY), SignedPeer(bytes(32))
    links = [MavlinkLink(LinkConfig(url=f"udpout:127.0.0.1:{peer.port}", signing_key_file=str(p))).open()
             for peer in (good, wrong)]
    try:
        good.pump(2.5, until=lambda: sum(m.get_type() == "HEARTBEAT" for m, _ in good.got) >= 2)
        wrong.pump(1.0)
    finally:
        for link in links:
            link.close()
        good.close()
        wrong.close()
    beats = [m for m, raw in good.got if m.get_type() == "HEARTBEAT"]
    assert len(beats) >= 2 and all(raw[2] & 0x01 for _, raw in good.got)      # signed, and verified
    assert wrong.got and all(m.get_type() == "BAD_DATA" for m, _ in wrong.got)  # another key: rejected


@pytest.mark.parametrize("accept_unsigned", [True, False])
def test_unsigned_incoming_policy(tmp_path, accept_unsigned):
    p = key_file(tmp_path)
    peer = SignedPeer(KEY)
    link = MavlinkLink(LinkConfig(url=f"udpout:127.0.0.1:{peer.port}", signing_key_file=str(p),
                                  accept_unsigned=accept_unsigned)).open()
    try:
        assert peer.pump(2.0, until=lambda: peer.addr is not None)
        plain = new_mav(1, 1)
        peer.sock.sendto(bytes(plain.heartbeat_encode(2, 3, 0, 0, 3).pack(plain)), peer.addr)
        time.sleep(0.3)
        st = link.status()
        assert (st.target_sysid == 1) is accept_unsigned
        assert (st.rx_errors >= 1) is (not accept_unsigned)
        # a signed heartbeat with the shared key is always taken
        signed = signing_mav(2, 1, KEY, False)
        if not accept_unsigned:
            peer.sock.sendto(bytes(signed.heartbeat_encode(2, 12, 0, 0, 3).pack(signed)), peer.addr)
            end = time.monotonic() + 2
            while time.monotonic() < end and link.status().target_sysid != 2:
                time.sleep(0.02)
            assert link.status().target_sysid == 2 and link.status().autopilot == "px4"
    finally:
        link.close()
        peer.close()


def test_the_key_never_reaches_the_logs_or_stdout(tmp_path):
    p = key_file(tmp_path)
    port = free_port()
    log_dir = tmp_path / "runs"
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="ardupilot") as fake:
        args = [sys.executable, "-m", "companion", "run", "--mavlink", f"udpout:127.0.0.1:{port}",
                "--set", 'camera.source="sim"', "--set", 'rangefinder.source="sim"',
                "--set", 'enhancer.name="none"', "--set", f'link.signing_key_file="{p}"',
                "--set", f'log.dir="{log_dir}"', "--duration", "2.5"]
        out = subprocess.run(args, cwd=tmp_path, capture_output=True, timeout=60)
        assert out.returncode == 0, out.stderr.decode()
        signed = fake.messages("OBSTACLE_DISTANCE")
    assert signed, "the fake (no key: accepts signed packets unverified) heard the companion"
    (run,) = run_dirs(log_dir)
    texts = {"stdout": out.stdout, "stderr": out.stderr}
    for name in ("run.json", "events.jsonl", "pipeline.jsonl"):
        texts[name] = (run / name).read_bytes()
    for name, data in texts.items():
        for needle in (KEY.hex().encode(), KEY.hex().upper().encode(), KEY):
            assert needle not in data, f"signing key found in {name}"
    # the key's path is recorded (what was used), never its content
    assert str(p) in json.loads(texts["run.json"])["config"]["link"]["signing_key_file"]


# -- listening only where configured ----------------------------------------------------------

def own_sockets():
    """inode -> (proto, local, remote, state) for this process's inet sockets, from /proc."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = {}
    for proto in ("udp", "udp6", "tcp", "tcp6"):
        for line in Path(f"/proc/net/{proto}").read_text().splitlines()[1:]:
            f = line.split()
            if f[9] in inodes:
                out[f[9]] = (proto, f[1], f[2], f[3])
    return out


def hexaddr(host, port):
    return f"{int.from_bytes(socket.inet_aton(host), 'little'):08X}:{port:04X}"


def test_udpin_binds_only_the_configured_address():
    port = free_port()
    before = own_sockets()
    link = MavlinkLink(LinkConfig(url=f"udpin:127.0.0.1:{port}")).open()
    try:
        new = {k: v for k, v in own_sockets().items() if k not in before}
        assert link._transport.sock.getsockname() == ("127.0.0.1", port)
        assert [v[:2] for v in new.values()] == [("udp", hexaddr("127.0.0.1", port))]
    finally:
        link.close()


def test_udpout_and_tcp_open_no_listening_socket():
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    before = own_sockets()
    links = [MavlinkLink(LinkConfig(url=f"udpout:127.0.0.1:{peer.getsockname()[1]}")).open(),
             MavlinkLink(LinkConfig(url=f"tcp:127.0.0.1:{server.getsockname()[1]}")).open()]
    conn, _ = server.accept()
    try:
        time.sleep(0.2)                       # the udpout link has sent (and so bound) by now
        new = {k: v for k, v in own_sockets().items() if k not in before}
        udp = [v for v in new.values() if v[0] == "udp"]
        tcp = [v for v in new.values() if v[0] == "tcp"]
        # udpout: connected to its one peer, bound to loopback only: no port open to others
        assert len(udp) == 1 and udp[0][2] == hexaddr("127.0.0.1", peer.getsockname()[1])
        assert udp[0][1].startswith(hexaddr("127.0.0.1", 0)[:8])
        # tcp: one established client connection (state 01), nothing listening (0A)
        ours = [v for v in tcp if v[2] == hexaddr("127.0.0.1", server.getsockname()[1])]
        assert len(ours) == 1 and ours[0][3] == "01"
        assert not [v for v in tcp if v[3] == "0A" and v not in before.values()]
    finally:
        for link in links:
            link.close()
        conn.close()
        server.close()
        peer.close()


def test_a_stranger_cannot_reach_the_udpout_socket():
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(2.0)
    link = MavlinkLink(LinkConfig(url=f"udpout:127.0.0.1:{peer.getsockname()[1]}")).open()
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        _, addr = peer.recvfrom(65535)
        mav = new_mav(1, 1)
        stranger.sendto(bytes(mav.heartbeat_encode(2, 3, 0, 0, 3).pack(mav)), addr)
        time.sleep(0.3)
        assert link.status().rx == 0 and link.status().target_sysid == 0
        peer.sendto(bytes(mav.heartbeat_encode(2, 3, 0, 0, 3).pack(mav)), addr)
        assert link.wait_connected(2.0)
    finally:
        link.close()
        stranger.close()
        peer.close()


# -- unsafe configuration ---------------------------------------------------------------------

@pytest.mark.parametrize("key,value,words", [
    ("obstacle.min_distance_cm", 0, "obstacle.min_distance_cm"),
    ("obstacle.stale_after_s", 0.6, "obstacle.stale_after_s"),
    ("obstacle.stale_after_s", 0.0, "obstacle.stale_after_s"),
    ("obstacle.max_distance_cm", 20, "obstacle.max_distance_cm"),
    ("link.compid", 1, "link.compid"),
])
def test_unsafe_configuration_is_refused_with_a_reason(key, value, words):
    with pytest.raises(ConfigError, match=words.replace(".", r"\.")) as err:
        load_config(None, {key: value})
    assert "must be" in str(err.value)


def test_fov_layout_is_overridden_for_px4_and_the_log_says_so(tmp_path):
    port = free_port()
    cfg = sim_cfg(port, **{"obstacle.layout": "fov", "log.enabled": True, "log.dir": str(tmp_path)})
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="px4") as fake:
        rec = RunRecorder.create(tmp_path, cfg, ["test"], mode="test")
        daemon = build(cfg, recorder=rec)
        t = threading.Thread(target=daemon.run, args=(2.5,), daemon=True)
        t.start()
        t.join(8)
        obstacles = fake.messages("OBSTACLE_DISTANCE")
        violations = fake.violations()
    events = [json.loads(x) for x in (rec.path / "events.jsonl").read_text().splitlines()]
    overrides = [e for e in events if e["kind"] == "layout_override"]
    assert len(overrides) == 1 and overrides[0]["configured"] == "fov" and overrides[0]["used"] == "px4"
    assert obstacles and all(m.increment_f == 5.0 for _, m in obstacles)
    assert violations == []
