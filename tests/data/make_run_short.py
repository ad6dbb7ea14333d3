"""Regenerate tests/data/run-short: one second of the simple simulated world through the real pipeline.

    python tests/data/make_run_short.py        (from the repository root)

Records a run with the same driver the replay tests use (enhancer 'none', fusion on, 96x54
frames, the frames stopping for the last 6 ticks so the stale announcement is in it), then
blesses it: reference.json = the replayed messages. Only needed when the recording format
changes; when the pipeline's output changes on purpose, re-bless instead:
``companion replay tests/data/run-short --no-log --bless``.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from companion.config import replace  # noqa: E402
from companion.logs.replay import replay_run, write_reference  # noqa: E402
from sitl.simple_world import ZED_640x360  # noqa: E402
from tests.test_replay import _cfg, record_run  # noqa: E402

DEST = Path(__file__).resolve().parent / "run-short"


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        # Small frames keep the fixture small; fewer points per sector are needed at this size.
        cfg = replace(_cfg(), obstacle={"min_points": 4})
        run = record_run(Path(tmp), cfg, n_frames=20, stale_after=14, intrinsics=ZED_640x360.scaled(96, 54))
        if DEST.exists():
            shutil.rmtree(DEST)
        shutil.move(str(run), DEST)
    result = replay_run(DEST)
    assert result.outputs == result.recorded, "the fresh recording does not replay identically"
    write_reference(result, ignore=[], tolerance={})
    size = sum(p.stat().st_size for p in DEST.rglob("*") if p.is_file())
    print(f"{DEST}: {size / 1e3:.0f} KB, " + ", ".join(f"{k} {len(v)}" for k, v in result.outputs.items()))


if __name__ == "__main__":
    main()
