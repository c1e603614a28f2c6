"""Live telemetry to browsers: one runner subscription per session, fanned out to every
WebSocket client through its own bounded drop-oldest queue.

A slow or stalled browser never slows the control loop (the loop runs in its own process and
its batches reach us through the runner's bounded queue) nor the other browsers (the feed thread
only appends to each client's deque; each client's sender awaits its own socket).

Framing (see docs/CONTRACTS.md, "Live telemetry"): one JSON text header listing the channels,
then binary frames ``<u4 seq, <u2 rows, <u2 cols, <f8 wall_s[rows], <f4 values[rows*cols]``,
and JSON text ``{"type": "status", ...}`` when the live status changes.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

FRAME_HEADER = struct.Struct("<IHH")
DEFAULT_CLIENT_QUEUE = 32  # frames (20 ms each): 0.64 s of backlog before dropping oldest
STATUS_POLL_S = 0.2
STATUS_KEYS = ("status", "mode", "fault", "guidance_pct")


def encode_frame(seq: int, wall_s: NDArray[np.float64], values: NDArray[Any]) -> bytes:
    """One binary frame of ``rows`` samples (see module doc)."""
    wall = np.ascontiguousarray(wall_s, dtype="<f8").reshape(-1)
    vals = np.ascontiguousarray(values, dtype="<f4")
    if vals.ndim != 2 or vals.shape[0] != wall.shape[0]:
        raise ValueError(f"values must be (rows, cols) with rows = {wall.shape[0]}")
    rows, cols = vals.shape
    if rows > 0xFFFF or cols > 0xFFFF:
        raise ValueError(f"frame too large: {rows} rows × {cols} cols")
    return FRAME_HEADER.pack(seq & 0xFFFFFFFF, rows, cols) + wall.tobytes() + vals.tobytes()


def decode_frame(frame: bytes) -> tuple[int, NDArray[np.float64], NDArray[np.float32]]:
    """Inverse of :func:`encode_frame` (tests and benchmarks; the browser decodes in JS)."""
    seq, rows, cols = FRAME_HEADER.unpack_from(frame, 0)
    off = FRAME_HEADER.size
    wall = np.frombuffer(frame, dtype="<f8", count=rows, offset=off)
    vals = np.frombuffer(frame, dtype="<f4", count=rows * cols, offset=off + 8 * rows)
    if len(frame) != off + 8 * rows + 4 * rows * cols:
        raise ValueError("frame length does not match its header")
    return seq, wall, vals.reshape(rows, cols)


class _Batch(Protocol):
    wall_s: NDArray[np.float64]
    values: NDArray[Any]


class _Subscription(Protocol):
    channels: tuple[str, ...]

    @property
    def closed(self) -> bool: ...

    def get(self, timeout_s: float) -> _Batch | None: ...

    def close(self) -> None: ...


class TelemetrySource(Protocol):
    """What the hub needs of the runner (``ProcessSessionRunner`` is one)."""

    def subscribe(self, session_id: int, *, max_queue: int = 64) -> _Subscription: ...

    def live_status(self, session_id: int) -> dict[str, Any] | None: ...


class StreamClient:
    """One browser connection: a bounded queue of outgoing messages, drop-oldest."""

    def __init__(self, loop: asyncio.AbstractEventLoop, max_frames: int) -> None:
        self._loop = loop
        self._queue: deque[bytes | str] = deque(maxlen=max_frames)
        self._wake = asyncio.Event()
        self.ended = False
        self.dropped = 0
        self.sent = 0

    def push(self, message: bytes | str) -> None:
        """Called on the event loop thread (the feed uses ``call_soon_threadsafe``)."""
        if len(self._queue) == self._queue.maxlen:
            self.dropped += 1
        self._queue.append(message)
        self._wake.set()

    def end(self) -> None:
        self.ended = True
        self._wake.set()

    async def next_batch(self) -> list[bytes | str] | None:
        """Everything queued (oldest first), waiting if empty; None once ended and drained."""
        while not self._queue:
            if self.ended:
                return None
            self._wake.clear()
            await self._wake.wait()
        out = list(self._queue)
        self._queue.clear()
        return out


class _SessionFeed:
    """Reads one session's subscription on a thread and fans frames out to its clients."""

    def __init__(self, hub: StreamHub, session_id: int, sub: _Subscription) -> None:
        self.hub = hub
        self.session_id = session_id
        self.sub = sub
        self.channels = tuple(sub.channels)
        self.clients: set[StreamClient] = set()
        self.seq = 0
        self.last_status: dict[str, Any] | None = None
        self.ended = False
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"stream-feed-{session_id}", daemon=True
        )

    def start(self) -> None:
        self._thread.start()

    def header(self) -> str:
        return json.dumps(
            {
                "type": "header",
                "session_id": self.session_id,
                "channels": list(self.channels),
                "frame": "u32 seq, u16 rows, u16 cols, f64 wall_s[rows], f32 values[rows*cols]",
            }
        )

    def _broadcast(self, message: bytes | str) -> None:
        with self.hub._lock:  # connect/disconnect change the set on the event loop thread
            clients = list(self.clients)
        for client in clients:
            self.hub.loop.call_soon_threadsafe(client.push, message)

    def _status_message(self) -> str | None:
        try:
            live = self.hub.source.live_status(self.session_id)
        except Exception:
            return None
        if live is None:
            return None
        key = {k: live.get(k) for k in STATUS_KEYS}
        if key == self.last_status:
            return None
        self.last_status = key
        return json.dumps({"type": "status", **{k: _jsonable(v) for k, v in live.items()}})

    def _run(self) -> None:
        next_status = 0.0
        try:
            while not self._stop.is_set():
                batch = self.sub.get(0.1)
                if batch is not None and len(batch.wall_s):
                    self.seq += 1
                    self._broadcast(encode_frame(self.seq, batch.wall_s, batch.values))
                elif self.sub.closed:
                    break
                now = time.monotonic()
                if now >= next_status:
                    next_status = now + STATUS_POLL_S
                    msg = self._status_message()
                    if msg is not None:
                        self._broadcast(msg)
        finally:
            self.sub.close()
            self.ended = True
            if not self._stop.is_set():
                self._broadcast(json.dumps({"type": "end", "session_id": self.session_id}))
                with self.hub._lock:
                    clients = list(self.clients)
                for client in clients:
                    self.hub.loop.call_soon_threadsafe(client.end)
            self.hub._feed_ended(self)

    def stop(self) -> None:
        self._stop.set()

    def join(self, timeout_s: float) -> None:
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not np.isfinite(v):
        return None
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


class StreamHub:
    """All live streams of one server process (``app.state.stream_hub``)."""

    def __init__(
        self,
        source: TelemetrySource,
        loop: asyncio.AbstractEventLoop,
        *,
        client_queue_frames: int = DEFAULT_CLIENT_QUEUE,
    ) -> None:
        if client_queue_frames < 1:
            raise ValueError(f"client_queue_frames must be >= 1, got {client_queue_frames}")
        self.source = source
        self.loop = loop
        self.client_queue_frames = client_queue_frames
        self._feeds: dict[int, _SessionFeed] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._threads: list[threading.Thread] = []  # every feed thread started (shutdown)

    def _open_feed(self, session_id: int) -> _SessionFeed:
        """The session's feed, subscribing on first use (blocking: call off the loop)."""
        with self._lock:
            if self._closed:
                raise KeyError(session_id)  # shutting down: as if not live
            feed = self._feeds.get(session_id)
            if feed is not None and not feed.ended:
                return feed
            sub = self.source.subscribe(session_id, max_queue=64)  # KeyError: not live
            feed = _SessionFeed(self, session_id, sub)
            self._feeds[session_id] = feed
            self._threads = [t for t in self._threads if t.is_alive()]
            self._threads.append(feed._thread)
            feed.start()
            return feed

    async def connect(self, session_id: int) -> tuple[StreamClient, str]:
        """Register a client; returns it and the header to send first. KeyError if the runner
        does not know the session (not live)."""
        feed = await asyncio.to_thread(self._open_feed, session_id)
        client = StreamClient(self.loop, self.client_queue_frames)
        with self._lock:
            feed.clients.add(client)
            ended = feed.ended
        if ended:
            client.end()
        elif feed.last_status is not None:
            # A (re)connecting client gets the current status at once, not at the next change.
            live = self.source.live_status(session_id)
            if live is not None:
                client.push(json.dumps({"type": "status", **_jsonable(live)}))
        return client, feed.header()

    def disconnect(self, session_id: int, client: StreamClient) -> None:
        with self._lock:
            feed = self._feeds.get(session_id)
            if feed is None:
                return
            feed.clients.discard(client)
            if not feed.clients and not feed.ended:
                # Nobody watches: stop reading (the runner drops the subscription).
                feed.stop()
                self._feeds.pop(session_id, None)

    def drop_clients(self, session_id: int) -> int:
        """End every client of a session (they reconnect); for tests of resumption."""
        with self._lock:
            feed = self._feeds.get(session_id)
            clients = list(feed.clients) if feed else []
        for c in clients:
            self.loop.call_soon_threadsafe(c.end)
        return len(clients)

    def _feed_ended(self, feed: _SessionFeed) -> None:
        with self._lock:
            if self._feeds.get(feed.session_id) is feed and not feed.clients:
                self._feeds.pop(feed.session_id, None)

    def stats(self) -> dict[int, dict[str, Any]]:
        with self._lock:
            return {
                sid: {
                    "clients": len(f.clients),
                    "frames": f.seq,
                    "dropped": sum(c.dropped for c in f.clients),
                }
                for sid, f in self._feeds.items()
            }

    def close(self, timeout_s: float = 2.0) -> None:
        """Server shutdown: end every client (their senders return, the sockets close), stop
        every feed and wait for its thread (it unsubscribes from the runner on the way out).
        Idempotent; the hub refuses new connections afterwards."""
        with self._lock:
            self._closed = True
            feeds = list(self._feeds.values())
            self._feeds.clear()
        for f in feeds:
            f.stop()
            with self._lock:
                clients = list(f.clients)
            for c in clients:
                with contextlib.suppress(RuntimeError):  # the event loop is already closed
                    self.loop.call_soon_threadsafe(c.end)
        deadline = time.monotonic() + timeout_s
        for f in feeds:
            f.join(max(0.0, deadline - time.monotonic()))

    def threads_alive(self) -> list[str]:
        """Names of the feed threads still running (shutdown tests)."""
        return [t.name for t in self._threads if t.is_alive()]


async def pump(
    client: StreamClient,
    send_bytes: Callable[[bytes], Any],
    send_text: Callable[[str], Any],
) -> None:
    """Send a client's queue to its socket until the stream ends (raises on disconnect)."""
    while True:
        batch = await client.next_batch()
        if batch is None:
            return
        for message in batch:
            if isinstance(message, bytes):
                await send_bytes(message)
            else:
                await send_text(message)
            client.sent += 1


def channel_index(channels: Sequence[str]) -> dict[str, int]:
    return {c: i for i, c in enumerate(channels)}
