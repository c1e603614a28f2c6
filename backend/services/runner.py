"""Session runner: each session runs in two processes of its own, a loop and a recorder.

Why processes: the loop must keep its 1 kHz timing while the web server parses requests, so it
may share neither the server's event loop nor its GIL; and the work that follows each tick
(compressing telemetry, fsyncing events, pickling batches for the live page) must not share
the loop's GIL either (`backend.services.session_loop` says why). Per session, both spawned by
the server at once:

    loop process      (`session_loop.loop_main`) its only thread runs the loop; owns the device
    recorder process  (`recorder_main`, here) writes telemetry and events, feeds the live
                      stream, computes the report, talks to the server

    server → loop        ("cmd", seq, kind, payload, sent_monotonic_s) on a one-way pipe
                         kind: pause | resume | stop | estop | set_parameters | interrupt
    loop → recorder      each tick's row in a shared-memory ring; frames ("ready", info)
                         ("event", …) ("reply", seq, error) ("status", live) ("meta", clocks)
                         ("string", column, code, text) ("loop_done", result) on a pipe
                         (`backend.services.telemetry_ring`: neither ever makes the loop wait)
    recorder → server    ("ready", info) ("reply", seq, error | None) ("status", live)
                         ("batch", wall_s (k,), values (k, channels)) ("event", kind, t_s, data)
                         ("finished", status, report, summary)

The loop drains its command pipe at the start of every tick, so a command reaches it at the
next tick (≤ 1 ms); the e-stop is applied before the tick's control step and recorded as an
``estop_applied`` event with the tick and both clocks. Telemetry is written by the recorder
(``telemetry_store.TelemetryWriter``), so it survives the server. If the server dies, the loop
reads EOF on its command pipe, e-stops the device and records the stop for a few seconds; the
recorder flushes, writes the event to ``events.jsonl`` and both exit; the restarted server's
``recover()`` makes the files whole. If the loop process dies, the recorder keeps every row it
published and records the death; if the recorder dies, the loop e-stops and leaves.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from backend.services import FinishStatus, SessionHalted, SessionRecord, SessionSink
from backend.services import telemetry_store as store
from backend.services.device_factory import CONTROL_DT_S, check_backend
from backend.services.host_witness import HostWitness, WitnessView, describe
from backend.services.session_loop import (
    PARENT_LOST_STOP_S,
    SAFETY_STOPPED,
    WORKER_NICE,
    loop_main,
    session_plan,
    therapy_loop_factory,
)
from backend.services.telemetry_ring import FrameReader, TelemetryRing
from therapy.realtime import enter_realtime, leave_realtime
from therapy.report import has_enough_rows, session_report_for
from therapy.treadmill_gait import gait_cache_entries

log = logging.getLogger(__name__)

STREAM_DECIMATION = 10  # every 10th tick → 100 Hz to subscribers
BATCH_PERIOD_TICKS = 20  # one batch per 20 ms
EVENTS_NAME = "events.jsonl"
PID_NAME = "worker.pid"
DEFAULT_LOOP_FACTORY = "backend.services.session_loop:therapy_loop_factory"
READY_TIMEOUT_S = 30.0
REPLY_TIMEOUT_S = 5.0
#: The recorder runs just below the loop (SCHED_FIFO where allowed): it must keep up with the
#: ring and feed the live page on a busy host, and must never delay a tick.
RECORDER_PRIORITY_BELOW_LOOP = 10
#: How long the recorder sleeps waiting for frames between two looks at the ring.
RECORDER_POLL_S = 0.005
#: What meta.json keeps of the session record (the plan a recovered session's report names).
RECORD_KEYS: tuple[str, ...] = (
    "session_id",
    "device",
    "mode",
    "trajectory",
    "duration_s",
    "patient",
    "parameters",
)


# =============================================================================================
# Recorder process
# =============================================================================================
class _Sender:
    """Ships worker → server messages from a thread; the loop only appends to queues.

    Events are also appended (and fsync'ed) to ``events.jsonl`` here, before they are sent:
    the loop thread never waits for the disk, and the file keeps every event even when the
    pipe to the server is gone (``broken``: sending stops, the file appends go on)."""

    def __init__(
        self,
        conn: Connection,
        max_batches: int = 50,
        events_dir: Path | None = None,
        annotate: Callable[[str, dict[str, Any]], dict[str, Any]] | None = None,
    ) -> None:
        self.conn = conn
        self.events_dir = events_dir
        self.annotate = annotate  # adds to an event here, off the loop thread (host witness)
        self.reliable: collections.deque[tuple[Any, ...]] = collections.deque()
        self.batches: collections.deque[tuple[Any, ...]] = collections.deque(maxlen=max_batches)
        self.cond = threading.Condition()
        self.broken = False
        self.stopping = False
        self.thread = threading.Thread(target=self._run, name="runner-sender", daemon=True)
        self.thread.start()

    def send(self, msg: tuple[Any, ...], *, droppable: bool = False) -> None:
        with self.cond:
            (self.batches if droppable else self.reliable).append(msg)
            self.cond.notify()

    def _run(self) -> None:
        while True:
            with self.cond:
                while not self.reliable and not self.batches and not self.stopping:
                    self.cond.wait()
                if self.reliable:
                    msg = self.reliable.popleft()
                elif self.batches:
                    msg = self.batches.popleft()
                else:
                    return
            if msg[0] == "event" and self.annotate is not None:
                try:
                    msg = (*msg[:3], self.annotate(msg[1], msg[3]), *msg[4:])
                except Exception:  # a verdict is a nicety: never lose the event for it
                    log.exception("annotating a %s event failed", msg[1])
            if msg[0] == "event" and self.events_dir is not None:
                with contextlib.suppress(OSError):
                    _append_event(self.events_dir, msg[1], msg[2], msg[3], wall_s=msg[4])
                msg = msg[:4]
            if self.broken:
                continue
            try:
                self.conn.send(msg)
            except (OSError, EOFError, ValueError):
                self.broken = True

    def close(self, timeout_s: float = 5.0) -> None:
        with self.cond:
            self.stopping = True
            self.cond.notify()
        self.thread.join(timeout_s)


def _append_event(
    directory: Path,
    kind: str,
    t_s: float | None,
    data: Mapping[str, Any],
    *,
    wall_s: float | None = None,
) -> None:
    wall_s = time.time() if wall_s is None else wall_s
    line = json.dumps({"kind": kind, "t_s": t_s, "wall_s": wall_s, "data": data}, default=str)
    with open(directory / EVENTS_NAME, "a", encoding="utf-8") as fh:
        fh.write(line + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def read_events(directory: Path) -> list[dict[str, Any]]:
    """Events the worker wrote to ``events.jsonl`` (a torn last line is skipped)."""
    path = Path(directory) / EVENTS_NAME
    out: list[dict[str, Any]] = []
    if path.exists():
        for line in path.read_text(encoding="utf-8").splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                out.append(json.loads(line))
    return out


def compute_report(
    columns: Mapping[str, NDArray[Any]],
    spec: Mapping[str, Any],
    *,
    estop_at_s: float | None = None,
) -> Any:
    """The session's report (`therapy.report.session_report_for`, the one builder) of its
    telemetry as stored; None when there is too little telemetry. ``spec``: the session
    record (``session_id`` and the plan, `SessionPlan.from_record`)."""
    if not has_enough_rows(columns):
        return None
    if not spec.get("device"):  # telemetry kept without its record: the figures alone
        from therapy.metrics import session_report

        return session_report(columns, estop_at_s=estop_at_s)
    plan = session_plan(spec)
    sid = spec.get("session_id")
    return session_report_for(
        plan, columns, estop_at_s=estop_at_s, session_id=int(sid) if sid is not None else None
    )


def report_options(spec: Mapping[str, Any]) -> tuple[tuple[str, ...] | None, Any]:
    """(the device's sliding joints, the tracking-warning settings) of a session record; None
    for the joints when the device has no profile (the report then goes by the joint names)."""
    from therapy.devices import load_device
    from therapy.tracking_warning import config_from_parameters

    try:
        linear: tuple[str, ...] | None = load_device(str(spec.get("device"))).linear_joint_names()
    except (OSError, ValueError, KeyError):
        linear = None
    return linear, config_from_parameters(spec.get("parameters"))


def live_tracking_warnings(
    spec: Mapping[str, Any],
    numeric_columns: Sequence[str],
    event: Callable[[str, float | None, Mapping[str, Any]], None],
) -> tuple[Callable[[NDArray[np.float64]], None] | None, Callable[[], None]]:
    """(on_segment for the telemetry writer, finish) that send a ``tracking_warning`` event as
    soon as an episode is over — from the writer thread, with the rows as they are stored, so
    the events are those of the report computed afterwards (`compute_report`)."""
    from therapy.metrics import LINEAR_JOINT_SUFFIX
    from therapy.tracking_warning import EVENT_KIND, ColumnBlockDetector

    linear, config = report_options(spec)
    if config is None or not {"t_s", "mode", "fault"} <= set(numeric_columns):
        return None, lambda: None
    if linear is None:  # as the report does without a profile
        prefix = "q_rad."
        linear = tuple(
            c[len(prefix) :]
            for c in numeric_columns
            if c.startswith(prefix) and c.endswith(LINEAR_JOINT_SUFFIX)
        )
    detector = ColumnBlockDetector(numeric_columns, config, linear)
    lock = threading.Lock()

    def send(events: list[dict[str, Any]]) -> None:
        for ev in events:
            event(EVENT_KIND, ev["t_s"], ev)

    def on_segment(rows: NDArray[np.float64]) -> None:
        with lock:
            send(detector.feed_rows(rows))

    def finish() -> None:
        with lock:
            send(detector.finish())

    return on_segment, finish


def host_verdict(view: WitnessView) -> Callable[[str, dict[str, Any]], dict[str, Any]]:
    """Adds the host witness's verdict to a stalled-loop fault (one that carries the stall's
    ``stall_monotonic_s`` interval): ``host_pause_ms`` and a sentence in its message."""

    def annotate(kind: str, data: dict[str, Any]) -> dict[str, Any]:
        window = data.get("stall_monotonic_s")
        if kind != "fault" or not window:
            return data
        start_s, end_s = float(window[0]), float(window[1])
        pause_s = view.host_pause_s(start_s, end_s)
        text = describe(pause_s, end_s - start_s)
        if pause_s is None or text is None:  # (describe gives None exactly when pause_s is)
            return data
        message = str(data.get("message") or "")
        return {
            **data,
            "host_pause_ms": round(pause_s * 1e3, 1),
            "message": f"{message}; {text}" if message else text,
        }

    return annotate


class _Recorder:
    """The recorder's state: the frames and ring rows of one loop, into telemetry, events and
    the server's messages (all on this process's main thread, the sender's thread aside)."""

    def __init__(
        self,
        spec: Mapping[str, Any],
        directory: Path,
        sender: _Sender,
        ring: TelemetryRing,
        posted: Any,
    ) -> None:
        self.spec = spec
        self.directory = directory
        self.sender = sender
        self.ring = ring
        self.posted = posted
        self.writer: store.TelemetryWriter | None = None
        self.finish_warnings: Callable[[], None] = lambda: None
        self.result: dict[str, Any] | None = None
        self.start_up: dict[str, float] = {}  # the loop's start-up clocks (Unix s)
        self.strings: dict[str, dict[int, str]] = {}
        self.batch_wall: list[float] = []
        self.batch_rows: list[NDArray[np.float32]] = []
        self.failed = False  # telemetry could not be kept: the loop was asked to stop

    def event(self, kind: str, t_s: float | None, data: Mapping[str, Any]) -> None:
        # appended to events.jsonl (fsync) and sent by the sender thread, in order
        self.sender.send(("event", kind, t_s, dict(data), time.time()))

    # -- frames ----------------------------------------------------------------------------
    def handle(self, frames: list[Any]) -> None:
        for frame in frames:
            kind = frame[0]
            if kind == "event":
                self.sender.send(frame)
            elif kind == "status":
                self.sender.send(frame, droppable=True)
            elif kind == "reply":
                self.sender.send(frame)
            elif kind == "string":
                self.strings.setdefault(frame[1], {})[int(frame[2])] = str(frame[3])
            elif kind == "meta":
                if self.writer is not None:
                    self.writer.update_meta(**frame[1])
            elif kind == "ready":
                self._ready(dict(frame[1]))
            elif kind == "loop_done":
                self.result = dict(frame[1])

    def _ready(self, info: dict[str, Any]) -> None:
        self.start_up = dict(info.get("start_up") or {})
        columns = tuple(info["columns"])
        strings = tuple(info.get("string_columns", ()))
        self.columns = columns
        self.index = {c: i for i, c in enumerate(columns)}
        self.string_idx = [(self.index[c], c) for c in strings]
        self.numeric_idx = np.array(
            [i for i, c in enumerate(columns) if c not in strings], dtype=np.intp
        )
        self.channel_idx = np.array([self.index[c] for c in info["channels"]], dtype=np.intp)
        # tracking warnings from the telemetry as it is written (the writer's thread)
        on_segment, self.finish_warnings = live_tracking_warnings(
            self.spec, tuple(info["channels"]), self.event
        )
        self.writer = store.TelemetryWriter(
            self.directory,
            columns,
            string_columns=strings,
            dt_s=float(info["dt_s"]),
            metadata={
                **{k: self.spec.get(k) for k in ("session_id", "device", "mode", "trajectory")},
                # the session record, so that a recovered session's report has its plan
                "record": {k: self.spec.get(k) for k in RECORD_KEYS if k in self.spec},
            },
            on_segment=on_segment,
        )
        self.ring.view()
        self.sender.send(("ready", {**info, "recorder_pid": os.getpid()}))

    # -- rows ------------------------------------------------------------------------------
    def drain(self, reader: FrameReader) -> None:
        """Everything the loop has published: first the frames sent before it (the strings a
        row names, the clocks the writer stores), then the rows."""
        while self.posted.acquire(False):  # the barrier before the count (module doc)
            pass
        upto = self.ring.published()
        self.handle(reader.read())
        if self.writer is None or self.failed:
            return
        start = self.ring.read_count
        try:
            rows = self.ring.take(upto)
        except RuntimeError as exc:
            self._fail(str(exc))
            return
        writer = self.writer
        try:
            if not self.string_idx:
                for row in rows[:, self.numeric_idx]:
                    writer.append_row(row)
            else:
                for row in rows:
                    texts = [
                        self.strings.get(c, {}).get(int(row[i]), "") for i, c in self.string_idx
                    ]
                    writer.append_row(row[self.numeric_idx], texts)
        except store.TelemetryError as exc:
            self._fail(str(exc))
            return
        # the live stream: every STREAM_DECIMATION-th tick, in batches of BATCH_PERIOD_TICKS
        first = -start % STREAM_DECIMATION
        for row in rows[first::STREAM_DECIMATION]:
            self.batch_wall.append(float(row[-1]))
            self.batch_rows.append(row[self.channel_idx].astype(np.float32))
            if len(self.batch_wall) == BATCH_PERIOD_TICKS // STREAM_DECIMATION:
                batch = ("batch", np.array(self.batch_wall), np.stack(self.batch_rows))
                self.sender.send(batch, droppable=True)
                self.batch_wall, self.batch_rows = [], []

    def _fail(self, message: str) -> None:
        self.failed = True
        self.ring.request_stop(-1)  # the loop stops safely (session_loop)
        t_s = self.ring.read_count * CONTROL_DT_S
        self.event("fault", t_s, {"code": "telemetry_failed", "message": message})


def recorder_main(
    spec: Mapping[str, Any] | None,
    conn: Connection,
    frames_conn: Connection,
    ring_name: str,
    posted: Any,
    loop_pid: int,
    witness_path: str | None = None,
) -> None:
    """Entry point of the recorder process (spawned; everything it gets is picklable).
    ``spec`` None: a spare, whose session record (and host witness) come as its first
    message; EOF instead: nobody wants it, it leaves."""
    if spec is None:
        try:
            _, spec, witness_path = conn.recv()
        except (EOFError, OSError):
            return
    assert spec is not None
    directory = Path(spec["telemetry_dir"])
    directory.mkdir(parents=True, exist_ok=True)
    (directory / PID_NAME).write_text(str(os.getpid()))
    reader = FrameReader(os.dup(frames_conn.fileno()))
    frames_conn.close()
    ring = TelemetryRing.attach(ring_name)
    view = None
    if witness_path:
        try:
            view = WitnessView(witness_path)
        except (OSError, ValueError):
            log.warning(
                "host witness %s is not readable; faults carry no host verdict", witness_path
            )
    sender = _Sender(
        conn, events_dir=directory, annotate=None if view is None else host_verdict(view)
    )

    # SIGTERM (the server's shutdown, a service manager) is passed on to the loop as a stop
    # request: the loop makes the device safe; this process goes on recording until it ends.
    # SIGINT is ignored here: Ctrl-C reaches the whole process group, the loop has its own.
    def on_term(signum: int, frame: Any) -> None:
        ring.request_stop(signum)

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, 0, WORKER_NICE)
    rec = _Recorder(spec, directory, sender, ring, posted)
    rt_tried = False
    try:
        while rec.result is None and not reader.eof:
            reader.wait(RECORDER_POLL_S)
            rec.handle(reader.read())
            if rec.writer is not None and not rt_tried:
                rt_tried = True
                rt = enter_realtime(_recorder_priority())  # once the loop is ready, below it
                if rt.policy == "fifo":
                    # its threads too: replies, events and the live stream go out through the
                    # sender, telemetry through the writer; at normal priority a busy PC kept
                    # them waiting for seconds (a reply past its 5 s)
                    threads = [sender.thread, getattr(rec.writer, "_thread", None)]
                    _threads_fifo([t for t in threads if t is not None], rt.priority)
            rec.drain(reader)
        rec.drain(reader)  # the rows published before the loop's last word
    finally:
        leave_realtime()  # merging, the report: not real-time work
    _finish(rec, reader, loop_pid)
    sender.close()
    reader.close()
    ring.close(unlink=True)  # the server made it; the last one to read it frees it
    with contextlib.suppress(OSError):
        (directory / PID_NAME).unlink()


def _threads_fifo(threads: Sequence[threading.Thread], priority: int) -> None:
    """SCHED_FIFO at ``priority`` for these threads of this process (Linux thread ids)."""
    for thread in threads:
        tid = getattr(thread, "native_id", None)
        if tid is not None and thread.is_alive():
            with contextlib.suppress(AttributeError, OSError):
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))


def _recorder_priority() -> int:
    from therapy.realtime import DEFAULT_FIFO_PRIORITY

    return max(1, DEFAULT_FIFO_PRIORITY - RECORDER_PRIORITY_BELOW_LOOP)


def _finish(rec: _Recorder, reader: FrameReader, loop_pid: int) -> None:
    """The session's end: the loop's result (or its death), the telemetry file, the report."""
    result = rec.result
    if result is None:  # the loop process died without its last word (crash, kill)
        rec.event(
            "fault",
            rec.ring.read_count * CONTROL_DT_S,
            {"code": "worker_died", "process": "loop", "pid": loop_pid,
             "message": "the session's loop process ended without a word; the recording "
                        "is kept up to its last published tick"},
        )  # fmt: skip
        ticks = rec.ring.read_count
        result = {
            "outcome": "stopped",
            "parent_lost": False,
            "estop_at_s": None,
            "summary": {"duration_s": ticks * CONTROL_DT_S, "ticks": ticks},
        }
    if "start_failed" in result:
        failed = {"duration_s": 0.0, "ticks": 0, "telemetry_files": [],
                  "error": result["start_failed"]}  # fmt: skip
        rec.sender.send(("finished", "stopped", None, failed))
        return
    summary: dict[str, Any] = dict(result["summary"])
    if rec.start_up:  # when the loop got its session, had it built, was ready (Unix s)
        summary["start_up"] = rec.start_up
    outcome = "stopped" if rec.failed else str(result["outcome"])
    if rec.writer is None:
        rec.sender.send(("finished", outcome, None, {**summary, "telemetry_files": []}))
        return
    try:
        final = rec.writer.close()
        summary["telemetry_files"] = [final.name] if final is not None else []
    except store.TelemetryError as exc:
        rec.event("fault", None, {"code": "telemetry_failed", "message": str(exc)})
        summary["telemetry_files"] = []
    try:  # the writer thread has stopped: the episodes still open at the end
        rec.finish_warnings()
    except Exception:
        log.exception("tracking warnings at the end of the session")
    if not result.get("parent_lost"):
        report = None
        try:
            columns = store.read_columns(rec.directory)
            report = compute_report(columns, rec.spec, estop_at_s=result.get("estop_at_s"))
        except Exception as exc:
            rec.event("report_failed", None, {"message": f"{type(exc).__name__}: {exc}"})
        rec.sender.send(("finished", outcome, report, summary))


# =============================================================================================
# Server side
# =============================================================================================
class TelemetryBatch:
    """Decimated telemetry: ``wall_s`` (k,) = ``time.time()`` of each tick, ``values`` (k, C)."""

    __slots__ = ("values", "wall_s")

    def __init__(self, wall_s: NDArray[np.float64], values: NDArray[np.float32]) -> None:
        self.wall_s = wall_s
        self.values = values


class TelemetrySubscription:
    """Bounded, drop-oldest queue of :class:`TelemetryBatch` for one subscriber."""

    def __init__(
        self,
        channels: tuple[str, ...],
        max_queue: int,
        on_close: Callable[[TelemetrySubscription], None],
    ) -> None:
        self.channels = channels
        self._queue: collections.deque[TelemetryBatch] = collections.deque(maxlen=max_queue)
        self._cond = threading.Condition()
        self._ended = False
        self._on_close = on_close
        self.dropped = 0

    def _push(self, batch: TelemetryBatch) -> None:
        with self._cond:
            if len(self._queue) == self._queue.maxlen:
                self.dropped += 1
            self._queue.append(batch)
            self._cond.notify_all()

    def _end(self) -> None:
        with self._cond:
            self._ended = True
            self._cond.notify_all()

    def get(self, timeout_s: float | None = None) -> TelemetryBatch | None:
        """Next batch, or None on timeout / when the session has ended and all is read."""
        with self._cond:
            if not self._queue and not self._ended:
                self._cond.wait(timeout_s)
            return self._queue.popleft() if self._queue else None

    @property
    def closed(self) -> bool:
        with self._cond:
            return self._ended and not self._queue

    def close(self) -> None:
        self._end()
        self._on_close(self)


class _Session:
    def __init__(self, spec: SessionRecord, sink: SessionSink) -> None:
        self.spec = spec
        self.sink = sink
        self.id = int(spec["session_id"])
        self.process: Any = None  # the recorder
        self.loop_process: Any = None
        self.conn: Connection | None = None  # recorder ↔ server
        self.commands_out: Connection | None = None  # server → loop
        self.ring_name: str | None = None
        self.posted: Any = None  # the ring's semaphore: named, it lives while this holds it
        self.send_lock = threading.Lock()
        self.ready = threading.Event()
        self.done = threading.Event()
        self.info: dict[str, Any] = {}
        self.live: dict[str, Any] | None = None
        self.subscribers: list[TelemetrySubscription] = []
        self.sub_lock = threading.Lock()
        self.replies: dict[int, tuple[threading.Event, list[str | None]]] = {}
        self.seq = 0
        self.finished = False
        self.commands: collections.deque[dict[str, Any]] = collections.deque(maxlen=100)
        self.start_called_unix_s = time.time()


class _Processes:
    """One session's loop and recorder processes with their channels: spawned for a session,
    or ahead of one (a spare, warmed and waiting for its session record)."""

    def __init__(
        self,
        conn: Connection,
        commands_out: Connection,
        ring_name: str,
        posted: Any,
        process: Any,
        loop_process: Any,
    ) -> None:
        self.conn, self.commands_out, self.ring_name = conn, commands_out, ring_name
        self.posted = posted  # the ring's semaphore: named, it lives while this holds it
        self.process, self.loop_process = process, loop_process

    def alive(self) -> bool:
        return bool(self.process.is_alive() and self.loop_process.is_alive())

    def assign(self, spec: Mapping[str, Any], witness_path: str | None, prepared: Any) -> None:
        """A spare's session: its record to both processes (the loop's first command)."""
        self.commands_out.send(("assign", dict(spec), prepared))
        self.conn.send(("assign", dict(spec), witness_path))

    def discard(self) -> None:
        """A spare no session will use: EOF on both pipes, and both leave."""
        for end in (self.commands_out, self.conn):
            with contextlib.suppress(OSError):
                end.close()
        for process in (self.loop_process, self.process):
            process.join(5.0)
            if process.is_alive():
                process.kill()
        with contextlib.suppress(Exception):
            TelemetryRing.attach(self.ring_name).close(unlink=True)


class ProcessSessionRunner:
    """:class:`backend.services.SessionRunner` with a loop and a recorder process per session.

    With ``spare`` the runner keeps one pair of processes started ahead of the next session,
    their imports done and the compiled tick loaded (1–3 s of a busy PC's CPU), so that the
    first live data of a session comes that much sooner; a new spare is started once the
    session that took the last one is running."""

    def __init__(
        self,
        *,
        device_backend: str = "sim",
        loop_factory: str = DEFAULT_LOOP_FACTORY,
        spare: bool = False,
    ) -> None:
        self.device_backend = check_backend(device_backend)
        self.loop_factory = loop_factory
        self._ctx = mp.get_context("spawn")
        self._sessions: dict[int, _Session] = {}
        self._lock = threading.Lock()
        self._witness = HostWitness(self._ctx)  # started with the first session
        self._spare_wanted = spare
        self._spare: _Processes | None = None
        self._spare_lock = threading.Lock()
        self._closed = False
        if spare:
            self._refill_spare()

    # -- lifecycle -------------------------------------------------------------------------
    def _spawn(
        self, spec: Mapping[str, Any] | None, witness_path: str | None, prepared: Any = ()
    ) -> _Processes:
        """A loop and a recorder process for ``spec`` (None: a spare, told its spec later)."""
        ctx = self._ctx
        parent_conn, child_conn = ctx.Pipe(duplex=True)  # recorder ↔ server
        commands_in, commands_out = ctx.Pipe(duplex=False)  # server → loop
        frames_in, frames_out = ctx.Pipe(duplex=False)  # loop → recorder
        ring = TelemetryRing.create()
        posted = ctx.Semaphore(0)
        tag = "spare" if spec is None else str(spec["session_id"])
        record = None if spec is None else dict(spec)
        loop_process = ctx.Process(
            target=loop_main,
            args=(record, self.device_backend, commands_in, frames_out, ring.name, posted,
                  os.getpid(), self.loop_factory, prepared),
            name=f"exo-loop-{tag}",
            daemon=True,
        )  # fmt: skip
        loop_process.start()
        process = ctx.Process(
            target=recorder_main,
            args=(record, child_conn, frames_in, ring.name, posted, loop_process.pid,
                  witness_path),
            name=f"exo-recorder-{tag}",
            daemon=True,
        )  # fmt: skip
        process.start()
        # only the peers hold these ends now: a death reads as EOF (or a broken pipe) there
        for end in (child_conn, commands_in, frames_in, frames_out):
            end.close()
        ring.close_mapping()
        return _Processes(parent_conn, commands_out, ring.name, posted, process, loop_process)

    def _take_spare(self) -> _Processes | None:
        with self._spare_lock:
            spare, self._spare = self._spare, None
        if spare is not None and not spare.alive():
            spare.discard()
            return None
        return spare

    def _refill_spare(self) -> None:
        """Start a new spare (on a thread of its own: spawning takes a moment)."""

        def refill() -> None:
            with self._spare_lock:
                if self._spare is not None or self._closed:
                    return
                try:
                    self._spare = self._spawn(None, None)
                except Exception:
                    log.warning("a spare session process could not start", exc_info=True)

        threading.Thread(target=refill, name="runner-spare", daemon=True).start()

    def start(self, spec: SessionRecord, sink: SessionSink) -> None:
        for key in ("session_id", "device", "mode", "telemetry_dir"):
            if key not in spec:
                raise ValueError(f"session spec is missing {key!r}")
        if self.loop_factory == DEFAULT_LOOP_FACTORY:
            session_plan(spec)  # a bad plan is a ValueError here (422), not a failed worker
        sid = int(spec["session_id"])
        with self._lock:
            old = self._sessions.get(sid)
            if old is not None and not old.done.is_set():
                raise ValueError(f"session {sid} is already running")
            session = _Session(spec, sink)
            self._sessions[sid] = session
            try:
                witness_path = self._witness.start()
            except OSError:
                log.warning("the host witness could not start", exc_info=True)
                witness_path = None
        # the gaits this server made checking the plan: the loop need not make them again
        prepared = gait_cache_entries() if self.loop_factory == DEFAULT_LOOP_FACTORY else []
        procs = self._take_spare() if self._spare_wanted else None
        if procs is not None:
            try:
                procs.assign(spec, witness_path, prepared)
            except (OSError, ValueError):
                procs.discard()
                procs = None
        if procs is None:
            procs = self._spawn(spec, witness_path, prepared)
        session.conn, session.commands_out = procs.conn, procs.commands_out
        session.ring_name, session.posted = procs.ring_name, procs.posted
        session.process, session.loop_process = procs.process, procs.loop_process
        threading.Thread(
            target=self._reader, args=(session,), name=f"runner-reader-{sid}", daemon=True
        ).start()

    def _reader(self, s: _Session) -> None:
        assert s.conn is not None
        while True:
            try:
                msg = s.conn.recv()
            except (EOFError, OSError):
                break
            except Exception:  # a message that does not unpickle: skip it, keep reading
                log.exception("session %s: bad message from worker", s.id)
                continue
            kind = msg[0]
            try:
                if kind == "batch":
                    batch = TelemetryBatch(msg[1], msg[2])
                    with s.sub_lock:
                        subs = list(s.subscribers)
                    for sub in subs:
                        sub._push(batch)
                elif kind == "status":
                    s.live = msg[1]
                elif kind == "ready":
                    s.info = msg[1]
                    s.ready.set()
                    if self._spare_wanted:  # the next session's, now that this one runs
                        self._refill_spare()
                elif kind == "reply":
                    waiter = s.replies.pop(msg[1], None)
                    if waiter is not None:
                        waiter[1].append(msg[2])
                        waiter[0].set()
                elif kind == "event":
                    s.sink.on_event(s.id, msg[1], msg[2], msg[3])
                elif kind == "finished":
                    s.finished = True
                    summary = dict(msg[3])
                    if "start_up" in summary:  # the start-up, from the runner's start call
                        summary["start_up"] = {
                            k.removesuffix("_unix_s") + "_s": round(v - s.start_called_unix_s, 3)
                            for k, v in summary["start_up"].items()
                        }
                    s.sink.on_finished(s.id, msg[1], msg[2], summary)
            except Exception:  # the sink (DB) failed: log, never stop reading the worker
                log.exception("session %s: handling %s failed", s.id, kind)
        if s.process is not None:
            s.process.join(5.0)
        if s.loop_process is not None:  # (it leaves by itself once it has lost its recorder)
            s.loop_process.join(PARENT_LOST_STOP_S + 2.0)
        if s.commands_out is not None:
            s.commands_out.close()
        if not s.finished:
            # The recorder died without saying goodbye (crash, kill): keep what is on disk.
            if s.ring_name is not None:
                with contextlib.suppress(Exception):
                    TelemetryRing.attach(s.ring_name).close(unlink=True)
            directory = Path(s.spec["telemetry_dir"])
            try:
                result = store.recover(directory).as_dict()
            except Exception as exc:
                result = {"ticks": 0, "duration_s": 0.0, "telemetry_files": [], "error": str(exc)}
            code = s.process.exitcode if s.process is not None else None
            with contextlib.suppress(Exception):
                s.sink.on_event(s.id, "fault", None, {"code": "worker_died", "exitcode": code})
            with contextlib.suppress(Exception):
                s.sink.on_finished(s.id, "stopped", None, result)
        s.ready.set()
        s.live = None
        with s.sub_lock:
            subs = list(s.subscribers)
        for sub in subs:
            sub._end()
        for waiter in list(s.replies.values()):
            waiter[1].append("the session has ended")
            waiter[0].set()
        s.done.set()

    def _session(self, session_id: int) -> _Session:
        s = self._sessions.get(int(session_id))
        if s is None or s.done.is_set():
            raise KeyError(session_id)
        return s

    def _send(
        self, session_id: int, kind: str, payload: Any = None, *, wait: bool = False
    ) -> str | None:
        s = self._session(session_id)
        assert s.commands_out is not None
        with s.send_lock:
            s.seq += 1
            seq = s.seq
            waiter: tuple[threading.Event, list[str | None]] = (threading.Event(), [])
            if wait:
                s.replies[seq] = waiter
            stamped = time.monotonic()
            try:
                s.commands_out.send(("cmd", seq, kind, payload, stamped))
            except (OSError, ValueError) as exc:
                s.replies.pop(seq, None)
                raise KeyError(session_id) from exc
            # [stamped, written]: when the command was in the loop's pipe, at the latest
            s.commands.append({"kind": kind, "stamped_s": stamped, "written_s": time.monotonic()})
        if not wait:
            return None
        if not waiter[0].wait(REPLY_TIMEOUT_S):
            s.replies.pop(seq, None)
            raise ValueError("the session did not answer in time")
        return waiter[1][0] if waiter[1] else None

    # -- commands --------------------------------------------------------------------------
    def estop(self, session_id: int) -> None:
        self._send(session_id, "estop")

    def pause(self, session_id: int) -> None:
        self._send(session_id, "pause")

    def resume(self, session_id: int) -> None:
        error = self._send(session_id, "resume", wait=True)
        if error:
            raise SessionHalted(error.removeprefix(f"{SAFETY_STOPPED}: "))

    def stop(self, session_id: int) -> None:
        self._send(session_id, "stop")

    def set_parameters(self, session_id: int, parameters: Mapping[str, Any]) -> None:
        error = self._send(session_id, "set_parameters", dict(parameters), wait=True)
        if error and error.startswith(f"{SAFETY_STOPPED}: "):
            raise SessionHalted(error.removeprefix(f"{SAFETY_STOPPED}: "))
        if error:
            raise ValueError(error)

    # -- observation -----------------------------------------------------------------------
    def live_status(self, session_id: int) -> dict[str, Any] | None:
        s = self._sessions.get(int(session_id))
        if s is None or s.done.is_set():
            return None
        return dict(s.live) if s.live else None

    def subscribe(self, session_id: int, *, max_queue: int = 64) -> TelemetrySubscription:
        s = self._session(session_id)
        s.ready.wait(READY_TIMEOUT_S)
        if s.done.is_set() and not s.info:
            raise KeyError(session_id)

        def remove(sub: TelemetrySubscription) -> None:
            with s.sub_lock, contextlib.suppress(ValueError):
                s.subscribers.remove(sub)

        sub = TelemetrySubscription(tuple(s.info.get("channels", ())), max_queue, remove)
        with s.sub_lock:
            s.subscribers.append(sub)
        if s.done.is_set():
            sub._end()
        return sub

    def command_log(self, session_id: int) -> list[dict[str, Any]]:
        """The last commands sent to a session: ``kind``, ``stamped_s`` (the monotonic time in
        the message) and ``written_s`` (when it was in the worker's pipe)."""
        s = self._sessions[int(session_id)]
        return list(s.commands)

    def session_info(self, session_id: int) -> dict[str, Any]:
        """Worker's start-up info (columns, clocks at tick 0, pid) once ready."""
        s = self._sessions[int(session_id)]
        s.ready.wait(READY_TIMEOUT_S)
        return dict(s.info)

    def wait(self, session_id: int, timeout_s: float | None = None) -> bool:
        """Block until the session's worker has ended and its sink calls are done."""
        s = self._sessions.get(int(session_id))
        return True if s is None else s.done.wait(timeout_s)

    # -- crash recovery / shutdown ---------------------------------------------------------
    def recover(self, session_id: int, telemetry_dir: str) -> dict[str, Any]:
        directory = Path(telemetry_dir)
        _wait_for_orphan(directory)
        result = store.recover(directory).as_dict()
        result["events"] = read_events(directory)
        try:
            record = store.read_meta(directory).get("record") or {}
            report = (
                compute_report(store.read_columns(directory), record) if result["ticks"] else None
            )
        except Exception as exc:
            report = None
            result["report_error"] = f"{type(exc).__name__}: {exc}"
        result["report"] = report
        return result

    def host_status(self) -> dict[str, Any]:
        """The host witness's figures for GET /health (backend/services/host_witness.py)."""
        return self._witness.status()

    def shutdown(self, timeout_s: float = 10.0) -> None:
        with self._lock:
            sessions = [s for s in self._sessions.values() if not s.done.is_set()]
        for s in sessions:
            with contextlib.suppress(KeyError):
                self._send(s.id, "interrupt")
        deadline = time.monotonic() + timeout_s
        for s in sessions:
            if not s.done.wait(max(0.0, deadline - time.monotonic())) and s.process is not None:
                # SIGTERM: the loop e-stops; the recorder records it, then both leave
                for process in (s.loop_process, s.process):
                    if process is not None:
                        with contextlib.suppress(Exception):
                            process.terminate()
                if not s.done.wait(PARENT_LOST_STOP_S + 2.0):
                    for process in (s.loop_process, s.process):
                        if process is not None:
                            with contextlib.suppress(Exception):
                                process.kill()
                    s.done.wait(2.0)
        with self._spare_lock:
            self._closed = True
            spare, self._spare = self._spare, None
        if spare is not None:
            spare.discard()
        self._witness.close()


def _wait_for_orphan(directory: Path, timeout_s: float = 5.0) -> None:
    """A worker whose server died may still be flushing: give it a moment to exit."""
    pid_file = directory / PID_NAME
    deadline = time.monotonic() + timeout_s
    while pid_file.exists() and time.monotonic() < deadline:
        try:
            pid = int(pid_file.read_text() or "0")
            os.kill(pid, 0)
        except (ValueError, ProcessLookupError, PermissionError, OSError):
            break
        time.sleep(0.05)
    with contextlib.suppress(OSError):
        pid_file.unlink()


def make_runner(settings: Any) -> ProcessSessionRunner:
    """The runner ``create_app`` puts on ``app.state.runner`` (device from ``EXO_DEVICE``)."""
    return ProcessSessionRunner(
        device_backend=str(getattr(settings, "device", "sim")),
        spare=bool(getattr(settings, "session_spare", False)),
        # EXO_RUNNER_LOOP swaps the loop (module:function) for tests and benchmarks only.
        loop_factory=os.environ.get("EXO_RUNNER_LOOP") or DEFAULT_LOOP_FACTORY,
    )


__all__ = [
    "FinishStatus",
    "ProcessSessionRunner",
    "TelemetryBatch",
    "TelemetrySubscription",
    "make_runner",
    "read_events",
    "session_plan",
    "therapy_loop_factory",
    "recorder_main",
]
