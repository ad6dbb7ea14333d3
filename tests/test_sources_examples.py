"""The companion.toml examples in docs/examples load with the declared configuration."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.config import load_config
from companion.fusion import ScaleFusion
from companion.sources.lidarlite import LidarLiteSource
from companion.sources.mavlink_range import MavlinkRangeSource
from companion.sources.uvc import UvcSource
from companion.sources.zed import ZedSource

EXAMPLES = Path(__file__).parent.parent / "docs" / "examples"


def test_zed_sdk_with_lidarlite_on_the_companion():
    cfg = load_config(EXAMPLES / "zed_sdk_lidarlite_companion.toml")
    assert (cfg.camera.source, cfg.rangefinder.source, cfg.rangefinder.i2c_bus) == ("zed", "lidarlite", 8)
    assert cfg.link.url == "/dev/ttyTHS0,921600"
    ZedSource(cfg.camera)
    assert LidarLiteSource(cfg.rangefinder).forward_to_autopilot is True
    ScaleFusion(cfg.fusion, cfg.rangefinder, cfg.camera)


def test_uvc_with_lidarlite_on_the_pixhawk():
    cfg = load_config(EXAMPLES / "uvc_lidarlite_pixhawk.toml")
    assert (cfg.camera.source, cfg.rangefinder.source) == ("uvc", "mavlink")
    assert cfg.camera.calibration_file.endswith(".conf")
    UvcSource(cfg.camera)
    assert MavlinkRangeSource(None, cfg.rangefinder).forward_to_autopilot is False


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("*.toml")))
def test_every_example_loads(path):
    load_config(path)
