"""Companion: low-light stereo obstacle avoidance for ArduPilot and PX4.

The public surface is small on purpose; everything else is internal and may change.
"""

from .config import Config, load_config
from .errors import (CompanionError, ConfigError, DataError, LinkError, LogError, ModelError,
                     SourceError, SourceUnavailable)
from .frame import Attitude, DepthFrame, Intrinsics, Mount, RangeSample

__version__ = "0.1.0"

__all__ = [
    "Attitude", "CompanionError", "Config", "ConfigError", "DataError", "DepthFrame", "Intrinsics",
    "LinkError", "LogError", "ModelError", "Mount", "RangeSample", "SourceError", "SourceUnavailable",
    "__version__", "load_config",
]
