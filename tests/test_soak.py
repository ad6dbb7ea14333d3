"""Soak: `companion run` (simulated camera and laser, recording on) against the fake autopilot
for 60 s in CI, sampling its RSS: zero errors, no contract violation, memory growth < 5 MB
after warm-up.

The long version (docs/reliability.md) is the same test for longer, frames recorded too:
    COMPANION_SOAK_S=1800 COMPANION_SOAK_FRAMES=1 pytest tests/test_soak.py -s
"""

from __future__ import annotations

import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from companion.commands.bench import rss_mb
from sitl.fake_autopilot import FakeAutopilot
from tests.test_daemon import free_port
from tests.test_process import run_dirs

SOAK_S = float(os.environ.get("COMPANION_SOAK_S", "60"))
# The allocator's per-thread arenas fill up to their working size over the first minutes (measured:
# RSS rises ~5 MB over 5 min, then stays flat to the kB); a leak keeps growing after that.
WARMUP_S = 20.0 if SOAK_S <= 120 else 300.0
FRAMES = os.environ.get("COMPANION_SOAK_FRAMES", "0") == "1"


def test_soak_memory_flat_and_no_errors(tmp_path):
    port = free_port()
    log_dir = tmp_path / "runs"
    args = [sys.executable, "-m", "companion", "run", "--mavlink", f"udpout:127.0.0.1:{port}",
            "--set", 'camera.source="sim"', "--set", 'rangefinder.source="sim"', "--set", 'enhancer.name="none"',
            "--set", f'log.dir="{log_dir}"', "--set", f"log.replay_frames={'true' if FRAMES else 'false'}",
            "--set", "log.disk_budget_mb=50", "--duration", str(SOAK_S), "--quiet"]
    samples: list[tuple[float, float]] = []
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="ardupilot", record_max=2000) as fake:
        proc = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        t0 = time.monotonic()
        try:
            while proc.poll() is None:
                mb = rss_mb(proc.pid)
                if math.isfinite(mb):                # NaN once the process is gone
                    samples.append((time.monotonic() - t0, mb))
                time.sleep(1.0)
            out = proc.stdout.read().decode()
        finally:
            if proc.poll() is None:
                proc.kill()
        summary = fake.summary()
    assert proc.returncode == 0, out
    # Growth = steady level at the end minus the steady level after warm-up (medians of the first and
    # last fifth of the measured part, as `companion bench` does); a leak moves the median, a transient
    # allocation (a frame chunk being compressed, a burst in the recorder's queue) only the peak.
    after = [mb for t, mb in samples if t > WARMUP_S]
    fifth = max(1, len(after) // 5)
    base, end = statistics.median(after[:fifth]), statistics.median(after[-fifth:])
    growth, peak = end - base, max(after) - base
    if os.environ.get("COMPANION_SOAK_SAMPLES"):
        Path(os.environ["COMPANION_SOAK_SAMPLES"]).write_text(json.dumps(samples))
    print(f"soak {SOAK_S:.0f} s: RSS {base:.1f} MB after warm-up, {end:.1f} MB at the end, growth "
          f"{growth:.2f} MB, peak +{peak:.2f} MB; samples (s, MB): "
          + ", ".join(f"{t:.0f}:{mb:.1f}" for t, mb in samples[:: max(1, len(samples) // 12)]))
    (run,) = run_dirs(log_dir)
    events = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
    errors = [e for e in events if e["kind"] in ("error", "start_failed")]
    assert errors == [], errors[:5]
    line = next(x for x in out.splitlines() if x.startswith("errors"))
    assert line.split(None, 1)[1].strip() == "{}", line
    stats = events[-1]["stats"]
    assert events[-1]["kind"] == "stop" and stats["write_errors"] == 0 and stats["records_dropped"] == 0
    assert summary["violations"] == []
    assert summary["messages"]["OBSTACLE_DISTANCE"]["count"] > 15 * (SOAK_S - 5)
    assert growth < 5.0, f"RSS grew {growth:.2f} MB"
    assert peak < 20.0, f"RSS peaked {peak:.2f} MB above its post-warm-up level"
