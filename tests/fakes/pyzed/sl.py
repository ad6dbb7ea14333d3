"""Fake ``pyzed.sl``: the few names companion/sources/zed.py uses, with the SDK's behaviour.

- Units follow ``InitParameters.coordinate_units`` (default MILLIMETER, as the real SDK), so a source
  that forgets to ask for metres gets depth 1000x too large.
- ``get_data()`` returns a view of a buffer the next grab overwrites, as the real Mat does.
- Depth: a plane ``FAKE.depth_m`` (default 2.5 m) with NaN/-inf/+inf in the first row's corners.
- SVO: ``set_from_svo_file`` replays ``FAKE.svo_frames`` frames, then END_OF_SVOFILE_REACHED.
- Live: ``FAKE.present = False`` -> CAMERA_NOT_DETECTED at open; ``FAKE.unplug_after = n`` -> grab n+1
  fails with CAMERA_NOT_DETECTED.
- Timestamps: nanoseconds since the epoch, ``FAKE.t0_ns`` + frame / fps.
"""

from __future__ import annotations

import enum
import os
from types import SimpleNamespace

import numpy as np


class _Fake:
    def reset(self):
        self.present = True
        self.svo_frames = 5
        self.unplug_after = None
        self.depth_m = 2.5
        self.t0_ns = 1_700_000_000_000_000_000
        self.last_init = None
        self.last_runtime = None


FAKE = _Fake()
FAKE.reset()


class ERROR_CODE(enum.Enum):
    SUCCESS = 0
    FAILURE = 1
    CAMERA_NOT_DETECTED = 2
    INVALID_SVO_FILE = 3
    END_OF_SVOFILE_REACHED = 4

    def __str__(self):
        return {0: "Success", 1: "Failure", 2: "Camera not detected", 3: "Invalid SVO file",
                4: "End of SVO file reached"}[self.value]


class RESOLUTION(enum.Enum):
    HD2K = (2208, 1242)
    HD1080 = (1920, 1080)
    HD720 = (1280, 720)
    VGA = (672, 376)


class DEPTH_MODE(enum.Enum):
    NONE = 0
    PERFORMANCE = 1
    QUALITY = 2
    ULTRA = 3
    NEURAL = 4


class UNIT(enum.Enum):
    MILLIMETER = 1000.0
    CENTIMETER = 100.0
    METER = 1.0


class MEASURE(enum.Enum):
    DEPTH = 1


class VIEW(enum.Enum):
    LEFT = 0
    RIGHT = 1


class MEM(enum.Enum):
    CPU = 1


class TIME_REFERENCE(enum.Enum):
    IMAGE = 0
    CURRENT = 1


class Resolution:
    def __init__(self, width=0, height=0):
        self.width, self.height = width, height


class InitParameters:
    def __init__(self):
        self.camera_resolution = RESOLUTION.HD720
        self.camera_fps = 0
        self.depth_mode = DEPTH_MODE.PERFORMANCE
        self.coordinate_units = UNIT.MILLIMETER
        self.depth_minimum_distance = -1.0
        self.depth_maximum_distance = -1.0
        self.svo_real_time_mode = False
        self.svo_input_filename = None

    def set_from_svo_file(self, path):
        self.svo_input_filename = path


class RuntimeParameters:
    def __init__(self):
        self.confidence_threshold = 95
        self.texture_confidence_threshold = 100


class Mat:
    def __init__(self):
        self._data = None

    def get_data(self):
        return self._data


class Timestamp:
    def __init__(self, ns):
        self._ns = ns

    def get_nanoseconds(self):
        return self._ns


class Camera:
    def __init__(self):
        self._open, self._frame, self._init = False, 0, None
        self._depth_buf = None

    def open(self, init):
        FAKE.last_init = init
        if init.svo_input_filename is not None:
            if not os.path.isfile(init.svo_input_filename):
                return ERROR_CODE.INVALID_SVO_FILE
        elif not FAKE.present:
            return ERROR_CODE.CAMERA_NOT_DETECTED
        self._open, self._init, self._frame = True, init, 0
        return ERROR_CODE.SUCCESS

    def close(self):
        self._open = False

    def grab(self, runtime):
        FAKE.last_runtime = runtime
        if not self._open:
            return ERROR_CODE.FAILURE
        if self._init.svo_input_filename is not None and self._frame >= FAKE.svo_frames:
            return ERROR_CODE.END_OF_SVOFILE_REACHED
        if FAKE.unplug_after is not None and self._frame >= FAKE.unplug_after:
            return ERROR_CODE.CAMERA_NOT_DETECTED
        self._frame += 1
        return ERROR_CODE.SUCCESS

    def _fps(self):
        return self._init.camera_fps or 30

    def get_timestamp(self, ref):
        return Timestamp(FAKE.t0_ns + int(self._frame * 1e9 / self._fps()))

    def _size(self, res):
        w, h = self._init.camera_resolution.value
        if res is not None and res.width > 0:
            w, h = res.width, res.height
        return w, h

    def retrieve_measure(self, mat, measure, mem=MEM.CPU, resolution=None):
        w, h = self._size(resolution)
        if self._depth_buf is None or self._depth_buf.shape != (h, w):
            self._depth_buf = np.empty((h, w), np.float32)
        self._depth_buf[:] = FAKE.depth_m * self._init.coordinate_units.value
        self._depth_buf[0, 0], self._depth_buf[0, 1], self._depth_buf[0, 2] = np.nan, -np.inf, np.inf
        mat._data = self._depth_buf                      # a view the next grab overwrites
        return ERROR_CODE.SUCCESS

    def retrieve_image(self, mat, view, mem=MEM.CPU, resolution=None):
        w, h = self._size(resolution)
        img = np.zeros((h, w, 4), np.uint8)
        img[..., 0] = 30 if view == VIEW.LEFT else 60   # B
        img[..., 1] = 120                               # G
        img[..., 2] = 200                               # R
        img[..., 3] = 255
        mat._data = img
        return ERROR_CODE.SUCCESS

    def get_camera_information(self, resolution=None):
        w, h = self._init.camera_resolution.value
        f = 528.0 * w / 1280.0
        left = SimpleNamespace(fx=f, fy=f, cx=(w - 1) / 2 + 1.5, cy=(h - 1) / 2 - 0.5, h_fov=0.0, v_fov=0.0)
        baseline = 0.1199 * self._init.coordinate_units.value

        class Calib:
            left_cam = left
            right_cam = left

            def get_camera_baseline(self):
                return baseline

        conf = SimpleNamespace(calibration_parameters=Calib(), resolution=Resolution(w, h), fps=self._fps())
        return SimpleNamespace(camera_configuration=conf, serial_number=12345678)
