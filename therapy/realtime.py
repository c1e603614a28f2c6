"""Soft real-time set-up for the thread that runs the 1 kHz loop.

On Linux a process with CAP_SYS_NICE (root in a container, or ``setcap`` on the interpreter)
can put the loop thread under ``SCHED_FIFO``: it then preempts web requests, compression and
browser streaming on the same machine, which is what keeps tick lateness under a millisecond on
a busy 2-core host. Without the privilege we fall back to the best ``nice`` we may take and say
so; nothing here ever fails the session.

Policy comes from ``EXO_REALTIME``: ``auto`` (default: try, fall back), ``off`` (leave the
scheduler alone, e.g. for tests that must not compete with the machine), ``required`` (raise if
SCHED_FIFO cannot be had: for a clinic's hardware cart).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
from dataclasses import dataclass

REALTIME_ENV = "EXO_REALTIME"
DEFAULT_FIFO_PRIORITY = 40  # below the kernel's threaded IRQs (50), above everything normal
_MCL_CURRENT = 1


@dataclass(frozen=True)
class RealtimeStatus:
    policy: str  # "fifo" | "nice" | "normal"
    priority: int  # FIFO priority, or the nice value
    memory_locked: bool
    detail: str


def realtime_policy() -> str:
    value = os.environ.get(REALTIME_ENV, "auto").strip().lower()
    if value not in ("auto", "off", "required"):
        raise ValueError(f"{REALTIME_ENV} must be auto, off or required, not {value!r}")
    return value


def _lock_memory() -> bool:
    """Lock the pages mapped now (not future ones: MuJoCo and numpy allocate later)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.mlockall(_MCL_CURRENT) == 0
    except (OSError, AttributeError):
        return False


def enter_realtime(
    priority: int = DEFAULT_FIFO_PRIORITY, *, policy: str | None = None
) -> RealtimeStatus:
    """Raise the calling thread's scheduling class for the loop; report what was obtained.

    Also shortens the GIL switch interval so a lower-priority Python thread of the same process
    (telemetry writer, stream publisher) hands the interpreter back within 0.2 ms rather than 5.
    """
    policy = policy or realtime_policy()
    if policy == "off":
        return RealtimeStatus("normal", 0, False, f"{REALTIME_ENV}=off")
    sys.setswitchinterval(0.0002)
    locked = _lock_memory()
    if hasattr(os, "sched_setscheduler"):
        try:
            # pid 0 is the calling thread on Linux
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            return RealtimeStatus("fifo", priority, locked, "SCHED_FIFO")
        except (PermissionError, OSError) as exc:
            reason = f"SCHED_FIFO refused ({exc.strerror or exc})"
    else:
        reason = "no sched_setscheduler on this platform"
    if policy == "required":
        raise PermissionError(f"{REALTIME_ENV}=required but {reason}")
    try:
        nice = os.nice(-10) if hasattr(os, "nice") else 0
        return RealtimeStatus("nice", nice, locked, reason + "; nice -10")
    except (PermissionError, OSError):
        return RealtimeStatus("normal", 0, locked, reason + "; nice refused")


def leave_realtime() -> None:
    """Back to SCHED_OTHER for the calling thread (after the loop, before slow clean-up)."""
    if hasattr(os, "sched_setscheduler"):
        try:
            if os.sched_getscheduler(0) == os.SCHED_FIFO:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    sys.setswitchinterval(0.005)


class QuietGC:
    """No automatic garbage collection while the loop runs: collections happen in slack time.

    A generation-2 collection of a process holding MuJoCo, numpy and FastAPI objects takes
    several milliseconds; at 1 kHz that is a late tick. The loop calls `collect_young` when it
    has time to spare before its next deadline. Objects that exist at entry are frozen (never
    scanned again).
    """

    def __init__(self) -> None:
        self._was_enabled = gc.isenabled()

    def __enter__(self) -> QuietGC:
        gc.collect()
        gc.freeze()
        gc.disable()
        return self

    def collect_young(self) -> int:
        return gc.collect(0)

    def __exit__(self, *exc: object) -> None:
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()
