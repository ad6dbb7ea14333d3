"""Rangefinder faults through the real LIDAR-Lite driver on the register-level fake bus, inside
the whole daemon: NACK storms, a sensor stuck at zero, out-of-range returns (too far, too close).

Bad readings are withheld or sent marked invalid (signal_quality 1, max + 1, per the contract),
fusion falls back to unfused, and the camera path and heartbeat keep going.
"""

from __future__ import annotations

import threading
import time

from companion.daemon import Daemon, make_pipeline
from companion.link import MavlinkLink
from companion.sources.lidarlite import LidarLiteSource
from sitl.fake_autopilot import FakeAutopilot
from sitl.fake_smbus import FakeLidarLite, FakeSMBus
from sitl.simple_world import SimpleDepthSource, SimpleWorld
from tests.test_daemon import free_port, sim_cfg

# (phase, seconds)
SCRIPT = [("good", 1.5), ("nack", 1.2), ("good", 1.5), ("zero", 0.6), ("good", 0.8), ("far", 0.6),
          ("close", 0.6), ("good", 1.2)]


def phase_at(t_rel):
    start = 0.0
    for name, dur in SCRIPT:
        if t_rel < start + dur:
            return name, start
        start += dur
    return "good", start


def windows(kind, margin_s=0.15):
    out, start = [], 0.0
    for name, dur in SCRIPT:
        if name == kind:
            out.append((start + margin_s, start + dur))
        start += dur
    return out


def test_lidarlite_faults_are_withheld_or_marked_and_fusion_falls_back():
    port = free_port()
    world = SimpleWorld()
    t0 = time.monotonic()

    def range_m(t_s):                       # what the beam sees, per phase
        name, _ = phase_at(t_s - t0)
        return {"far": 55.0, "close": 0.02}.get(name, world.height_m + 0.05)

    dev = FakeLidarLite("v3", range_m, clock=time.monotonic)
    cfg = sim_cfg(port, **{"rangefinder.source": "lidarlite", "fusion.hold_s": 0.3})
    src = LidarLiteSource(cfg.rangefinder, time.monotonic, bus=FakeSMBus(dev))
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="ardupilot") as fake:
        daemon = Daemon(cfg, make_pipeline(cfg), MavlinkLink(cfg.link), SimpleDepthSource(world), src)
        total_s = sum(d for _, d in SCRIPT)
        t = threading.Thread(target=daemon.run, args=(total_s,), daemon=True)
        t.start()
        fusion_trace = []
        while t.is_alive():
            name, _ = phase_at(time.monotonic() - t0)
            dev.nack_prob = 1.0 if name == "nack" else 0.0     # every transaction NACKs
            if name == "zero" and not dev.stuck_zero and dev.resets == resets_before_zero:
                dev.stuck_zero = True                           # until the driver resets the sensor
            if name != "zero":
                resets_before_zero = dev.resets
            fusion_trace.append((time.monotonic() - t0, name, daemon.stats.last_fusion))
            time.sleep(0.01)
        t.join(5)
        ranges = fake.messages("DISTANCE_SENSOR")
        obstacles = fake.messages("OBSTACLE_DISTANCE")
        violations = fake.violations()
    assert not t.is_alive()
    downs = [(tr - t0, m) for tr, m in ranges if m.orientation == 25]
    print(f"driver stats {src.stats}; daemon errors {dict(daemon.stats.errors)}; "
          f"{len(downs)} DISTANCE_SENSOR, {len(obstacles)} OBSTACLE_DISTANCE")
    per_phase = {}
    for _, name, state in fusion_trace:
        per_phase.setdefault(name, set()).add(state)
    print("fusion states per phase:", per_phase)
    # NACK storm: nothing claimed (withheld), the stage gives up, the supervisor reopens it
    for a, b in windows("nack"):
        assert not [m for tr, m in downs if a <= tr < b]
    assert daemon.stats.errors["range"] >= 1 and src.stats["resets"] >= 1
    # stuck at zero: zeros are never sent as a range; the driver resets the sensor
    assert src.stats["zeros"] >= 1 and dev.resets >= 1 and not dev.stuck_zero
    for a, b in windows("zero"):
        assert all(m.current_distance != 0 for tr, m in downs if a <= tr < b)
    # out of range both ways: sent marked invalid (quality 1, max + 1), never as a distance
    for kind in ("far", "close"):
        inside = [m for tr, m in downs for a, b in windows(kind) if a <= tr < b]
        assert inside, kind
        assert all(m.signal_quality == 1 and m.current_distance == m.max_distance + 1 for m in inside), kind
    # valid again after each fault
    for a, b in windows("good")[1:]:
        good = [m for tr, m in downs if a + 0.3 <= tr < b]
        assert good and all(m.signal_quality != 1 and 90 <= m.current_distance <= 120 for m in good)
    # fusion falls back to unfused while the laser is gone, and the camera never stopped
    nack_states = {s for tr, name, s in fusion_trace if name == "nack" and tr > windows("nack")[0][0] + 0.5}
    assert nack_states == {"unfused"}, nack_states
    assert {s for _, _, s in fusion_trace} & {"fused", "holding"}
    gaps = [b - a for (a, _), (b, _) in zip(obstacles, obstacles[1:])]
    assert len(obstacles) > 15 * total_s and max(gaps) < 0.5
    assert fake.count("HEARTBEAT") >= total_s - 2
    assert violations == [], violations[:5]
