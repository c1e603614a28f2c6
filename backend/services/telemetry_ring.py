"""The two channels from a session's loop process to its recorder process, neither of which can
make the loop wait.

``TelemetryRing``: one row per tick in shared memory (`multiprocessing.shared_memory`), single
producer (the loop), single consumer (the recorder). The loop writes row k into slot
``k mod capacity`` and every :data:`PUBLISH_EVERY_TICKS` ticks publishes the count of rows
written, then posts a semaphore; the recorder consumes the semaphore before it reads the count,
so on any CPU the rows it then reads are whole (the semaphore's post and wait are the memory
barriers; the loop never waits on it). The recorder writes back how far it has read; the loop
refuses to overwrite an unread row (see :meth:`TelemetryRing.room`).

``FrameWriter`` / ``FrameReader``: length-prefixed pickles over a pipe whose write end is
non-blocking. Whatever the pipe cannot take now waits in the writer's buffer and goes out at a
later tick: events, replies and status never block the loop, and none is dropped.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import pickle
import select
import struct
import time
from multiprocessing import shared_memory
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: int64 header slots: rows published (loop), rows read (recorder), stop request (recorder →
#: loop: the signal number the recorder received), row width (loop).
PUBLISHED, READ, STOP_REQUEST, WIDTH = 0, 1, 2, 3
HEADER_INT64 = 8
HEADER_BYTES = HEADER_INT64 * 8
#: Ring size: at ~130 float64 columns, about 16 s of 1 kHz rows: the recorder may fall that far
#: behind (a stalled disk, a busy host) before the loop must stop for want of a place to record.
RING_BYTES = 16 * 1024 * 1024
PUBLISH_EVERY_TICKS = 10
#: Linux F_SETPIPE_SZ: a 1 MiB pipe holds minutes of events and status.
_F_SETPIPE_SZ = 1031
PIPE_BYTES = 1024 * 1024
_LEN = struct.Struct("<I")


class TelemetryRing:
    """A shared-memory ring of float64 rows (see the module doc). Create it with :meth:`create`,
    open it elsewhere with :meth:`attach`."""

    def __init__(self, shm: shared_memory.SharedMemory) -> None:
        self.shm = shm
        self.header: NDArray[np.int64] = np.ndarray((HEADER_INT64,), np.int64, shm.buf, 0)
        self.rows: NDArray[np.float64] | None = None
        self.capacity = 0
        self._read = 0

    @classmethod
    def create(cls, size_bytes: int = RING_BYTES) -> TelemetryRing:
        shm = shared_memory.SharedMemory(create=True, size=HEADER_BYTES + size_bytes)
        ring = cls(shm)
        ring.header[:] = 0
        return ring

    @classmethod
    def attach(cls, name: str) -> TelemetryRing:
        return cls(shared_memory.SharedMemory(name=name))

    @property
    def name(self) -> str:
        return self.shm.name

    def configure(self, width: int) -> int:
        """Rows of ``width`` float64 from now on (the loop sets it, once); the capacity."""
        capacity = (self.shm.size - HEADER_BYTES) // (8 * width)
        if capacity < 2 * PUBLISH_EVERY_TICKS:
            raise ValueError(f"a ring of {self.shm.size} bytes cannot hold rows of {width}")
        self.rows = np.ndarray((capacity, width), np.float64, self.shm.buf, HEADER_BYTES)
        self.rows[:] = 0.0  # touched now (page faults), not by the loop's first pass
        self.capacity = capacity
        self.header[WIDTH] = width
        return capacity

    def view(self) -> None:
        """The recorder's side of :meth:`configure`: the rows the loop set up."""
        width = int(self.header[WIDTH])
        self.capacity = (self.shm.size - HEADER_BYTES) // (8 * width)
        self.rows = np.ndarray((self.capacity, width), np.float64, self.shm.buf, HEADER_BYTES)

    # -- the loop's side -------------------------------------------------------------------
    def room(self, k: int) -> bool:
        """Whether row ``k`` may be written: its slot is read (a stale read count only makes
        this more cautious)."""
        return k - int(self.header[READ]) < self.capacity

    def slot(self, k: int) -> NDArray[np.float64]:
        assert self.rows is not None
        return self.rows[k % self.capacity]

    def publish(self, count: int, post: Any) -> None:
        """Rows ``< count`` are written: say so, then post (the barrier before the reader)."""
        self.header[PUBLISHED] = count
        post()

    def stop_request(self) -> int:
        return int(self.header[STOP_REQUEST])

    # -- the recorder's side ---------------------------------------------------------------
    def request_stop(self, signum: int) -> None:
        self.header[STOP_REQUEST] = signum

    def published(self) -> int:
        return int(self.header[PUBLISHED])

    def take(self, upto: int) -> NDArray[np.float64]:
        """Rows read so far .. ``upto`` (a copy, in order); marks them read."""
        assert self.rows is not None
        start = self._read
        if upto <= start:
            return self.rows[:0].copy()
        if upto - start > self.capacity:  # the loop refuses this (room); a bug if it happens
            raise RuntimeError(f"telemetry ring overrun: {upto - start} rows > {self.capacity}")
        idx = np.arange(start, upto) % self.capacity
        out = self.rows[idx]  # fancy indexing: a copy
        self._read = upto
        self.header[READ] = upto
        return out

    @property
    def read_count(self) -> int:
        return self._read

    def close(self, *, unlink: bool = False) -> None:
        """Unmap (and with ``unlink`` free) the ring. Unlinking is the last reader's job: the
        recorder's, or the server's when the recorder died."""
        self.close_mapping()
        if unlink:
            self.unlink()

    def close_mapping(self) -> None:
        self.rows = None
        self.header = np.zeros(HEADER_INT64, np.int64)  # drop the views before the mapping
        with contextlib.suppress(BufferError, OSError):
            self.shm.close()

    def unlink(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.shm.unlink()


def widen_pipe(fd: int) -> None:
    """Best effort: a 1 MiB pipe buffer (Linux)."""
    with contextlib.suppress(OSError, ValueError):
        fcntl.fcntl(fd, _F_SETPIPE_SZ, PIPE_BYTES)


class FrameWriter:
    """Length-prefixed pickles to a pipe without ever blocking (see the module doc).
    ``broken``: the reader is gone (EPIPE): frames are kept no more."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        os.set_blocking(fd, False)
        widen_pipe(fd)
        self._pending = bytearray()
        self.broken = False

    @property
    def pending_bytes(self) -> int:
        return len(self._pending)

    def send(self, obj: Any) -> None:
        if self.broken:
            return
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        self._pending += _LEN.pack(len(data))
        self._pending += data
        self.flush()

    def flush(self) -> None:
        """Write what the pipe takes now."""
        while self._pending and not self.broken:
            try:
                n = os.write(self.fd, self._pending)
            except BlockingIOError:
                return
            except (BrokenPipeError, OSError):
                self.broken = True
                self._pending.clear()
                return
            del self._pending[:n]

    def close(self, timeout_s: float = 5.0) -> None:
        """Write everything (waiting now: the loop is over), then close the pipe."""
        deadline = time.monotonic() + timeout_s
        while self._pending and not self.broken and time.monotonic() < deadline:
            self.flush()
            if self._pending:
                with contextlib.suppress(OSError, ValueError):
                    select.select([], [self.fd], [], 0.05)
        with contextlib.suppress(OSError):
            os.close(self.fd)


class FrameReader:
    """The recorder's end: :meth:`read` returns the frames that have arrived (``eof`` once the
    writer has closed and all is read)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        os.set_blocking(fd, False)
        self._buf = bytearray()
        self.eof = False

    def wait(self, timeout_s: float) -> None:
        """Until something can be read (or ``timeout_s``)."""
        if not self.eof:
            with contextlib.suppress(OSError, ValueError):
                select.select([self.fd], [], [], timeout_s)

    def read(self) -> list[Any]:
        while not self.eof:
            try:
                chunk = os.read(self.fd, PIPE_BYTES)
            except BlockingIOError:
                break
            except OSError:
                chunk = b""
            if not chunk:
                self.eof = True
                break
            self._buf += chunk
        out = []
        while len(self._buf) >= _LEN.size:
            (n,) = _LEN.unpack_from(self._buf)
            if len(self._buf) < _LEN.size + n:
                break
            out.append(pickle.loads(bytes(self._buf[_LEN.size : _LEN.size + n])))
            del self._buf[: _LEN.size + n]
        return out

    def close(self) -> None:
        with contextlib.suppress(OSError):
            os.close(self.fd)
