"""Session runner: each session's therapy loop runs in its own worker process at 1 kHz.

Why a process: the loop must keep its timing while the web server parses requests, so it may
share neither the server's event loop nor its GIL. One ``multiprocessing`` (spawn) process per
session, one duplex pipe:

    server → worker   ("cmd", seq, kind, payload, sent_monotonic_s)
                      kind: pause | resume | stop | estop | set_parameters | interrupt
    worker → server   ("ready", info) ("reply", seq, error | None) ("status", live)
                      ("batch", wall_s (k,), values (k, channels)) ("event", kind, t_s, data)
                      ("finished", status, report, summary)

The worker drains its pipe at the start of every tick, so a command reaches the loop at the
next tick (≤ 1 ms); the e-stop is applied before the tick's control step and recorded as an
``estop_applied`` event with the tick and both clocks. Telemetry is written by the worker
(``telemetry_store.TelemetryWriter``), so it survives the server. If the server dies (pipe EOF
or parent pid changes) the worker e-stops the device, flushes its telemetry, writes the event
to ``events.jsonl`` and exits; the restarted server's ``recover()`` makes the files whole.

Sending never blocks the loop: a sender thread in the worker ships messages; telemetry
batches go through a bounded drop-oldest queue, events and replies are never dropped.
"""

from __future__ import annotations

import collections
import contextlib
import importlib
import json
import logging
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from backend.services import FinishStatus, SessionHalted, SessionRecord, SessionSink
from backend.services import telemetry_store as store
from backend.services.device_factory import CONTROL_DT_S, check_backend, make_session_device
from backend.services.host_witness import HostWitness, WitnessView, describe
from therapy.engine import compile_session
from therapy.plan import SessionPlan
from therapy.realtime import QuietGC, enter_realtime, leave_realtime, realtime_policy
from therapy.report import has_enough_rows, session_report_for

log = logging.getLogger(__name__)

STREAM_DECIMATION = 10  # every 10th tick → 100 Hz to subscribers
BATCH_PERIOD_TICKS = 20  # one batch per 20 ms
STATUS_PERIOD_TICKS = 100  # live status at 10 Hz
PARENT_CHECK_TICKS = 50
WORKER_NICE = -5
EVENTS_NAME = "events.jsonl"
PID_NAME = "worker.pid"
DEFAULT_LOOP_FACTORY = "backend.services.runner:therapy_loop_factory"
READY_TIMEOUT_S = 30.0
REPLY_TIMEOUT_S = 5.0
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


class LoopLike(Protocol):
    """What the worker drives: one control tick per :meth:`step` (the worker paces it).

    ``step`` returns the tick's telemetry record: a float row in ``columns`` order (fast path,
    when ``string_columns`` is empty) or a mapping column → value.
    """

    columns: tuple[str, ...]
    string_columns: tuple[str, ...]
    finished: bool
    outcome: str

    def step(self, lateness_s: float) -> NDArray[np.float64] | Mapping[str, Any]: ...
    def pause(self) -> None: ...
    def resume(self) -> None: ...
    def stop(self) -> None: ...
    def estop(self) -> None: ...
    def set_parameters(self, parameters: Mapping[str, Any]) -> None: ...
    def pop_events(self) -> list[tuple[str, float | None, dict[str, Any]]]: ...
    def label(self, column: str, value: Any) -> str: ...


LoopFactory = Callable[[Mapping[str, Any], str], tuple[LoopLike, Any]]


def session_plan(spec: Mapping[str, Any]) -> SessionPlan:
    """The plan of a session record (ValueError naming the field): `SessionPlan.from_record`."""
    return SessionPlan.from_record(spec)


def therapy_loop_factory(spec: Mapping[str, Any], backend: str) -> tuple[LoopLike, Any]:
    """The product's loop: the one session engine on the configured device (device_factory)."""
    plan = session_plan(spec)
    device = make_session_device(plan, backend)
    return compile_session(plan, device), device


def _resolve(path: str) -> LoopFactory:
    module, _, name = path.partition(":")
    factory: LoopFactory = getattr(importlib.import_module(module), name)
    return factory


# =============================================================================================
# Worker process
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


def _live(
    loop: LoopLike,
    record: Mapping[str, Any],
    lateness: NDArray[np.float64],
    status: str,
) -> dict[str, Any]:
    """The live figures the API shows for a running session (JSON-able)."""
    errors = {}
    for key, value in record.items():
        if key.startswith("q_ref_rad."):
            joint = key[len("q_ref_rad.") :]
            q = record.get(f"q_rad.{joint}")
            if q is not None and np.isfinite(value) and np.isfinite(q):
                errors[joint] = float(value) - float(q)
    worst = max((abs(e) for e in errors.values()), default=0.0)
    guidance = float(record.get("guidance_pct", 0.0))
    return {
        "status": status,
        "t_s": float(record.get("t_s", 0.0)),
        "tick": int(record.get("tick", 0)),
        "mode": loop.label("mode", record.get("mode", "")),
        "fault": loop.label("fault", record.get("fault", "")),
        "guidance_pct": guidance if np.isfinite(guidance) else None,
        "tracking_error_rad": errors,
        "tracking_error_max_deg": float(np.degrees(worst)),
        "lateness_p99_ms": float(np.percentile(lateness, 99) * 1e3) if lateness.size else 0.0,
        "lateness_max_ms": float(lateness.max() * 1e3) if lateness.size else 0.0,
        "wall_s": time.time(),
    }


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


def worker_main(
    spec: Mapping[str, Any],
    backend: str,
    conn: Connection,
    parent_pid: int,
    loop_factory_path: str,
    witness_path: str | None = None,
) -> None:
    """Entry point of the worker process (spawned; everything it gets is picklable)."""
    directory = Path(spec["telemetry_dir"])
    directory.mkdir(parents=True, exist_ok=True)
    (directory / PID_NAME).write_text(str(os.getpid()))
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

    def event(kind: str, t_s: float | None, data: Mapping[str, Any]) -> None:
        # appended to events.jsonl (fsync) and sent by the sender thread, in order
        sender.send(("event", kind, t_s, dict(data), time.time()))

    try:
        if realtime_policy() == "required":  # refused before any device is built or started
            enter_realtime()
            leave_realtime()
        loop, device = _resolve(loop_factory_path)(spec, backend)
    except Exception as exc:  # bad spec / device / EXO_REALTIME: report, never hang the server
        message = f"{type(exc).__name__}: {exc}"
        event("fault", None, {"code": "start_failed", "message": message})
        failed = {"duration_s": 0.0, "ticks": 0, "telemetry_files": [], "error": message}
        sender.send(("finished", "stopped", None, failed))
        sender.close()
        return
    # Best effort: favour the control loop over request handling on a busy host (CFS weight,
    # not a real-time class, so the server is never starved and an e-stop request gets in).
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, 0, WORKER_NICE)
    signals: list[int] = []

    def on_signal(signum: int, frame: Any) -> None:
        signals.append(signum)

    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, on_signal)
    with device:  # __enter__ starts it; __exit__ makes it safe and closes it, whatever happens
        result = _run_loop(spec, loop, device, conn, parent_pid, sender, event, directory, signals)
    # The device is safe and closed before the slow part: merge files, compute the report.
    summary: dict[str, Any] = dict(result["summary"])
    try:
        final = result["writer"].close()
        summary["telemetry_files"] = [final.name] if final is not None else []
    except store.TelemetryError as exc:
        event("fault", None, {"code": "telemetry_failed", "message": str(exc)})
        summary["telemetry_files"] = []
    try:  # the writer thread has stopped: the episodes still open at the end
        result["finish_warnings"]()
    except Exception:
        log.exception("tracking warnings at the end of the session")
    if not result["parent_lost"]:
        report = None
        try:
            columns = store.read_columns(directory)
            report = compute_report(columns, spec, estop_at_s=result["estop_at_s"])
        except Exception as exc:
            event("report_failed", None, {"message": f"{type(exc).__name__}: {exc}"})
        sender.send(("finished", result["outcome"], report, summary))
    sender.close()
    with contextlib.suppress(OSError):
        (directory / PID_NAME).unlink()


#: After the server is lost the loop keeps running its controlled stop for at most this long.
PARENT_LOST_STOP_S = 5.0
#: Commands a session that stopped for safety refuses (an e-stop or a stop still go through).
REFUSED_AFTER_SAFETY_STOP: frozenset[str] = frozenset({"pause", "resume", "set_parameters"})
#: The prefix of the worker's reply that refuses a command after a safety stop.
SAFETY_STOPPED = "safety_stopped"


#: How far the whole schedule may fall behind the wall clock before the watchdog counts the
#: drift itself as lateness (see :class:`Pacer`).
MAX_DRIFT_S = 0.25
#: A young-generation collection runs in a tick's slack only when at least this much is left
#: before the next deadline, and at most every GC_EVERY_TICKS ticks.
GC_SLACK_S = 0.0004
GC_EVERY_TICKS = 50
#: SCHED_FIFO priority of the worker's helper threads (sender, telemetry writer) below the
#: loop's, so that a helper holding the GIL is never left waiting behind the web server.
HELPER_PRIORITY_BELOW_LOOP = 10


LATENESS_HIST_BINS = 10_000  # of 10 µs: 0 … 100 ms


def _hist_quantile_ms(hist: NDArray[np.int64], q: float, max_s: float) -> float:
    """The ``q`` quantile (upper bin edge, ms) of a lateness histogram of 10 µs bins; in the
    overflow bin (≥ 100 ms) the session's maximum (an upper bound)."""
    n = int(hist.sum())
    if n == 0:
        return 0.0
    i = int(np.searchsorted(np.cumsum(hist), q * n, side="left"))
    return max_s * 1e3 if i >= LATENESS_HIST_BINS else min((i + 1) * 0.01, max_s * 1e3)


class Pacer:
    """The 1 kHz schedule (tick k due at ``t0 + k·dt`` on CLOCK_MONOTONIC) and two lateness
    figures per tick.

    ``schedule`` is how late tick k starts against its slot: it goes to telemetry
    (``lateness_s``; meta.json's formula holds) and to the summary. ``watchdog`` is what the
    safety supervisor judges (its ``missed_ticks`` limit, 20 ms): the time the device went
    without a fresh command beyond one period, i.e. the gap since the previous tick started
    minus ``dt``. After a stall the loop catches up on its slots back to back: those ticks are
    late on the schedule but not stalled, so a busy host's two 12 ms hiccups in a row do not
    add up to a fault, while one 25 ms stall still is one. Drift is bounded too: once the
    schedule is more than ``max_drift_s`` behind, the watchdog sees the schedule lateness (a
    loop that cannot keep 1 kHz at all is stopped)."""

    def __init__(self, dt_s: float, t0_s: float, *, max_drift_s: float = MAX_DRIFT_S) -> None:
        self.dt_s = dt_s
        self.t0_s = t0_s
        self.max_drift_s = max_drift_s
        self._prev_start_s: float | None = None

    def due_s(self, k: int) -> float:
        return self.t0_s + k * self.dt_s

    def reanchor(self, t0_s: float) -> None:
        """A new clock origin (after tick 0): the next tick is judged against it alone."""
        self.t0_s = t0_s
        self._prev_start_s = None

    def start_tick(self, k: int, now_s: float) -> tuple[float, float]:
        """Tick k starts at ``now_s``: (schedule lateness, watchdog lateness), seconds ≥ 0."""
        schedule = max(0.0, now_s - self.due_s(k))
        prev, self._prev_start_s = self._prev_start_s, now_s
        if prev is None or schedule > self.max_drift_s:
            return schedule, schedule
        return schedule, min(schedule, max(0.0, now_s - prev - self.dt_s))


def _helpers_realtime(threads: list[threading.Thread], priority: int) -> list[str]:
    """Put the worker's helper threads under SCHED_FIFO at ``priority`` (Linux thread ids)."""
    done = []
    for thread in threads:
        tid = getattr(thread, "native_id", None)
        if tid is None or not thread.is_alive():
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(max(1, priority)))
            done.append(thread.name)
        except (AttributeError, OSError):
            pass
    return done


def _run_loop(
    spec: Mapping[str, Any],
    loop: LoopLike,
    device: Any,
    conn: Connection,
    parent_pid: int,
    sender: _Sender,
    event: Callable[[str, float | None, Mapping[str, Any]], None],
    directory: Path,
    signals: list[int],
) -> dict[str, Any]:
    dt_s = CONTROL_DT_S
    columns = tuple(loop.columns)
    index = {c: i for i, c in enumerate(columns)}
    strings = [c for c in getattr(loop, "string_columns", ()) if c in index]
    channels = tuple(c for c in columns if c not in strings)
    channel_idx = np.array([index[c] for c in channels], dtype=np.intp)
    lateness = np.zeros(STATUS_PERIOD_TICKS * 10)  # the last second, for the live status
    # the whole session's lateness for the summary: 10 µs bins up to 100 ms, then overflow
    late_hist = np.zeros(LATENESS_HIST_BINS + 1, np.int64)
    late_max_s = 0.0
    batch_wall = np.zeros(BATCH_PERIOD_TICKS // STREAM_DECIMATION)
    batch_rows = np.zeros((batch_wall.size, len(channels)), np.float32)
    in_batch = 0
    forced_outcome: str | None = None
    parent_lost_at: int | None = None
    signal_at: int | None = None
    faults: list[str] = []  # codes of the faults the loop reported, for the live status
    estop_at_s: float | None = None
    status_name = "running"
    safety_stop_sent = False  # the device's safe stop reported (once)
    # (the device was started by ``with device:`` — ExoDevice.__enter__ starts it)
    # Tick k is due at t0 + k·dt on CLOCK_MONOTONIC (time.monotonic, the same clock in every
    # process, so the server's command timestamps compare with the ticks').
    # tracking warnings from the telemetry as it is written (the writer thread, not this one)
    on_segment, finish_warnings = live_tracking_warnings(spec, channels, event)
    writer = store.TelemetryWriter(
        directory,
        columns,
        string_columns=strings,
        dt_s=dt_s,
        metadata={
            **{k: spec.get(k) for k in ("session_id", "device", "mode", "trajectory")},
            # the session record, so that a recovered session's report has its plan
            "record": {k: spec.get(k) for k in RECORD_KEYS if k in spec},
        },
        on_segment=on_segment,
    )
    np.percentile(lateness[:4], 99)  # first-call costs outside the schedule
    prepare = getattr(loop, "prepare", None)
    if prepare is not None:
        prepare()
    lat_idx = index.get("lateness_s")
    # Real time for this thread (EXO_REALTIME: auto → SCHED_FIFO if allowed, else nice),
    # the helper threads just below it, no automatic GC while the loop runs.
    rt = enter_realtime()
    helpers = [sender.thread, getattr(writer, "_thread", None)]
    helpers_rt = (
        _helpers_realtime(
            [t for t in helpers if isinstance(t, threading.Thread)],
            rt.priority - HELPER_PRIORITY_BELOW_LOOP,
        )
        if rt.policy == "fifo"
        else []
    )
    # The loop thread must get the GIL back within a fraction of a tick when the writer or
    # sender thread holds it (default switch interval: 5 ms).
    sys.setswitchinterval(1e-4)
    quiet_gc = QuietGC()
    quiet_gc.__enter__()
    last_gc = 0
    t0 = time.monotonic()  # tick 0 is due now; the clock is re-anchored after it (below)
    pacer = Pacer(dt_s, t0)
    sender.send(
        (
            "ready",
            {
                "columns": columns,
                "channels": channels,
                "dt_s": dt_s,
                "pid": os.getpid(),
                "realtime": {"policy": rt.policy, "priority": rt.priority,
                             "memory_locked": rt.memory_locked, "detail": rt.detail,
                             "helpers": helpers_rt},
            },
        )
    )  # fmt: skip
    k = 0
    try:
        while not loop.finished:
            target = pacer.due_s(k)
            now = time.monotonic()
            if target > now:
                time.sleep(target - now)
                now = time.monotonic()
            late_s, watchdog_s = pacer.start_tick(k, now)
            # -- commands: everything that arrived since the last tick, before this tick's step
            try:
                while parent_lost_at is None and conn.poll():
                    _, seq, kind, payload, sent_mono = conn.recv()
                    error: str | None = None
                    try:
                        if kind in REFUSED_AFTER_SAFETY_STOP and getattr(
                            loop, "safety_stopped", False
                        ):
                            cause = faults[-1] if faults else "stop"
                            verb = "change parameters" if kind == "set_parameters" else kind
                            error = (
                                f"{SAFETY_STOPPED}: the session has stopped for safety"
                                f" ({cause}); it cannot {verb}"
                            )
                        elif kind == "estop":
                            loop.estop()
                            applied = time.monotonic()
                            if estop_at_s is None:
                                estop_at_s = k * dt_s
                            event(
                                "estop_applied",
                                k * dt_s,
                                {
                                    "tick": k,
                                    "command_sent_monotonic_s": sent_mono,
                                    "applied_monotonic_s": applied,
                                    "latency_s": applied - sent_mono,
                                },
                            )
                        elif kind == "pause":
                            loop.pause()
                            status_name = "paused"
                            # the tick it took effect: re-simulation re-applies it there
                            event("pause", k * dt_s, {"tick": k})
                        elif kind == "resume":
                            loop.resume()
                            status_name = "running"
                            event("resume", k * dt_s, {"tick": k})
                        elif kind == "stop":
                            loop.stop()
                            event("stop", k * dt_s, {"tick": k})
                        elif kind == "interrupt":
                            loop.stop()
                            forced_outcome = "interrupted"
                            event("stop", k * dt_s, {"tick": k, "reason": "interrupt"})
                        elif kind == "set_parameters":
                            loop.set_parameters(payload)
                            event("parameter_change", k * dt_s, {"parameters": payload})
                        else:
                            error = f"unknown command {kind!r}"
                    except ValueError as exc:
                        error = str(exc)
                    sender.send(("reply", seq, error))
            except (EOFError, OSError):
                parent_lost_at = k
            if parent_lost_at is None and (
                sender.broken or (k % PARENT_CHECK_TICKS == 0 and os.getppid() != parent_pid)
            ):
                parent_lost_at = k
            if parent_lost_at == k:
                # The server is gone: nobody supervises this session any more. Safe stop now,
                # keep recording it, then leave.
                loop.estop()
                forced_outcome = "interrupted"
                event("parent_lost", k * dt_s, {"tick": k, "action": "estop"})
            if signals and signal_at is None:
                # SIGTERM / SIGINT (Ctrl-C reaches the whole process group): safe stop, recorded.
                signal_at = k
                loop.estop()
                forced_outcome = "interrupted"
                event("signal", k * dt_s, {"tick": k, "signal": signals[0], "action": "estop"})
            # -- one control tick; a fault in the loop → device safe, recorded, session stopped
            try:
                record = loop.step(watchdog_s)  # the supervisor judges stalls (Pacer)
            except Exception as exc:
                with contextlib.suppress(Exception):
                    device.estop()
                forced_outcome = "stopped"
                event(
                    "fault",
                    k * dt_s,
                    {"code": "loop_error", "message": f"{type(exc).__name__}: {exc}", "tick": k},
                )
                break
            try:
                if isinstance(record, np.ndarray):
                    if lat_idx is not None:
                        record[lat_idx] = late_s  # telemetry: lateness against the schedule
                    writer.append_row(record)
                else:
                    if "lateness_s" in index:
                        record = {**record, "lateness_s": late_s}
                    writer.append(record)
            except store.TelemetryError as exc:
                with contextlib.suppress(Exception):
                    loop.estop()
                forced_outcome = "stopped"
                event("fault", k * dt_s, {"code": "telemetry_failed", "message": str(exc)})
            lateness[k % lateness.size] = late_s
            late_hist[min(int(late_s * 1e5), LATENESS_HIST_BINS)] += 1
            if late_s > late_max_s:
                late_max_s = late_s
            for kind_ev, t_ev, data in loop.pop_events():
                if kind_ev == "fault" and data.get("code") == "missed_ticks":
                    # the stall's interval, for the host witness's verdict (sender thread)
                    data = {**data, "stall_monotonic_s": [now - watchdog_s - dt_s, now]}
                event(kind_ev, t_ev, data)
                if kind_ev in ("fault", "device_fault"):
                    faults.append(str(data.get("code")))
            if not safety_stop_sent and getattr(loop, "safety_stopped", False):
                # the device made itself safe: the session is over from this tick on, whatever
                # the hold that follows; the records and the live page say so at once
                cause_of = getattr(loop, "stop_cause", None)
                stop: dict[str, Any] | None = (
                    cause_of() if callable(cause_of) else {"cause": "fault"}
                )
                safety_stop_sent = True
                kind_of = None if stop is None else stop.get("cause")
                # (an e-stop the API asked for, or the server's own interrupt, it records itself)
                commanded = estop_at_s is not None or forced_outcome is not None
                if kind_of == "fault" or (kind_of == "estop" and not commanded):
                    status_name = "estopped"
                    event("safety_stop", k * dt_s, {"tick": k, **(stop or {})})
                    estop_at_s = k * dt_s  # the report times the stop from here
                elif kind_of == "estop":
                    status_name = "estopped"
            if k % STREAM_DECIMATION == 0:
                batch_wall[in_batch] = time.time()
                if isinstance(record, np.ndarray):
                    batch_rows[in_batch] = record[channel_idx]
                else:
                    batch_rows[in_batch] = [float(record.get(c, np.nan)) for c in channels]
                in_batch += 1
                if in_batch == batch_wall.size:
                    sender.send(("batch", batch_wall.copy(), batch_rows.copy()), droppable=True)
                    in_batch = 0
            if k % STATUS_PERIOD_TICKS == 0:
                mapping = (
                    dict(zip(columns, record.tolist(), strict=True))
                    if isinstance(record, np.ndarray)
                    else record
                )
                window = lateness[: min(k + 1, lateness.size)]
                live = _live(loop, mapping, window, status_name)
                live["faults"] = faults[-10:]
                sender.send(("status", live), droppable=True)
            k += 1
            if k == 1:
                # The first tick carries one-off costs (planning from the current pose, first
                # simulator step): start the 1 kHz clock after it, not before, so that it does
                # not count as lateness. Tick k ≥ 1 is due at the new t0 + k·dt.
                tick0 = t0 + late_s
                t0 = time.monotonic() + 0.003 - dt_s
                pacer.reanchor(t0)
                writer.update_meta(
                    t0_monotonic_s=t0,
                    t0_unix_s=time.time() + (t0 - time.monotonic()),
                    tick0_monotonic_s=tick0,
                )
            abort_at = parent_lost_at if parent_lost_at is not None else signal_at
            if abort_at is not None and (k - abort_at) * dt_s >= PARENT_LOST_STOP_S:
                break
            # Garbage collection only in slack time: the young generation when the next
            # deadline is far enough away (automatic collection is off: QuietGC).
            if k - last_gc >= GC_EVERY_TICKS and pacer.due_s(k) - time.monotonic() > GC_SLACK_S:
                quiet_gc.collect_young()
                last_gc = k
    finally:
        quiet_gc.__exit__(None, None, None)
        leave_realtime()  # the slow part (flush, merge, report) is not real-time work
    if parent_lost_at is not None or signal_at is not None:
        with contextlib.suppress(Exception):
            device.estop()
    outcome = forced_outcome or str(loop.outcome)
    with contextlib.suppress(store.TelemetryError):
        writer.flush()
    return {
        "writer": writer,
        "finish_warnings": finish_warnings,
        "outcome": outcome,
        "parent_lost": parent_lost_at is not None,
        "estop_at_s": estop_at_s,
        "summary": {
            "duration_s": k * dt_s,
            "ticks": k,
            "lateness_p99_ms": _hist_quantile_ms(late_hist, 0.99, late_max_s),
            "lateness_max_ms": late_max_s * 1e3,
        },
    }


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
        self.process: Any = None
        self.conn: Connection | None = None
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


class ProcessSessionRunner:
    """:class:`backend.services.SessionRunner` with one worker process per session."""

    def __init__(
        self, *, device_backend: str = "sim", loop_factory: str = DEFAULT_LOOP_FACTORY
    ) -> None:
        self.device_backend = check_backend(device_backend)
        self.loop_factory = loop_factory
        self._ctx = mp.get_context("spawn")
        self._sessions: dict[int, _Session] = {}
        self._lock = threading.Lock()
        self._witness = HostWitness(self._ctx)  # started with the first session

    # -- lifecycle -------------------------------------------------------------------------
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
        parent_conn, child_conn = self._ctx.Pipe(duplex=True)
        session.conn = parent_conn
        process = self._ctx.Process(
            target=worker_main,
            args=(
                dict(spec),
                self.device_backend,
                child_conn,
                os.getpid(),
                self.loop_factory,
                witness_path,
            ),
            name=f"exo-session-{sid}",
            daemon=True,
        )
        process.start()
        child_conn.close()  # so that the worker's death reads as EOF here
        session.process = process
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
                elif kind == "reply":
                    waiter = s.replies.pop(msg[1], None)
                    if waiter is not None:
                        waiter[1].append(msg[2])
                        waiter[0].set()
                elif kind == "event":
                    s.sink.on_event(s.id, msg[1], msg[2], msg[3])
                elif kind == "finished":
                    s.finished = True
                    s.sink.on_finished(s.id, msg[1], msg[2], msg[3])
            except Exception:  # the sink (DB) failed: log, never stop reading the worker
                log.exception("session %s: handling %s failed", s.id, kind)
        if s.process is not None:
            s.process.join(5.0)
        if not s.finished:
            # Worker died without saying goodbye (crash, kill): keep what is on disk.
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
        assert s.conn is not None
        with s.send_lock:
            s.seq += 1
            seq = s.seq
            waiter: tuple[threading.Event, list[str | None]] = (threading.Event(), [])
            if wait:
                s.replies[seq] = waiter
            stamped = time.monotonic()
            try:
                s.conn.send(("cmd", seq, kind, payload, stamped))
            except (OSError, ValueError) as exc:
                s.replies.pop(seq, None)
                raise KeyError(session_id) from exc
            # [stamped, written]: when the command was in the worker's pipe, at the latest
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
                s.process.terminate()  # SIGTERM: the worker e-stops and flushes
                if not s.done.wait(PARENT_LOST_STOP_S + 2.0):
                    s.process.kill()
                    s.done.wait(2.0)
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
    "worker_main",
]
