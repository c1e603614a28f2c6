"""A witness of host pauses: tells a stalled session apart from a paused computer.

The session worker's watchdog stops a session whose loop went more than 20 ms without a tick
(``missed_ticks``). On a virtual machine the hypervisor can freeze every vCPU at once for tens
of milliseconds; the loop then misses its ticks through no fault of its own, and so does every
other program. This module runs one tiny process per server, at a real-time priority just above
the control loops', that does nothing but sleep 2 ms at a time and record, in a shared file,
each wake-up that came more than :data:`GAP_THRESHOLD_S` late. When a worker's watchdog fires it
asks the witness whether the whole host paused over the same interval; the fault event then
says so (``host_pause_ms``), for the therapist's banner and for the clinic's IT.

The witness only runs where SCHED_FIFO is allowed: a normal-priority witness is delayed by any
busy program and would blame the host for load. Without it the event carries no verdict.
"""

from __future__ import annotations

import contextlib
import logging
import mmap
import multiprocessing as mp
import os
import struct
import tempfile
import time
import weakref
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

#: The safety supervisor's watchdog limit (`therapy.safety.SafetyConfig.max_lateness_s`'s
#: default; a test holds them equal). Not imported from there: the witness process imports
#: nothing but this module and the standard library.
WATCHDOG_LIMIT_S = 0.02
#: A wake-up this much later than asked is recorded as a gap (beyond the 2 ms it asks to sleep).
GAP_THRESHOLD_S = 0.003
SLEEP_S = 0.002  # a 20 ms watchdog needs no finer grain; ~1 % of a core
SLOTS = 256
#: Above the control loops (therapy.realtime.DEFAULT_FIFO_PRIORITY = 40): the witness must not
#: be the one starved by a session; it runs ~20 µs every 2 ms.
WITNESS_PRIORITY = 41
#: The witness leaves when its server is gone (checked this often, in wake-ups).
PARENT_CHECK_WAKES = 200
# Layout (native doubles): heartbeat_s, gaps written (count), stop flag, then SLOTS × (start, end)
_HEAD = 3
_SIZE = 8 * (_HEAD + 2 * SLOTS)


def _map(path: str, *, write: bool) -> mmap.mmap:
    with open(path, "r+b" if write else "rb") as fh:
        return mmap.mmap(
            fh.fileno(), _SIZE, access=mmap.ACCESS_WRITE if write else mmap.ACCESS_READ
        )


def _witness_main(path: str, parent_pid: int, priority: int) -> None:
    buf = _map(path, write=True)
    try:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (AttributeError, OSError):
            return  # not a fair witness at normal priority (see module doc)
        count = 0
        wakes = 0
        prev = time.monotonic()
        struct.pack_into("d", buf, 0, prev)
        while struct.unpack_from("d", buf, 16)[0] == 0.0:
            time.sleep(SLEEP_S)
            now = time.monotonic()
            if now - prev > SLEEP_S + GAP_THRESHOLD_S:
                slot = _HEAD + 2 * (count % SLOTS)
                struct.pack_into("dd", buf, 8 * slot, prev, now)
                count += 1
                struct.pack_into("d", buf, 8, float(count))  # after the slot: readers see it whole
            struct.pack_into("d", buf, 0, now)  # heartbeat: everything up to here is recorded
            prev = now
            wakes += 1
            if wakes % PARENT_CHECK_WAKES == 0 and os.getppid() != parent_pid:
                with contextlib.suppress(OSError):  # the server died without closing us
                    os.unlink(path)
                return
    finally:
        buf.close()


def _read_gaps(buf: Any, start_s: float, end_s: float) -> list[float]:
    """The recorded gaps (of the last SLOTS) inside [start_s, end_s], each clipped to it."""
    count = int(struct.unpack_from("d", buf, 8)[0])
    out = []
    for i in range(max(0, count - SLOTS), count):
        gap_start, gap_end = struct.unpack_from("dd", buf, 8 * (_HEAD + 2 * (i % SLOTS)))
        overlap = min(gap_end, end_s) - max(gap_start, start_s)
        if overlap > 0:
            out.append(overlap)
    return out


class WitnessView:
    """Read side, in a session worker (maps the witness's file read-only)."""

    def __init__(self, path: str) -> None:
        self._buf = _map(path, write=False)

    def heartbeat_s(self) -> float:
        return float(struct.unpack_from("d", self._buf, 0)[0])

    def host_pause_s(self, start_s: float, end_s: float, *, wait_s: float = 0.05) -> float | None:
        """How long (s) the witness itself was kept from running inside [start_s, end_s]
        (CLOCK_MONOTONIC); None when it has not caught up to ``end_s`` within ``wait_s`` (it is
        not running: no verdict)."""
        deadline = time.monotonic() + wait_s
        while self.heartbeat_s() < end_s:
            if time.monotonic() > deadline:
                return None
            time.sleep(0.001)
        return max(self.gaps_s(start_s, end_s), default=0.0)

    def gaps_s(self, start_s: float, end_s: float) -> list[float]:
        """The witness's recorded gaps inside [start_s, end_s], each clipped to it (s)."""
        return _read_gaps(self._buf, start_s, end_s)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._buf.close()


class HostWitness:
    """Server side: owns the shared file (in /dev/shm where there is one) and the process."""

    def __init__(self, ctx: Any = None, *, priority: int = WITNESS_PRIORITY) -> None:
        self._ctx = ctx or mp.get_context("spawn")
        self._priority = priority
        self._path: str | None = None
        self._buf: mmap.mmap | None = None
        self._process: Any = None
        self._remove_file: Any = None
        self._started_s: float | None = None

    @property
    def path(self) -> str | None:
        return self._path

    def start(self) -> str | None:
        """Start the witness (idempotent); the path of its shared file, or None where it
        cannot run (no SCHED_FIFO)."""
        if self._process is not None and self._process.is_alive():
            return self._path
        if not _fifo_allowed():
            return None
        if self._path is None:
            shm_dir = "/dev/shm" if Path("/dev/shm").is_dir() else None
            fd, self._path = tempfile.mkstemp(prefix="exo-host-witness-", dir=shm_dir)
            with os.fdopen(fd, "wb") as fh:
                fh.write(bytes(_SIZE))
            # removed at interpreter exit too, when nobody called close() (tests, Ctrl-C)
            self._remove_file = weakref.finalize(self, _unlink, self._path)
            self._buf = _map(self._path, write=True)
        self._process = self._ctx.Process(
            target=_witness_main,
            args=(self._path, os.getpid(), self._priority),
            name="exo-host-witness",
            daemon=True,
        )
        self._process.start()
        self._started_s = time.monotonic()
        return self._path

    def status(self, window_s: float = 3600.0) -> dict[str, Any]:
        """For GET /health: whether the witness runs, and the machine's pauses past the
        watchdog's limit it saw in the last ``window_s`` (of its last SLOTS recorded gaps),
        the latest with their end times: the same record a stalled session's verdict reads
        (`WitnessView.host_pause_s`), so a pause counted here is named there."""
        running = self._process is not None and self._process.is_alive()
        if not running or self._buf is None or self._started_s is None:
            return {"witness": False, "window_s": 0.0, "pauses_over_watchdog": 0,
                    "longest_pause_ms": None, "recent_pauses": []}  # fmt: skip
        now = time.monotonic()
        since = max(self._started_s, now - window_s)
        return {"witness": True, "window_s": round(now - since, 1),
                **pauses_over_watchdog(self._buf, since, now)}  # fmt: skip

    def close(self) -> None:
        if self._buf is not None:
            struct.pack_into("d", self._buf, 16, 1.0)  # stop flag
        if self._process is not None:
            self._process.join(2.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(2.0)
            self._process = None
        if self._buf is not None:
            self._buf.close()
            self._buf = None
        if self._path is not None:
            self._remove_file()
            self._path = None


def _unlink(path: str) -> None:
    with contextlib.suppress(OSError):
        os.unlink(path)


def _fifo_allowed() -> bool:
    """Whether this process may use SCHED_FIFO (tried on a throw-away thread-free probe)."""
    from therapy.realtime import realtime_policy

    if realtime_policy() == "off" or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        old = os.sched_getscheduler(0)
        param = os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, old, param)
        return True
    except OSError:
        return False


#: The latest pauses GET /health lists with their times.
RECENT_PAUSES = 20


def pauses_over_watchdog(buf: Any, since_s: float, now_s: float) -> dict[str, Any]:
    """The recorded pauses past the watchdog's limit in [since_s, now_s]: their count, the
    longest, and the latest :data:`RECENT_PAUSES` with the wall-clock time each ended."""
    count = int(struct.unpack_from("d", buf, 8)[0])
    long: list[tuple[float, float]] = []  # (end monotonic s, pause s)
    for i in range(max(0, count - SLOTS), count):
        gap_start, gap_end = struct.unpack_from("dd", buf, 8 * (_HEAD + 2 * (i % SLOTS)))
        pause = min(gap_end, now_s) - max(gap_start, since_s)
        if pause > WATCHDOG_LIMIT_S:
            long.append((gap_end, pause))
    to_unix = time.time() - time.monotonic()
    return {
        "pauses_over_watchdog": len(long),
        "longest_pause_ms": round(max(p for _, p in long) * 1e3, 1) if long else None,
        "recent_pauses": [
            {"ended_unix_s": round(end + to_unix, 3), "pause_ms": round(p * 1e3, 1)}
            for end, p in long[-RECENT_PAUSES:]
        ],
    }


def describe(pause_s: float | None, stall_s: float) -> str | None:
    """A sentence for the fault message: whether the host paused over the loop's stall. Any
    pause the witness recorded inside the stall is named, so the session's verdict and
    GET /health's count never contradict each other."""
    if pause_s is None:
        return None
    if pause_s >= 0.5 * stall_s:
        return (
            f"the computer itself stalled for {pause_s * 1e3:.0f} ms (the host witness was held up"
            " too): not this session's doing"
        )
    if pause_s > GAP_THRESHOLD_S:
        return (
            f"the computer itself paused for {pause_s * 1e3:.0f} ms of this"
            f" {stall_s * 1e3:.0f} ms stall (host witness); the rest was this session's"
        )
    return "the host was running meanwhile (host witness): the stall was this session's"


# ---------------------------------------------------------------------------------------------
# `exo host-check`: is this machine fit to run 1 kHz sessions?
# ---------------------------------------------------------------------------------------------
#: A machine is fit when no tick would trip the watchdog and the 99th percentile of tick
#: lateness stays within this (the records server's session target).
FIT_P99_S = 0.001


def verdict(
    lateness_s: Any, gaps_s: Any, host_pauses_s: list[float] | None, seconds: float
) -> dict[str, Any]:
    """The figures and the verdict of a host check: ``lateness_s`` of each tick against its
    1 kHz slot, ``gaps_s`` of each tick beyond one period since the previous one (what the
    watchdog judges), ``host_pauses_s`` the witness's own gaps (None: no witness)."""
    import numpy as np

    late_ms = np.asarray(lateness_s, dtype=np.float64) * 1e3
    gaps = np.asarray(gaps_s, dtype=np.float64)
    over = int(np.count_nonzero(gaps > WATCHDOG_LIMIT_S))
    p99 = float(np.percentile(late_ms, 99)) if late_ms.size else 0.0
    reasons = []
    if over:
        reasons.append(
            f"{over} stall(s) longer than the watchdog's {WATCHDOG_LIMIT_S * 1e3:.0f} ms"
            f" (longest {gaps.max() * 1e3:.1f} ms): a session would have been e-stopped"
        )
    if p99 > FIT_P99_S * 1e3:
        reasons.append(f"p99 tick lateness {p99:.2f} ms > {FIT_P99_S * 1e3:.0f} ms")
    long_pauses = None
    if host_pauses_s is not None:
        long_pauses = [round(p * 1e3, 1) for p in host_pauses_s if p > WATCHDOG_LIMIT_S]
        if long_pauses:
            reasons.append(
                f"the machine itself paused {len(long_pauses)} time(s) longer than"
                f" {WATCHDOG_LIMIT_S * 1e3:.0f} ms (host witness): a virtual machine's host"
                " or firmware (SMIs) — give the service a dedicated or real-time host"
            )
    return {
        "seconds": seconds,
        "ticks": int(late_ms.size),
        "lateness_p50_ms": float(np.percentile(late_ms, 50)) if late_ms.size else 0.0,
        "lateness_p99_ms": p99,
        "lateness_max_ms": float(late_ms.max()) if late_ms.size else 0.0,
        "stalls_over_watchdog": over,
        "host_pauses_over_watchdog_ms": long_pauses,
        "fit": not reasons,
        "reasons": reasons,
    }


def pace_idle(seconds: float, dt_s: float = 0.001) -> tuple[Any, Any, float, float]:
    """A do-nothing loop paced to tick k at ``t0 + k·dt_s`` on this thread, at whatever
    scheduling it has: (lateness of each tick against its slot, each tick's gap beyond one
    period since the previous tick — what the watchdog judges —, t0, end), seconds."""
    import numpy as np

    n = max(1, int(round(seconds / dt_s)))
    late = np.zeros(n)
    gaps = np.zeros(n)
    t0 = time.monotonic() + 0.01
    prev = t0 - dt_s
    for k in range(n):
        due = t0 + k * dt_s
        now = time.monotonic()
        if due > now:
            time.sleep(due - now)
            now = time.monotonic()
        late[k] = max(0.0, now - due)
        gaps[k] = max(0.0, now - prev - dt_s)
        prev = now
    return late, gaps, t0, time.monotonic()


def check_host(seconds: float, *, dt_s: float = 0.001) -> dict[str, Any]:
    """Pace a do-nothing 1 kHz loop for ``seconds`` at the session workers' scheduling
    (``EXO_REALTIME``), next to the host witness, and judge the machine (:func:`verdict`)."""

    from therapy.realtime import enter_realtime, leave_realtime

    witness = HostWitness()
    path = witness.start()
    view = WitnessView(path) if path else None
    try:
        if view is not None:  # the witness's first beat: it is running from here on
            deadline = time.monotonic() + 20.0
            while view.heartbeat_s() == 0.0 and time.monotonic() < deadline:
                time.sleep(0.01)
        rt = enter_realtime()
        try:
            late, gaps, t0, t_end = pace_idle(seconds, dt_s)
        finally:
            leave_realtime()
        pauses = None
        if view is not None:
            view.host_pause_s(t0, t_end, wait_s=0.5)  # caught up to the end
            pauses = view.gaps_s(t0, t_end)
        out = verdict(late, gaps, pauses, seconds)
        out["realtime"] = rt.policy
        out["host_witness"] = view is not None
        return out
    finally:
        if view is not None:
            view.close()
        witness.close()
