"""Where the shared real data lies (``../shared`` beside the repository, as in CI), and a poll helper."""

import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


def wait_for(pred, timeout_s: float = 3.0) -> bool:
    """Poll ``pred`` every 10 ms until it holds or ``timeout_s`` passes; returns its last value."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()
