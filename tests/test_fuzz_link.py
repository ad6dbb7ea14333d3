"""Fuzz the receiving side of the link: 100,000+ random and mutated MAVLink 2 packets.

Most go straight into the link's parsing path (``MavlinkLink._ingest``, what the receive thread
calls with every datagram); a part goes over a real UDP socket into an opened link. Nothing may
escape, no thread may die, bad input must show up in ``rx_errors`` and the link must still work.
"""

from __future__ import annotations

import random
import socket
import struct
import time

from companion.config import LinkConfig
from companion.link import MavlinkLink, mavlink2, new_mav

N_DIRECT = 100_000
N_SOCKET = 5_000


def valid_packets(rng: random.Random) -> list[bytes]:
    """A pool of real MAVLink 2 packets of the types an autopilot sends (and some it does not)."""
    mav = new_mav(1, 1)
    out = []
    for i in range(200):
        kind = i % 6
        if kind == 0:
            m = mav.heartbeat_encode(2, 3, 81, 0, 3)
        elif kind == 1:
            m = mav.attitude_encode(i, 0.1, -0.05, 1.0, 0, 0, 0)
        elif kind == 2:
            m = mav.system_time_encode(1_700_000_000_000_000 + i, i)
        elif kind == 3:
            m = mav.distance_sensor_encode(i, 5, 4000, 150, 0, 1, 25, 255, 100)
        elif kind == 4:
            m = mav.timesync_encode(0, i)
        else:
            m = mav.statustext_encode(6, b"fuzz pool")
        out.append(bytes(m.pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    return out


def crc_ok_packet(rng: random.Random, msgid: int, payload: bytes, sysid: int, compid: int) -> bytes:
    """A MAVLink 2 frame with a correct CRC around an arbitrary payload (known or unknown msgid)."""
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, rng.randrange(256), sysid, compid,
                         msgid & 0xFFFF, msgid >> 16)
    crc = mavlink2.x25crc(header[1:] + payload)
    entry = mavlink2.mavlink_map.get(msgid)
    crc.accumulate(struct.pack("B", entry.crc_extra if entry is not None else rng.randrange(256)))
    return header + payload + struct.pack("<H", crc.crc)


KNOWN_IDS = [0, 30, 2, 132, 111, 253, 330, 331, 76, 77, 32, 33]
UNKNOWN_IDS = [i for i in (777, 9999, 12345, 54321, 0xFFFFFF) if i not in mavlink2.mavlink_map]


def mutate(rng: random.Random, pool: list[bytes]) -> tuple[str, bytes]:
    base = bytearray(rng.choice(pool))
    kind = rng.randrange(8)
    if kind == 0:                                   # bit flips anywhere
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(base))
            base[i] ^= 1 << rng.randrange(8)
        return "bitflip", bytes(base)
    if kind == 1:                                   # truncated
        return "truncated", bytes(base[:rng.randrange(1, len(base))])
    if kind == 2:                                   # the length field lies
        base[1] = rng.randrange(256)
        return "length_lie", bytes(base)
    if kind == 3:                                   # wrong CRC
        base[-1] ^= rng.randrange(1, 256)
        return "bad_crc", bytes(base)
    if kind == 4:                                   # random bytes, sometimes with a magic byte first
        n = rng.randrange(1, 300)
        raw = bytearray(rng.getrandbits(8) for _ in range(n))
        if rng.random() < 0.5:
            raw[0] = 0xFD
        return "random", bytes(raw)
    if kind == 5:                                   # valid CRC, random payload, known msgid
        payload = bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 256)))
        return "crc_known", crc_ok_packet(rng, rng.choice(KNOWN_IDS), payload, rng.choice((1, 1, 2, 255)),
                                          rng.choice((1, 1, 0, 190)))
    if kind == 6:                                   # valid CRC, unknown msgid
        payload = bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 64)))
        return "crc_unknown", crc_ok_packet(rng, rng.choice(UNKNOWN_IDS), payload, 1, 1)
    return "valid", bytes(base)                     # untouched: the link must still decode these


def heartbeat_and_attitude(mav) -> bytes:
    hb = bytes(mav.heartbeat_encode(2, 3, 81, 0, 3).pack(mav))
    mav.seq = (mav.seq + 1) % 256
    att = bytes(mav.attitude_encode(123, 0.2, 0.1, 0.0, 0, 0, 0).pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return hb + att


def test_100k_mutated_packets_into_the_parsing_path():
    rng = random.Random(1234)
    pool = valid_packets(rng)
    decoded = {"known": 0, "unknown": 0}

    def tap(direction, raw, wall_s):              # every packet the link accepted, by message id
        msgid = raw[5] if raw[0] == 0xFE else raw[7] | raw[8] << 8 | raw[9] << 16   # v1 or v2 header
        decoded["known" if msgid in mavlink2.mavlink_map else "unknown"] += 1

    link = MavlinkLink(LinkConfig(url="udpout:127.0.0.1:9"), tap=tap)   # never opened: no threads
    kinds: dict[str, int] = {}
    t0 = time.monotonic()
    for _ in range(N_DIRECT):
        kind, pkt = mutate(rng, pool)
        kinds[kind] = kinds.get(kind, 0) + 1
        link._ingest(pkt, datagram=True)           # raises nothing, whatever the bytes
    elapsed = time.monotonic() - t0
    st = link.status()
    print(f"fuzzed {N_DIRECT} packets in {elapsed:.1f} s: {kinds}; rx {st.rx} ({decoded}) "
          f"rx_errors {st.rx_errors} callback_errors {st.callback_errors}")
    assert sum(kinds.values()) == N_DIRECT and all(n > N_DIRECT // 20 for n in kinds.values())
    # the bad input is accounted for: at least one error per packet with a wrong CRC ...
    assert st.rx_errors >= kinds["bad_crc"]
    # ... and, one datagram never spoiling the next, every untouched packet still decodes
    assert decoded["known"] >= kinds["valid"] and st.rx == decoded["known"] + decoded["unknown"]
    # valid-CRC packets with random payloads of known types decode (and are handled: no exception)
    assert decoded["known"] >= kinds["valid"] + kinds["crc_known"] * 0.9
    # an unknown msgid cannot be CRC-checked (no CRC_EXTRA): it decodes as UNKNOWN_<id>, is counted
    # as received and changes nothing (the link only acts on the types it knows)
    assert decoded["unknown"] >= kinds["crc_unknown"]
    assert st.callback_errors == 0, st.last_error
    # the link still works: a clean heartbeat and attitude are taken
    link._rx_mav.buf, link._rx_mav.buf_index = bytearray(), 0
    link._ingest(heartbeat_and_attitude(new_mav(7, 1)))
    # (the fuzz may have made another sysid the target; a clean one after its timeout is taken)
    assert link.status().autopilot_heartbeats > 0


def test_fuzz_over_a_real_socket_keeps_threads_and_link_alive():
    rng = random.Random(99)
    pool = valid_packets(rng)
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(2.0)
    link = MavlinkLink(LinkConfig(url=f"udpout:127.0.0.1:{peer.getsockname()[1]}")).open()
    try:
        _, addr = peer.recvfrom(65535)               # the link speaks first on udpout
        mav = new_mav(1, 1)
        bad_crc = valid = 0
        for i in range(N_SOCKET):
            kind, pkt = mutate(rng, pool)
            bad_crc += kind == "bad_crc"
            valid += kind == "valid"
            peer.sendto(pkt, addr)
            if i % 20 == 0:
                time.sleep(0.001)                    # let the receive thread keep up (no kernel drops)
            if i % 500 == 0:
                peer.sendto(heartbeat_and_attitude(mav), addr)
                time.sleep(0.005)                    # let the receive thread keep up (no drops)
        peer.sendto(heartbeat_and_attitude(mav), addr)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and link.status().rx_errors < bad_crc:
            time.sleep(0.05)
        st = link.status()
        print(f"socket fuzz: {N_SOCKET} datagrams, rx {st.rx} rx_errors {st.rx_errors}")
        assert all(t.is_alive() for t in link._threads)
        assert st.rx_errors >= bad_crc and st.callback_errors == 0, st.last_error
        assert st.autopilot_heartbeats >= 1 and st.rx >= valid
        # and it still sends: our heartbeats keep coming
        peer.settimeout(3.0)
        parser = new_mav(0, 0)
        got = []
        end = time.monotonic() + 3
        while time.monotonic() < end and not any(m.get_type() == "HEARTBEAT" for m in got):
            data, _ = peer.recvfrom(65535)
            got += parser.parse_buffer(data) or []
        assert any(m.get_type() == "HEARTBEAT" for m in got)
    finally:
        link.close()
        peer.close()
