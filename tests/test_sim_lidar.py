"""The simulated LIDAR-Lite: ray-cast range, datasheet noise, reach, failure signatures."""

import math

import numpy as np
import pytest

from companion.frame import Mount
from sitl.lidar import LidarFaults, LidarLite, bias_cm, noise_sigma_cm, to_range_sample
from sitl.scene import scene_from_dict
from sitl.vehicle import VehicleState


def _world(reflectance=0.5):
    return scene_from_dict({"primitive": [
        {"kind": "plane", "point": [0, 0, 0], "normal": [0, 0, -1], "reflectance": reflectance},
        {"kind": "plane", "point": [30, 0, 0], "normal": [-1, 0, 0], "reflectance": reflectance}]})


def _readings(lidar, state, n):
    return [lidar.measure(state, 0.02 * i) for i in range(n)]


@pytest.mark.parametrize("height_m, sigma_cm", [(3.0, 2.5), (8.0, 10.0)])
def test_noise_matches_the_datasheet(height_m, sigma_cm):
    lidar = LidarLite(_world(0.7), Mount(), "down", seed=3)
    r = _readings(lidar, VehicleState(0, (0, 0, -height_m)), 2000)
    v = np.array([x.distance_cm for x in r], float)
    assert all(x.kind == "ok" for x in r)
    assert v.mean() == pytest.approx(height_m * 100, abs=3 * sigma_cm / math.sqrt(len(v)) + 0.5)
    assert v.std() == pytest.approx(sigma_cm, rel=0.1)


def test_extra_error_under_one_metre():
    assert bias_cm(0.4) > 1.0 and noise_sigma_cm(0.4) > noise_sigma_cm(2.0)
    lidar = LidarLite(_world(0.7), Mount(), "down", seed=4)
    v = np.array([x.distance_cm for x in _readings(lidar, VehicleState(0, (0, 0, -0.4)), 2000)], float)
    assert v.mean() - 40.0 == pytest.approx(bias_cm(0.4), abs=0.5)
    assert v.std() == pytest.approx(noise_sigma_cm(0.4), rel=0.1)


def test_beam_follows_attitude_and_mount():
    lidar = LidarLite(_world(0.7), Mount(z_m=0.0), "down", seed=0)
    tilted = VehicleState(0, (0, 0, -2.0), roll_rad=math.radians(20))
    rng_m, _, cos = lidar.true_range_m(tilted)
    assert rng_m == pytest.approx(2.0 / math.cos(math.radians(20)), rel=1e-4)
    assert cos == pytest.approx(math.cos(math.radians(20)), rel=1e-4)
    fwd = LidarLite(_world(0.7), Mount(x_m=0.2), "forward")
    assert fwd.true_range_m(VehicleState(0, (0, 0, -1.0)))[0] == pytest.approx(29.8, rel=1e-4)


def test_no_return_beyond_reach_and_into_the_sky():
    dark = LidarLite(_world(0.05), Mount(), "forward")            # reach 40 * sqrt(0.05/0.7) = 10.7 m
    r = dark.measure(VehicleState(0, (0, 0, -1.0)), 0.0)
    assert r.distance_cm == 1 and r.kind == "no_return" and not r.nack
    sky = LidarLite(_world(0.7), Mount(), "forward").measure(VehicleState(0, (0, 0, -1.0), yaw_rad=math.pi), 0)
    assert sky.distance_cm == 1 and math.isinf(sky.true_cm)
    s = to_range_sample(sky)
    assert s is not None and s.range_cm is None and s.signal_quality == 1 and not s.valid


def test_failure_signatures():
    faults = LidarFaults(zero_run_p=0.02, zero_run_len=(20, 30), nack_p=0.05, spike_p=0.02,
                         outages=((10.0, 11.0),))
    lidar = LidarLite(_world(0.7), Mount(), "down", faults, seed=9)
    state = VehicleState(0, (0, 0, -2.0))
    r = _readings(lidar, state, 1000)
    kinds = [x.kind for x in r]
    for k in ("ok", "zero", "nack", "spike", "outage"):
        assert k in kinds, k
    # A run of zeros is a run: at least 20 in a row somewhere.
    longest, run = 0, 0
    for x in r:
        run = run + 1 if x.kind == "zero" else 0
        longest = max(longest, run)
    assert longest >= 20
    assert all(x.distance_cm == 0 for x in r if x.kind == "zero")
    assert all(x.nack for x in r if x.kind in ("nack", "outage"))
    assert all(10.0 <= x.t_s < 11.0 for x in r if x.kind == "outage")
    assert all(abs(x.distance_cm - 200) >= 100 for x in r if x.kind == "spike")
    assert to_range_sample(next(x for x in r if x.kind == "nack")) is None
    assert to_range_sample(next(x for x in r if x.kind == "zero")).range_cm is None
    ok = to_range_sample(next(x for x in r if x.kind == "ok"), orientation="down")
    assert ok.valid and ok.orientation == 25 and abs(ok.range_cm - 200) < 15


def test_deterministic_for_a_seed():
    f = LidarFaults(nack_p=0.1, spike_p=0.1)
    a = [x.distance_cm for x in _readings(LidarLite(_world(), Mount(), "down", f, seed=1), VehicleState(0, (0, 0, -2)), 200)]
    b = [x.distance_cm for x in _readings(LidarLite(_world(), Mount(), "down", f, seed=1), VehicleState(0, (0, 0, -2)), 200)]
    c = [x.distance_cm for x in _readings(LidarLite(_world(), Mount(), "down", f, seed=2), VehicleState(0, (0, 0, -2)), 200)]
    assert a == b and a != c
