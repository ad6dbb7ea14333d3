"""ZED SDK source against the small fake ``pyzed.sl`` in tests/fakes (the SDK itself is not installed)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.config import CameraConfig
from companion.errors import SourceError, SourceUnavailable
from companion.sources.zed import ZedSource

FAKES = str(Path(__file__).parent / "fakes")


@pytest.fixture
def sl(monkeypatch):
    monkeypatch.syspath_prepend(FAKES)
    for name in ("pyzed", "pyzed.sl"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    import pyzed.sl as fake
    assert fake.__file__.startswith(FAKES)
    fake.FAKE.reset()
    yield fake
    for name in ("pyzed", "pyzed.sl"):
        sys.modules.pop(name, None)


class Clock:
    """Monotonic clock that moves on by ``steps`` (cycled) each time it is read."""

    def __init__(self, steps=(0.004,)):
        self.t, self.steps, self.k = 500.0, steps, 0

    def __call__(self):
        self.t += self.steps[self.k % len(self.steps)]
        self.k += 1
        return self.t


def test_without_the_sdk_names_the_uvc_source(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyzed", None)       # import pyzed -> ImportError
    with pytest.raises(SourceUnavailable, match=r"pyzed\.sl.*not installed.*'uvc'.*calibration_file"):
        ZedSource(CameraConfig()).open()


def test_live_camera_opens_in_metres_with_the_configured_modes(sl):
    cfg = CameraConfig(fps=60, depth_mode="QUALITY", confidence_threshold=40, texture_confidence_threshold=90,
                       min_depth_m=0.4, max_depth_m=15.0, mount_pitch_deg=-8.0)
    src = ZedSource(cfg, Clock())
    src.open()
    init, rt = sl.FAKE.last_init, None
    assert init.coordinate_units == sl.UNIT.METER
    assert init.camera_resolution == sl.RESOLUTION.HD720 and init.camera_fps == 60
    assert init.depth_mode == sl.DEPTH_MODE.QUALITY
    assert (init.depth_minimum_distance, init.depth_maximum_distance) == (0.4, 15.0)
    f = src.read(0.1)
    rt = sl.FAKE.last_runtime
    assert (rt.confidence_threshold, rt.texture_confidence_threshold) == (40, 90)
    assert f.depth_m.shape == (360, 640) and f.depth_m.dtype == np.float32
    assert np.all(f.depth_m[1:] == np.float32(2.5))                         # metres
    assert np.isnan(f.depth_m[0, 0]) and f.depth_m[0, 1] == -np.inf and f.depth_m[0, 2] == np.inf
    assert f.intrinsics.width == 640 and f.intrinsics.fx == pytest.approx(264.0)
    assert f.intrinsics.baseline_m == pytest.approx(0.1199)
    assert f.left_grey.dtype == np.uint8 and f.left_grey.shape == (360, 640)
    assert int(f.left_grey[5, 5]) == 134 and int(f.right_grey[5, 5]) == 137   # BGRA -> grey, per view
    assert f.mount.pitch_deg == -8.0 and f.source == "zed" and f.seq == 0
    src.close()


def test_frames_are_copied_and_timestamps_keep_sdk_spacing(sl):
    # Frames every 1/30 s (the SDK's clock), delivered with a varying latency (1 to 9 ms).
    clock = Clock(steps=(1 / 30 + 0.008, 1 / 30 - 0.008, 1 / 30 + 0.004, 1 / 30 - 0.003))
    src = ZedSource(CameraConfig(fps=30), clock)
    src.open()
    frames = []
    for k in range(4):
        sl.FAKE.depth_m = 2.0 + k
        frames.append(src.read(0.1))
    assert [float(f.depth_m[5, 5]) for f in frames] == [2.0, 3.0, 4.0, 5.0]   # not overwritten by later grabs
    dt = np.diff([f.t_s for f in frames])
    assert np.allclose(dt, 1 / 30, atol=0.0081)             # SDK spacing, offset refined by lower latency
    assert all(f.t_s <= clock.t for f in frames)            # never in the future
    assert all(b > a for a, b in zip([f.t_s for f in frames], [f.t_s for f in frames][1:]))


def test_vga_mode_and_native_intrinsics(sl):
    src = ZedSource(CameraConfig(resolution="vga"), Clock())
    src.open()
    f = src.read(0.1)
    assert sl.FAKE.last_init.camera_resolution == sl.RESOLUTION.VGA
    assert f.depth_m.shape == (376, 672) and f.intrinsics.fx == pytest.approx(528.0 * 672 / 1280)


def test_svo_replay_ends_cleanly(sl, tmp_path):
    svo = tmp_path / "flight.svo"
    svo.write_bytes(b"recorded")
    sl.FAKE.svo_frames = 3
    src = ZedSource(CameraConfig(path=str(svo)), Clock())
    src.open()
    assert sl.FAKE.last_init.svo_input_filename == str(svo)
    frames = [src.read(0.1) for _ in range(3)]
    assert all(f is not None for f in frames)
    assert src.read(0.1) is None and src.finished and src.read(0.1) is None
    with pytest.raises(SourceError, match="flight2.svo' does not exist"):
        ZedSource(CameraConfig(path=str(tmp_path / "flight2.svo")), Clock()).open()


def test_missing_camera_and_unplugged_mid_stream(sl):
    sl.FAKE.present = False
    with pytest.raises(SourceUnavailable, match="ZED camera could not be opened.*NOT_DETECTED.*USB 3"):
        ZedSource(CameraConfig(), Clock()).open()
    sl.FAKE.present, sl.FAKE.unplug_after = True, 2
    src = ZedSource(CameraConfig(), Clock())
    src.open()
    assert src.read(0.1) is not None and src.read(0.1) is not None
    with pytest.raises(SourceError, match="grab failed.*unplugged"):
        src.read(0.1)


def test_read_before_open(sl):
    with pytest.raises(SourceError, match="before open"):
        ZedSource(dataclasses.replace(CameraConfig()), Clock()).read(0.1)
