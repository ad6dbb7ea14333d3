"""LIDAR-Lite driver against the register-level fake bus (sitl/fake_smbus.py), every failure mode."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings, strategies as st
from smbus2 import i2c_msg

from companion.config import RangefinderConfig
from companion.errors import SourceError, SourceUnavailable
from companion.sources.lidarlite import BIAS_EVERY, LidarLiteCore, LidarLiteSource
from sitl.fake_smbus import RESET_S, FakeLidarLite, FakeSMBus, SimClock


def make(model="v3", range_m_fn=lambda t: 2.345, **cfg):
    clock = SimClock()
    dev = FakeLidarLite(model, range_m_fn, clock)
    bus = FakeSMBus(dev)
    src = LidarLiteSource(RangefinderConfig(model=model, **cfg), clock, bus=bus, sleep=clock.sleep)
    src.open()
    return src, dev, bus, clock


# --- the fake itself is faithful --------------------------------------------------------------------
def test_fake_v3_busy_flag_and_previous_value_while_busy():
    clock = SimClock()
    dev = FakeLidarLite("v3", lambda t: 1.0 if t < 100.01 else 3.0, clock)
    bus = FakeSMBus(dev)
    bus.write_byte_data(0x62, 0x00, 0x04)
    bus.write_byte(0x62, 0x01)
    assert bus.read_byte(0x62) & 0x01                       # busy right after the command
    clock.advance(0.01)
    assert not bus.read_byte(0x62) & 0x01
    clock.advance(0.01)
    bus.write_byte_data(0x62, 0x00, 0x03)                   # second measurement: 3 m
    bus.write_byte(0x62, 0x8f)
    m = i2c_msg.read(0x62, 2)
    bus.i2c_rdwr(m)
    assert list(m) == [0, 100]                              # still the previous value (busy)
    clock.advance(0.01)
    bus.write_byte(0x62, 0x8f)
    bus.i2c_rdwr(m)
    assert list(m) == [300 >> 8, 300 & 0xFF]                # big-endian on the v3


def test_fake_v3_has_no_repeated_start_but_v4_does():
    for model, expect_right in (("v3", False), ("v4", True)):
        clock = SimClock()
        dev = FakeLidarLite(model, lambda t: 5.12, clock)
        bus = FakeSMBus(dev)
        bus.write_byte_data(0x62, 0x00, 0x04)
        clock.advance(0.01)
        bus.write_byte(0x62, 0x01)
        bus.read_byte(0x62)                                  # pointer now on STATUS
        reg = 0x8f if model == "v3" else 0x10
        data = bus.read_i2c_block_data(0x62, reg, 2)         # combined write+read
        cm = (data[0] << 8 | data[1]) if model == "v3" else (data[1] << 8 | data[0])
        assert (cm == 512) is expect_right
        w, r = i2c_msg.write(0x62, [reg]), i2c_msg.read(0x62, 2)       # the same through i2c_rdwr
        bus.write_byte(0x62, 0x01)
        bus.read_byte(0x62)
        bus.i2c_rdwr(w, r)
        data = list(r)
        cm = (data[0] << 8 | data[1]) if model == "v3" else (data[1] << 8 | data[0])
        assert (cm == 512) is expect_right
        assert dev.combined_transactions == 2


def test_fake_reset_nacks_and_is_unavailable_for_22_ms():
    clock = SimClock()
    dev = FakeLidarLite("v3", clock=clock)
    bus = FakeSMBus(dev)
    bus.write_byte_data(0x62, 0x02, 0x1d)
    with pytest.raises(OSError) as exc:
        bus.write_byte_data(0x62, 0x00, 0x00)
    assert exc.value.errno == 121
    with pytest.raises(OSError):
        bus.write_byte(0x62, 0x01)
    clock.advance(RESET_S)
    bus.write_byte(0x62, 0x02)
    assert bus.read_byte(0x62) == 0x80                       # back to the power-on default


# --- the driver ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("model", ["v3", "v3hp", "v4"])
def test_reads_distance_per_model_at_50_hz_without_combined_transactions(model):
    src, dev, bus, clock = make(model)
    t0 = clock()
    samples = [src.read(0.1) for _ in range(60)]
    assert all(s is not None and s.range_cm in (234, 235) for s in samples)
    assert all(s.valid and s.orientation == 25 and s.source == "lidarlite" for s in samples)
    rate = len(samples) / (samples[-1].t_s - samples[0].t_s) * (len(samples) - 1) / len(samples)
    assert rate == pytest.approx(50.0, rel=0.05)
    assert dev.combined_transactions == 0                    # separate write and read, always
    assert samples[0].t_s > t0
    if model == "v4":
        assert samples[0].signal_quality == 0 and samples[0].max_cm == 1000
    else:
        assert 2 <= samples[0].signal_quality <= 100


def test_v3_bias_correction_once_every_100():
    src, dev, bus, clock = make("v3", rate_hz=500.0)
    for _ in range(2 * BIAS_EVERY + 1):
        assert src.read(0.1) is not None
    cmds = dev.commands
    assert cmds.count(0x04) == 3 and cmds.count(0x03) == len(cmds) - 3
    assert [i for i, c in enumerate(cmds) if c == 0x04] == [0, BIAS_EVERY, 2 * BIAS_EVERY]


def test_v3hp_and_v4_commands():
    for model in ("v3hp", "v4"):
        src, dev, bus, clock = make(model)
        src.read(0.1)
        assert set(dev.commands) == {0x04}


def test_no_return_is_1_cm_and_out_of_range_is_kept_but_invalid():
    src, dev, bus, clock = make("v3", range_m_fn=lambda t: None)
    s = src.read(0.1)
    assert s.range_cm is None and not s.valid and s.signal_quality == 1
    src, dev, bus, clock = make("v3", range_m_fn=lambda t: 0.03, min_cm=5)
    s = src.read(0.1)
    assert s.range_cm == 3 and not s.valid
    src, dev, bus, clock = make("v4", range_m_fn=lambda t: 9.99)
    s = src.read(0.1)
    assert s.range_cm == 999 and s.valid                    # v4 ranges to 10 m


def test_nack_and_bus_fault_are_retried_without_reset():
    src, dev, bus, clock = make("v3")
    dev.nack_next = 1
    assert src.read(0.1).range_cm in (234, 235)
    dev.bus_fault_next = 1
    assert src.read(0.1).range_cm in (234, 235)
    assert dev.resets == 0 and src.stats["errors"] == 2


def test_persistent_failure_resets_and_reconfigures():
    src, dev, bus, clock = make("v3")
    dev.regs[0x02] = 0x11                                    # someone changed the config
    dev.nack_next = 3                                        # RETRIES failures in a row
    s = src.read(0.2)
    assert s is not None and s.range_cm in (234, 235)
    assert dev.resets == 1 and src.stats["resets"] == 1
    assert dev.regs[0x02] == 0x80 and (0x02, 0x80) in dev.writes[-8:]   # configuration re-applied


def test_stuck_zeros_reset_after_20():
    src, dev, bus, clock = make("v3")
    assert src.read(0.1) is not None
    dev.stuck_zero = True                                    # cleared by the device's reset
    s = src.read(0.5)
    assert s is not None and s.range_cm in (234, 235)        # zeros are never reported as a range
    assert src.stats["zeros"] == 20 and dev.resets == 1


def test_busy_forever_times_out_and_resets():
    src, dev, bus, clock = make("v3")
    dev.busy_stuck = True
    t0 = clock()
    assert src.read(0.08) is None                            # bounded wait
    assert clock() - t0 < 0.3
    assert src.stats["busy_timeouts"] >= 1
    dev.busy_stuck = False
    src.read(0.5)
    assert dev.resets >= 1


def test_top_bit_set_is_invalid_and_spikes_are_dropped_once():
    src, dev, bus, clock = make("v3")
    dev.invalid_high_next = 1
    s = src.read(0.1)
    assert s.range_cm in (234, 235) and src.stats["invalid"] == 1
    dev.spike_prob, dev.spike_cm = 1.0, 1500
    s = src.read(0.1)                                       # the first 15 m reading is a jump: dropped
    assert src.stats["jumps"] == 1
    assert s.range_cm == 1500                               # repeated: a real step, accepted


def test_unplugged_mid_stream_raises_clear_error():
    src, dev, bus, clock = make("v3")
    assert src.read(0.1) is not None
    dev.unplugged = True
    with pytest.raises(SourceError, match=r"bus 8 address 0x62.*not responding.*121"):
        src.read(10.0)


def test_open_missing_device_and_missing_bus():
    clock = SimClock()
    bus = FakeSMBus({0x63: FakeLidarLite("v3", clock=clock)})
    src = LidarLiteSource(RangefinderConfig(), clock, bus=bus, sleep=clock.sleep)
    with pytest.raises(SourceError, match="0x62: no answer.*NACK"):
        src.open()
    src = LidarLiteSource(RangefinderConfig(i2c_bus=97), clock, sleep=clock.sleep)
    with pytest.raises(SourceUnavailable, match="/dev/i2c-97 does not exist"):
        src.open()


def test_read_before_open_and_rate_timeout():
    clock = SimClock()
    src = LidarLiteSource(RangefinderConfig(), clock, bus=FakeSMBus(FakeLidarLite(clock=clock)), sleep=clock.sleep)
    with pytest.raises(SourceError, match="before open"):
        src.read(0.1)
    src.open()
    assert src.read(0.1) is not None
    assert src.read(0.001) is None                           # next one is due in 20 ms


def test_core_decoding_byte_order():
    v3 = LidarLiteCore("v3", 5, 4000)
    assert v3.decode(bytes([0x01, 0x2c])).range_cm == 300
    v4 = LidarLiteCore("v4", 5, 4000)
    assert v4.decode(bytes([0x2c, 0x01])).range_cm == 300
    assert v4.max_cm == 1000
    assert v3.decode(bytes([0x81, 0x2c])).kind == "invalid"
    with pytest.raises(SourceError, match="model 'v5'"):
        LidarLiteCore("v5", 5, 4000)


# --- properties ---------------------------------------------------------------------------------------
FAULT = st.sampled_from(["none", "nack", "nack3", "bus", "spike", "invalid", "zeros", "busy", "no_return"])


@settings(max_examples=60, deadline=None)
@given(model=st.sampled_from(["v3", "v3hp", "v4"]), faults=st.lists(FAULT, min_size=1, max_size=30),
       seed=st.integers(0, 99))
def test_any_fault_sequence_yields_only_sane_samples(model, faults, seed):
    """Whatever the bus does, read() returns a sane sample or None, never garbage, never a crash."""
    rnd = random.Random(seed)
    state = {"none_return": False}
    src, dev, bus, clock = make(model, range_m_fn=lambda t: None if state["none_return"] else 1.5 + 0.3 * (t % 2))
    for fault in faults:
        state["none_return"] = fault == "no_return"
        dev.busy_stuck = fault == "busy"
        dev.stuck_zero = fault == "zeros"
        dev.spike_prob = 1.0 if fault == "spike" else 0.0
        dev.spike_cm = rnd.choice([0x10, 900, 3900])
        if fault == "nack":
            dev.nack_next = 1
        elif fault == "nack3":
            dev.nack_next = 3
        elif fault == "bus":
            dev.bus_fault_next = rnd.randint(1, 4)
        elif fault == "invalid":
            dev.invalid_high_next = 1
        s = src.read(0.2)
        if s is None:
            continue
        assert s.source == "lidarlite" and s.orientation == 25
        assert s.min_cm == 5 and s.max_cm == (1000 if model == "v4" else 4000)
        assert 0 <= s.signal_quality <= 100
        if s.range_cm is None:
            assert s.signal_quality == 1 and not s.valid
        else:
            assert 2 <= s.range_cm < 0x8000
    assert dev.combined_transactions == 0
