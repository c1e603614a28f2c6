"""A session's loop process: the 1 kHz therapy loop, and nothing else, in a process of its own.

Why a process of its own: a Python thread beside the loop (a telemetry writer compressing a
segment, a sender pickling a batch) holds the GIL when the loop's deadline comes; under
SCHED_FIFO the loop then waits for a thread of lower priority (priority inversion), and on a
busy host that wait was the "stall of the session's own" that stopped sessions. Here the loop
thread is the process's only Python thread. It owns the device, drains its command pipe at the
start of every tick, and hands everything it produces to the session's recorder process
(`backend.services.runner`) through channels that never make it wait
(`backend.services.telemetry_ring`): each tick's row into a shared-memory ring; events,
replies, status and its clocks as frames on a non-blocking pipe.

It watches both of its peers: the server (its command pipe reads EOF once the server is gone)
and the recorder (its frame pipe breaks). Losing either is a safe stop: the device e-stops, the
loop records the stop for :data:`PARENT_LOST_STOP_S` more (when the recorder is there to record
it), then leaves. SIGTERM / SIGINT, or the recorder's stop request, are the same safe stop.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from multiprocessing.connection import Connection
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from backend.services.device_factory import CONTROL_DT_S, make_session_device
from backend.services.telemetry_ring import PUBLISH_EVERY_TICKS, FrameWriter, TelemetryRing
from therapy.engine import compile_session
from therapy.plan import SessionPlan
from therapy.realtime import QuietGC, enter_realtime, leave_realtime, realtime_policy
from therapy.treadmill_gait import add_gait_cache_entries

STATUS_PERIOD_TICKS = 100  # live status at 10 Hz
#: SCHED_FIFO priority of a session's build (below the loops' 40 and the recorders' 30).
PREPARE_PRIORITY = 20
PARENT_CHECK_TICKS = 50
WORKER_NICE = -5
#: Status frames are left out while this much is waiting for the recorder (it is behind):
#: events and replies never are.
STATUS_BACKLOG_BYTES = 256 * 1024


class LoopLike(Protocol):
    """What the loop process drives: one control tick per :meth:`step` (the process paces it).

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


def resolve_factory(path: str) -> LoopFactory:
    module, _, name = path.partition(":")
    factory: LoopFactory = getattr(importlib.import_module(module), name)
    return factory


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


def live_status(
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


class RowEncoder:
    """A tick's record as the ring's float row: the columns in order, then the tick's wall
    clock (``time.time()``, for the live stream). A string column holds a code; each new
    string goes to the recorder as a ``("string", column, code, text)`` frame before the row
    that uses it is published."""

    def __init__(
        self, columns: tuple[str, ...], string_columns: tuple[str, ...], frames: FrameWriter
    ) -> None:
        self.columns = columns
        self.width = len(columns) + 1
        self.index = {c: i for i, c in enumerate(columns)}
        # text → code, per string column
        self.strings: dict[str, dict[str, int]] = {c: {} for c in string_columns if c in self.index}
        self.frames = frames

    def write(self, slot: NDArray[np.float64], record: Any, wall_s: float) -> None:
        if isinstance(record, np.ndarray):
            slot[:-1] = record
        else:
            slot[:-1] = np.nan
            index = self.index
            for name, value in record.items():
                i = index.get(name)
                if i is None:
                    continue
                codes = self.strings.get(name)
                if codes is not None:
                    text = str(value)
                    code = codes.get(text)
                    if code is None:
                        code = codes[text] = len(codes)
                        self.frames.send(("string", name, code, text))
                    slot[i] = code
                else:
                    slot[i] = value
        slot[-1] = wall_s


def warm_up(loop_factory_path: str, pending: Callable[[], bool] = lambda: False) -> None:
    """What a session's first moments would otherwise spend: the loop's imports and, for the
    product's loop, the compiled tick loaded from numba's cache (a one-second legs-free run),
    unless a session is already ``pending`` (its build loads the compiled tick anyway). A
    warm-up that fails leaves it to the session, as without a spare."""
    try:
        resolve_factory(loop_factory_path)
        if loop_factory_path.endswith(":therapy_loop_factory") and not pending():
            import io

            from sim import compiled_tick

            if compiled_tick.enabled():
                with contextlib.redirect_stdout(io.StringIO()):
                    compiled_tick.precompile()
    except Exception:  # noqa: BLE001 - a spare must never fail for its warm-up
        pass


def loop_main(
    spec: Mapping[str, Any] | None,
    backend: str,
    commands: Connection,
    frames_conn: Connection,
    ring_name: str,
    posted: Any,
    server_pid: int,
    loop_factory_path: str,
    prepared: Sequence[tuple[Any, Any]] = (),
) -> None:
    """Entry point of the loop process (spawned; everything it gets is picklable).
    ``posted``: the ring's semaphore (`multiprocessing.Semaphore`), posted at each publish.
    ``spec`` None: a spare; it warms up, then takes its session record as its first command
    (EOF instead: nobody wants it, it leaves). ``prepared``: the gaits the server made when it
    checked the plan (`therapy.treadmill_gait.gait_cache_entries`), so as not to make them
    again while the therapist waits."""
    frames = FrameWriter(os.dup(frames_conn.fileno()))
    frames_conn.close()
    if spec is None:
        # a spare is the next session's start-up done ahead: at the loop's weight on a busy PC
        with contextlib.suppress(OSError, AttributeError):
            os.setpriority(os.PRIO_PROCESS, 0, WORKER_NICE)
        warm_up(loop_factory_path, pending=commands.poll)
        try:
            _, spec, prepared = commands.recv()
        except (EOFError, OSError):
            frames.close(timeout_s=0.0)
            return
    assert spec is not None
    clocks = {"assigned_unix_s": time.time()}  # the session's start-up, for its ready info
    with contextlib.suppress(Exception):  # a nicety: without it the build makes them itself
        add_gait_cache_entries(prepared)

    def event(kind: str, t_s: float | None, data: Mapping[str, Any]) -> None:
        # the recorder appends it to events.jsonl (fsync) and forwards it, in order
        frames.send(("event", kind, t_s, dict(data), time.time()))

    signals: list[int] = []

    def on_signal(signum: int, frame: Any) -> None:
        signals.append(signum)

    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, on_signal)
    ring = None
    try:
        if realtime_policy() == "required":  # refused before any device is built or started
            enter_realtime()
            leave_realtime()
        # The session's build (device, plan check, trajectory, compiled tick) is what the
        # therapist waits for after Start: under SCHED_FIFO just below the running loops and
        # the recorders, so that a busy PC's ordinary work does not make it 5 × longer (5–6 s
        # instead of ~1 s); the loops of other sessions still preempt it.
        enter_realtime(PREPARE_PRIORITY)
        try:
            loop, device = resolve_factory(loop_factory_path)(spec, backend)
        finally:
            leave_realtime()
        clocks["built_unix_s"] = time.time()
        ring = TelemetryRing.attach(ring_name)
    except Exception as exc:  # bad spec / device / EXO_REALTIME: report, never hang the server
        message = f"{type(exc).__name__}: {exc}"
        event("fault", None, {"code": "start_failed", "message": message})
        frames.send(("loop_done", {"start_failed": message}))
        frames.close()
        if ring is not None:
            ring.close()
        return
    # Best effort: favour the control loop over request handling on a busy host (CFS weight,
    # not a real-time class, so the server is never starved and an e-stop request gets in).
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, 0, WORKER_NICE)
    try:
        with device:  # __enter__ starts it; __exit__ makes it safe and closes it, whatever
            result = _run_loop(
                loop, device, commands, frames, ring, posted, server_pid, event, signals, clocks
            )
        frames.send(("loop_done", result))
    finally:
        frames.close()
        ring.close()


def _run_loop(
    loop: LoopLike,
    device: Any,
    commands: Connection,
    frames: FrameWriter,
    ring: TelemetryRing,
    posted: Any,
    server_pid: int,
    event: Callable[[str, float | None, Mapping[str, Any]], None],
    signals: list[int],
    clocks: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    dt_s = CONTROL_DT_S
    columns = tuple(loop.columns)
    index = {c: i for i, c in enumerate(columns)}
    strings = tuple(c for c in getattr(loop, "string_columns", ()) if c in index)
    channels = tuple(c for c in columns if c not in strings)
    encoder = RowEncoder(columns, strings, frames)
    capacity = ring.configure(encoder.width)
    post = posted.release
    lateness = np.zeros(STATUS_PERIOD_TICKS * 10)  # the last second, for the live status
    # the whole session's lateness for the summary: 10 µs bins up to 100 ms, then overflow
    late_hist = np.zeros(LATENESS_HIST_BINS + 1, np.int64)
    late_max_s = 0.0
    forced_outcome: str | None = None
    parent_lost_at: int | None = None
    signal_at: int | None = None
    recording = True  # rows still have a place in the ring
    written = 0  # rows in the ring
    recorder_failed = False  # the recorder's stop request: it cannot record (< 0)
    faults: list[str] = []  # codes of the faults the loop reported, for the live status
    estop_at_s: float | None = None
    status_name = "running"
    safety_stop_sent = False  # the device's safe stop reported (once)
    np.percentile(lateness[:4], 99)  # first-call costs outside the schedule
    prepare = getattr(loop, "prepare", None)
    if prepare is not None:
        prepare()
    lat_idx = index.get("lateness_s")
    # Real time for this thread (EXO_REALTIME: auto → SCHED_FIFO if allowed, else nice), no
    # automatic GC while the loop runs. It is this process's only Python thread (a device's
    # own bus thread aside: then the GIL must come back within a fraction of a tick).
    rt = enter_realtime()
    sys.setswitchinterval(1e-4)
    quiet_gc = QuietGC()
    quiet_gc.__enter__()
    last_gc = 0
    t0 = time.monotonic()  # tick 0 is due now; the clock is re-anchored after it (below)
    pacer = Pacer(dt_s, t0)
    frames.send(
        (
            "ready",
            {
                "columns": columns,
                "channels": channels,
                "string_columns": strings,
                "dt_s": dt_s,
                "pid": os.getpid(),
                "ring_capacity": capacity,
                "threads": [t.name for t in threading.enumerate()],
                # when the loop got its session, had it built, was ready (Unix s)
                "start_up": {**(clocks or {}), "ready_unix_s": time.time()},
                "realtime": {"policy": rt.policy, "priority": rt.priority,
                             "memory_locked": rt.memory_locked, "detail": rt.detail},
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
                while parent_lost_at is None and commands.poll():
                    _, seq, kind, payload, sent_mono = commands.recv()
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
                    frames.send(("reply", seq, error))
            except (EOFError, OSError):
                parent_lost_at = k
            if parent_lost_at is None and (
                frames.broken or (k % PARENT_CHECK_TICKS == 0 and os.getppid() != server_pid)
            ):
                parent_lost_at = k
            if parent_lost_at == k:
                # The server (or the recorder) is gone: nobody supervises this session any
                # more. Safe stop now, keep recording it, then leave.
                loop.estop()
                forced_outcome = "interrupted"
                who = "recorder" if frames.broken else "server"
                event("parent_lost", k * dt_s, {"tick": k, "action": "estop", "lost": who})
            if not recorder_failed and ring.stop_request() < 0:
                # the recorder cannot keep telemetry (it recorded why): stop safely
                recorder_failed = True
                with contextlib.suppress(Exception):
                    loop.estop()
                forced_outcome = "stopped"
            if signal_at is None and (signals or ring.stop_request() > 0):
                # SIGTERM / SIGINT (Ctrl-C reaches the whole process group), or the recorder's
                # own signal passed on: safe stop, recorded.
                signal_at = k
                loop.estop()
                forced_outcome = "interrupted"
                signum = signals[0] if signals else ring.stop_request()
                event("signal", k * dt_s, {"tick": k, "signal": signum, "action": "estop"})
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
            if recording and not ring.room(k):
                # The recorder is a ring behind (it has stalled for seconds): what comes next
                # could not be kept, so the session stops here rather than lose it unseen.
                recording = False
                with contextlib.suppress(Exception):
                    loop.estop()
                forced_outcome = "stopped"
                event(
                    "fault",
                    k * dt_s,
                    {"code": "telemetry_failed", "tick": k,
                     "message": f"the recorder fell {capacity * dt_s:.0f} s behind: telemetry"
                                " from here on could not be kept"},
                )  # fmt: skip
            if recording:
                if isinstance(record, np.ndarray):
                    if lat_idx is not None:
                        record[lat_idx] = late_s  # telemetry: lateness against the schedule
                elif lat_idx is not None:
                    record = {**record, "lateness_s": late_s}
                encoder.write(ring.slot(k), record, time.time())
                written = k + 1
                if written % PUBLISH_EVERY_TICKS == 0:
                    ring.publish(written, post)
            lateness[k % lateness.size] = late_s
            late_hist[min(int(late_s * 1e5), LATENESS_HIST_BINS)] += 1
            if late_s > late_max_s:
                late_max_s = late_s
            for kind_ev, t_ev, data in loop.pop_events():
                if kind_ev == "fault" and data.get("code") == "missed_ticks":
                    # the stall's interval, for the host witness's verdict (the recorder's)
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
            if k % STATUS_PERIOD_TICKS == 0 and frames.pending_bytes < STATUS_BACKLOG_BYTES:
                mapping = (
                    dict(zip(columns, record.tolist(), strict=True))
                    if isinstance(record, np.ndarray)
                    else record
                )
                window = lateness[: min(k + 1, lateness.size)]
                live = live_status(loop, mapping, window, status_name)
                live["faults"] = faults[-10:]
                frames.send(("status", live))
            elif frames.pending_bytes:
                frames.flush()  # what the pipe could not take at an earlier tick
            k += 1
            if k == 1:
                # The first tick carries one-off costs (planning from the current pose, first
                # simulator step): start the 1 kHz clock after it, not before, so that it does
                # not count as lateness. Tick k ≥ 1 is due at the new t0 + k·dt.
                tick0 = t0 + late_s
                t0 = time.monotonic() + 0.003 - dt_s
                pacer.reanchor(t0)
                frames.send(
                    ("meta", {"t0_monotonic_s": t0,
                              "t0_unix_s": time.time() + (t0 - time.monotonic()),
                              "tick0_monotonic_s": tick0})
                )  # fmt: skip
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
        leave_realtime()  # the slow part (device safe and closed, report) is not real-time work
        with contextlib.suppress(Exception):
            ring.publish(written, post)
    if parent_lost_at is not None or signal_at is not None:
        with contextlib.suppress(Exception):
            device.estop()
    outcome = forced_outcome or str(loop.outcome)
    return {
        "outcome": outcome,
        "parent_lost": parent_lost_at is not None,
        "estop_at_s": estop_at_s,
        "rows": written,
        "summary": {
            "duration_s": k * dt_s,
            "ticks": k,
            "lateness_p99_ms": _hist_quantile_ms(late_hist, 0.99, late_max_s),
            "lateness_max_ms": late_max_s * 1e3,
        },
    }
