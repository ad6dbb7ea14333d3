"""Process settings for the frame loop (companion/realtime.py)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

# A frame's worth of full-image temporaries of a few sizes, in a thread as the pipeline runs them;
# the minor page faults of 50 such frames after 3 warm-up frames.
_FRAME_LOOP = textwrap.dedent("""
    import resource, sys, threading
    import numpy as np
    if sys.argv[1] == "kept":
        from companion.realtime import keep_freed_memory
        print(keep_freed_memory(), file=sys.stderr)
    def frame():
        a = np.ones((360, 640), np.float32); b = np.ones((360, 640), np.float64)
        c = a * 2; d = (b + c).astype(np.float32); return float(np.sqrt(d).sum())
    out = {}
    def body():
        for _ in range(3): frame()
        before = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
        for _ in range(50): frame()
        out["faults"] = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - before
    t = threading.Thread(target=body); t.start(); t.join()
    print(out["faults"])
""")


def _faults(mode: str) -> tuple[int, str]:
    done = subprocess.run([sys.executable, "-c", _FRAME_LOOP, mode], capture_output=True, text=True, timeout=60,
                          check=True)
    return int(done.stdout.strip()), done.stderr.strip()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_freed_memory_is_kept_so_a_frame_loop_stops_faulting_pages_in():
    plain, _ = _faults("plain")
    kept, said = _faults("kept")
    assert said.startswith("glibc keeps freed memory")
    assert plain > 50 * 200          # glibc hands the images back and faults them in again, every frame
    assert kept < plain / 20


def test_the_setting_is_applied_once_and_reported():
    from companion import realtime
    first = realtime.keep_freed_memory()
    assert realtime.keep_freed_memory() == first == realtime.allocator_state()
