"""The geometry's per-pixel tables built ahead in a process of their own.

``geometry.prepare_tables_async`` (ahead.py) builds a frame's tables while the fusion runs. On a thread
that overlapped nothing: both are Python driving numpy, and the GIL serialises them. On the 2-core AMD
host a 3 ms build beside the fusion made the fusion 3.5 ms slower; the same builds in another process
slowed it by 0.5-1 ms (measured, docs/performance.md). So the build runs in a worker process that writes
the tables straight into shared memory, and the pipeline thread only waits for its reply.

Parent side: :class:`TableProcess`, one per process, started by the geometry on first use and gone at
exit (the worker reads EOF when this process's end of its pipe closes, however it ends). Worker side:
``python -m companion.geometry.proc PATH HEIGHT WIDTH SLOTS``, the slots being views of the shared file.
Messages both ways are length-prefixed pickles; the worker builds with the same code (tables.py) and the
same row blocks as the call itself, so its tables are the same bits (tests/test_geometry.py checks).
"""

from __future__ import annotations

import logging
import mmap
import os
import pickle
import signal
import struct
import subprocess
import sys
import tempfile
import threading
from concurrent.futures import Future

import numpy as np

from .tables import BLOCK_ROWS, Scratch, TableBuilder, Tables, bins_per_element, build_tables, phase_is_accurate

log = logging.getLogger("companion.geometry")

_LEN = struct.Struct("<I")
_ARRAYS = 3                   # base, k100, r_band: float32 HxW each


def _views(buf, h: int, w: int, slots: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Each slot's three float32 HxW arrays, as views of the shared buffer."""
    flat = np.frombuffer(buf, dtype=np.float32, count=slots * _ARRAYS * h * w)
    return [tuple(flat[(s * _ARRAYS + k) * h * w:(s * _ARRAYS + k + 1) * h * w].reshape(h, w)
                  for k in range(_ARRAYS)) for s in range(slots)]


def _send(stream, msg) -> None:
    data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_LEN.pack(len(data)) + data)
    stream.flush()


def _recv(stream):
    """The next message, or None at EOF."""
    head = stream.read(_LEN.size)
    if len(head) < _LEN.size:
        return None
    (n,) = _LEN.unpack(head)
    data = stream.read(n)
    return pickle.loads(data) if len(data) == n else None


def _shared_file(size: int) -> tuple[str, mmap.mmap]:
    """A file of ``size`` bytes, its blocks allocated now, mapped: in /dev/shm (memory) where there is
    room, else in the temporary folder. Allocated up front because a tmpfs that fills up later (a
    container's 64 MB /dev/shm) answers a write with SIGBUS instead of an error."""
    folders = (["/dev/shm"] if os.path.isdir("/dev/shm") else []) + [None]
    last: OSError | None = None
    for folder in folders:
        try:
            fd, path = tempfile.mkstemp(prefix="companion-tables-", dir=folder)
        except OSError as e:                        # not writable here (a read-only /dev/shm)
            last = e
            continue
        try:
            if hasattr(os, "posix_fallocate"):
                os.posix_fallocate(fd, 0, size)
            else:
                os.ftruncate(fd, size)
            return path, mmap.mmap(fd, size)
        except OSError as e:
            last = e
            os.unlink(path)
        finally:
            os.close(fd)
    raise last or OSError("no folder for the shared tables")


class TableProcess:
    """The worker process and ``slots`` shared table slots for images of ``shape``.

    ``submit`` hands a build to the worker and returns a Future of its reply ``(ok, slot, error)``;
    ``release`` gives a slot back once nothing refers to its tables. Not ready (still starting) or dead
    (it exited): ``submit`` returns None and the caller builds elsewhere.
    """

    def __init__(self, shape: tuple[int, int], slots: int):
        self.shape, self.slots = shape, slots
        h, w = shape
        size = slots * _ARRAYS * h * w * 4
        self._path, self._mm = _shared_file(size)
        self.tables = _views(self._mm, h, w, slots)
        self._free = list(range(slots))
        self._pending: dict[int, Future] = {}
        self._next_id = 0
        self._lock = threading.Lock()
        self.ready = threading.Event()
        self.dead = False
        self._closing = False
        env = dict(os.environ)
        # The worker imports this package from wherever this process did.
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", "companion.geometry.proc", self._path, str(h),
                                           str(w), str(slots)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                          env=env, start_new_session=True)   # no terminal's Ctrl-C
        except OSError:
            self._unlink()
            raise
        self._reader = threading.Thread(target=self._read, name="companion-geometry-proc", daemon=True)
        self._reader.start()

    # --- parent side -----------------------------------------------------------------------------
    def submit(self, request: tuple) -> "Future | None":
        """Send ``request`` (everything but the slot) to be built into a free slot; None if the worker is
        not ready, is dead, or every slot is taken."""
        with self._lock:
            if self.dead or not self.ready.is_set() or not self._free:
                return None
            slot = self._free.pop()
            req_id, self._next_id = self._next_id, self._next_id + 1
            fut: Future = Future()
            self._pending[req_id] = fut
            try:
                _send(self._proc.stdin, (req_id, slot) + request)
            except (OSError, ValueError):            # the worker is gone
                del self._pending[req_id]
                self._free.append(slot)
                self.dead = True
                return None
        return fut

    def release(self, slot: int) -> None:
        with self._lock:
            if slot not in self._free:
                self._free.append(slot)

    @property
    def pid(self) -> int:
        return self._proc.pid

    def free_slots(self) -> int:
        with self._lock:
            return len(self._free)

    def close(self) -> None:
        """Stop the worker (it exits at EOF) and drop the shared file's name."""
        with self._lock:
            self.dead = self._closing = True
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        try:
            self._proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
        self._unlink()

    def _unlink(self) -> None:
        try:
            os.unlink(self._path)
        except OSError:
            pass

    def _read(self) -> None:
        """Replies from the worker: 'ready' once, then one per build; EOF marks it dead."""
        while True:
            try:
                msg = _recv(self._proc.stdout)
            except (OSError, ValueError, pickle.UnpicklingError, EOFError):
                msg = None
            if msg is None:
                break
            if msg[0] == "ready":
                self._unlink()                    # both sides have it mapped; nothing is left behind
                self.ready.set()
                log.info("geometry tables built ahead in process %d", self._proc.pid)
                continue
            _, req_id, ok, slot, err = msg
            with self._lock:
                fut = self._pending.pop(req_id, None)
            if fut is not None:
                fut.set_result((ok, slot, err))
        with self._lock:
            self.dead = True
            pending, self._pending = self._pending, {}
        self._unlink()
        if not self.ready.is_set():
            log.warning("geometry table process did not start (exit code %s): tables are built on a thread",
                        self._proc.poll())
        elif not self._closing:
            log.warning("geometry table process %d exited (code %s): tables are built on a thread",
                        self._proc.pid, self._proc.wait())
        for fut in pending.values():
            fut.set_result((False, None, "geometry table process exited"))


# --- worker side ---------------------------------------------------------------------------------
def main(argv: list[str]) -> int:
    # A service stop (systemd signals the whole group) or a Ctrl-C is for the daemon: it closes this
    # worker's pipe on its way out, and the worker leaves at EOF, after the daemon's last frame.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    path, h, w, slots = argv[0], int(argv[1]), int(argv[2]), int(argv[3])
    with open(path, "r+b") as f:
        mm = mmap.mmap(f.fileno(), slots * _ARRAYS * h * w * 4)
    tables = _views(mm, h, w, slots)
    scratch = Scratch((min(BLOCK_ROWS, h), w))
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    phase_is_accurate()                            # its one-off check (25 ms) before the first frame, not in it
    _send(out, ("ready",))
    while True:
        msg = _recv(inp)
        if msg is None:                            # the parent closed its end, or is gone
            return 0
        req_id, slot, intr, mount, roll, pitch, layout, cfg, halves = msg
        try:
            base, k100, r_band = tables[slot]
            t = Tables(base, k100, r_band, bins_per_element(cfg))
            build_tables(TableBuilder(intr, mount, roll, pitch, layout, cfg, t.nbins), scratch, t, halves)
            reply = ("done", req_id, True, slot, "")
        except Exception as e:  # noqa: BLE001 - reported to the parent, which builds on its own
            reply = ("done", req_id, False, slot, f"{type(e).__name__}: {e}")
        _send(out, reply)


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except BrokenPipeError:                           # the parent went away mid-reply: nothing to say
        sys.exit(0)
