"""One error hierarchy for the whole companion.

    CompanionError            base; the CLI catches it once and prints a one-line message
    ├── ConfigError           a bad configuration key, value or file
    ├── SourceError           a depth or range source could not be opened or read
    │   └── SourceUnavailable the backing library or device is absent (e.g. no ZED SDK)
    ├── LinkError             the MAVLink connection could not be opened or used
    ├── ModelError            weights missing, corrupt, or for another architecture
    ├── LogError              a file that is not a log, or a run folder that is damaged
    └── DataError             a dataset folder or file in the wrong layout

Foreign exceptions (OSError, serial.SerialException, torch errors) are mapped
at the boundary with ``raise ... from exc`` so the user sees what was wrong.
"""

from __future__ import annotations


class CompanionError(Exception):
    """Base of every error the companion raises on purpose."""


class ConfigError(CompanionError):
    """A configuration key, value or file was refused."""


class SourceError(CompanionError):
    """A depth or range source failed to open or to deliver."""


class SourceUnavailable(SourceError):
    """The library or device behind a source is not present on this machine."""


class LinkError(CompanionError):
    """The MAVLink connection could not be opened or used."""


class ModelError(CompanionError):
    """Model weights are missing, corrupt or do not match the architecture."""


class LogError(CompanionError):
    """A log file or run folder could not be read."""


class DataError(CompanionError):
    """A dataset is not in the layout the command expects."""
