"""Files depth source: 16-bit PNG (mm), .npy (m), PFM (m), optional images, sidecar intrinsics."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from companion.config import CameraConfig
from companion.errors import SourceError
from companion.sources.files import FilesSource, read_pfm, write_pfm


class Clock:
    def __init__(self):
        self.t = 10.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += max(0.0, dt)


def make_folder(tmp_path, w=320, h=180, fps=20):
    (tmp_path / "depth").mkdir()
    (tmp_path / "left").mkdir()
    (tmp_path / "intrinsics.json").write_text(json.dumps(
        {"fx": 132.0, "fy": 132.0, "cx": 159.5, "cy": 89.5, "width": w, "height": h, "baseline_m": 0.12,
         "fps": fps}))
    yy, xx = np.mgrid[0:h, 0:w]
    truth = (1.0 + xx / w + yy / h).astype(np.float32)          # 1 .. 3 m
    mm = np.round(truth * 1000).astype(np.uint16)
    mm[:10, :10] = 0                                             # no depth
    cv2.imwrite(str(tmp_path / "depth" / "000.png"), mm)
    npy = truth.copy()
    npy[0, 0] = np.nan
    npy[0, 1] = np.inf
    np.save(tmp_path / "depth" / "001.npy", npy)
    write_pfm(tmp_path / "depth" / "002.pfm", truth)
    cv2.imwrite(str(tmp_path / "left" / "000.png"), (xx % 256).astype(np.uint8))
    return truth


def test_reads_each_format_in_order_resampled_and_paced(tmp_path):
    truth = make_folder(tmp_path)
    clock = Clock()
    src = FilesSource(CameraConfig(source="files", path=str(tmp_path), mount_pitch_deg=-3.0), clock, clock.sleep)
    src.open()
    frames = []
    while (f := src.read(1.0)) is not None:
        frames.append(f)
    assert src.finished and len(frames) == 3 and [f.seq for f in frames] == [0, 1, 2]
    assert np.allclose(np.diff([f.t_s for f in frames]), 1 / 20)
    for f in frames:
        assert f.depth_m.shape == (360, 640) and f.intrinsics.width == 640
        assert f.intrinsics.fx == pytest.approx(264.0) and f.intrinsics.cx == pytest.approx(319.5)
        assert f.mount.pitch_deg == -3.0 and f.source == "files"
    up = cv2.resize(truth, (640, 360), interpolation=cv2.INTER_NEAREST)
    png = frames[0].depth_m
    assert np.isnan(png[:20, :20]).all()                         # PNG 0 -> no depth
    np.testing.assert_allclose(png[40:, 40:], up[40:, 40:], atol=0.0006)   # millimetre quantisation
    assert np.isnan(frames[1].depth_m[0, 0]) and np.isposinf(frames[1].depth_m[0, 2])
    np.testing.assert_array_equal(frames[2].depth_m, up)           # PFM exact, rows in the right order
    assert frames[0].left_grey.shape == (360, 640) and frames[1].left_grey is None


def test_pfm_roundtrip_and_byte_order(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    write_pfm(tmp_path / "a.pfm", a)
    np.testing.assert_array_equal(read_pfm(tmp_path / "a.pfm"), a)
    big = b"Pf\n4 3\n1.0\n" + np.ascontiguousarray(a[::-1]).astype(">f4").tobytes()
    (tmp_path / "b.pfm").write_bytes(big)
    np.testing.assert_array_equal(read_pfm(tmp_path / "b.pfm"), a)


@pytest.mark.parametrize("damage,message", [
    (lambda p: (p / "intrinsics.json").unlink(), "no intrinsics.json"),
    (lambda p: (p / "intrinsics.json").write_text('{"fx": "x"}'), "key 'fx' = 'x' must be a number"),
    (lambda p: (p / "intrinsics.json").write_text("{oops"), "is not valid"),
    (lambda p: (p / "depth" / "003.pfm").write_bytes(b"Pf\n4 3\n-1.0\n\x00\x00"), "003.pfm' is truncated"),
    (lambda p: (p / "depth" / "003.pfm").write_bytes(b"P6 junk"), "is not a PFM file"),
    (lambda p: cv2.imwrite(str(p / "depth" / "003.png"), np.zeros((180, 320), np.uint8)),
     "003.png' must be a 16-bit"),
    (lambda p: np.save(p / "depth" / "003.npy", np.zeros((90, 160), np.float32)), r"003.npy' is 160x90"),
])
def test_bad_files_are_named(tmp_path, damage, message):
    make_folder(tmp_path)
    damage(tmp_path)
    clock = Clock()
    src = FilesSource(CameraConfig(source="files", path=str(tmp_path)), clock, clock.sleep)
    with pytest.raises(SourceError, match=message):
        src.open()
        while src.read(1.0) is not None:
            pass


def test_missing_folder_and_path():
    with pytest.raises(SourceError, match="needs camera.path"):
        FilesSource(CameraConfig(source="files")).open()
    with pytest.raises(SourceError, match="'/nonexistent/run' does not exist"):
        FilesSource(CameraConfig(source="files", path="/nonexistent/run")).open()


def test_timeout_shorter_than_frame_period_returns_none(tmp_path):
    make_folder(tmp_path, fps=2)
    clock = Clock()
    src = FilesSource(CameraConfig(source="files", path=str(tmp_path)), clock, clock.sleep)
    src.open()
    assert src.read(0.1) is not None
    assert src.read(0.1) is None                                 # next is due in 0.5 s
    assert src.read(1.0) is not None
