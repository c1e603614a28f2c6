"""Services behind the API. The seam between the records API and the session runner lives here.

The API (``backend/api``) never imports a runner implementation. ``create_app`` puts an object
implementing :class:`SessionRunner` on ``app.state.runner`` (built by ``make_runner`` in
``backend/services/runner.py`` when that module provides it) and hands it a
:class:`SessionSink` that writes what the runner reports into the database.

Flow of one session::

    POST /sessions/{id}/start  → DB row scheduled→running (atomic), then runner.start(spec, sink)
    POST /sessions/{id}/pause  → DB running→paused, then runner.pause(id)   (resume, stop alike)
    POST /sessions/{id}/estop  → runner.estop(id) FIRST (reaches the loop within one tick), then
                                 DB →estopped and an ``estop`` event row
    PATCH /sessions/{id}/parameters → runner.set_parameters(id, params) (ValueError → 422;
                                 SessionHalted, a loop stopped for safety → 409)
    GET /sessions/{id}         → runner.live_status(id) merged into the response as ``live``
    the loop ends by itself    → sink.on_finished(id, "completed", report, summary)
    a fault in the loop        → sink.on_event(id, "fault", t_s, {...}); the runner makes the
                                 device safe and calls sink.on_finished(id, "estopped"|"stopped",
                                 ...)
    server restart             → rows left running/paused are marked ``interrupted``; the API calls
                                 runner.recover(id) for each and stores what it returns.

All values crossing this seam are plain JSON-able data (dicts, lists, str, float, int, bool,
None), so the runner can live in another process.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal, Protocol, TypedDict, runtime_checkable

#: Terminal session statuses the runner may report through ``SessionSink.on_finished``.
FinishStatus = Literal["completed", "stopped", "estopped", "interrupted"]


class PatientRecord(TypedDict):
    """The patient as a session needs it (no identifying data)."""

    height_m: float
    mass_kg: float
    affected_side: str  # "left" | "right" | "none"
    rom_rad: dict[str, list[float]]  # joint name → [lo, hi]; empty = the device defaults


class SessionRecord(TypedDict):
    """One session as the records hand it to the runner (built by the API from the session
    row): its ids and where its telemetry goes, around the fields the runner turns into the
    session's plan (`therapy.plan.SessionPlan.from_record`, the one plan type)."""

    session_id: int
    device: str  # device profile name (therapy.devices.list_devices())
    mode: str
    trajectory: str
    parameters: dict[str, Any]
    duration_s: float | None
    strides: int | None
    patient: PatientRecord
    telemetry_dir: str  # directory this session's telemetry files go to (created by the API)


class SessionHalted(ValueError):
    """The session's loop has stopped for safety (a fault, an e-stop): it takes no more pause,
    resume or parameter change (the API answers 409)."""


@runtime_checkable
class SessionSink(Protocol):
    """Where the runner reports; implemented by the API (writes event/report rows).

    Calls may come from any thread of the server process; each call is short and thread-safe.
    """

    def on_event(
        self, session_id: int, kind: str, t_s: float | None, data: Mapping[str, Any]
    ) -> None:
        """Record an event: ``kind`` e.g. "fault", "mode_change", "note"."""
        ...

    def on_finished(
        self,
        session_id: int,
        status: FinishStatus,
        report: Mapping[str, Any] | None,
        summary: Mapping[str, Any],
    ) -> None:
        """The loop has ended and the device is safe. ``report`` is
        ``therapy.metrics.session_report(...)`` output (or None when there is too little data);
        ``summary`` has at least ``duration_s`` and ``ticks`` and ``telemetry_files``."""
        ...


@runtime_checkable
class SessionRunner(Protocol):
    """Runs sessions on the configured device, off the web server's event loop and GIL.

    Every method returns quickly. Methods raise ``KeyError`` for a session the runner does not
    know and ``ValueError`` (with a message naming the field) for bad parameters.
    """

    def start(self, spec: SessionRecord, sink: SessionSink) -> None: ...

    def pause(self, session_id: int) -> None: ...

    def resume(self, session_id: int) -> None: ...

    def stop(self, session_id: int) -> None: ...

    def estop(self, session_id: int) -> None:
        """Must reach the loop within one control tick."""
        ...

    def set_parameters(self, session_id: int, parameters: Mapping[str, Any]) -> None: ...

    def live_status(self, session_id: int) -> dict[str, Any] | None:
        """Live figures of a running/paused session (t_s, tick, mode, lateness, ...); None if
        the runner is not running it."""
        ...

    def recover(self, session_id: int, telemetry_dir: str) -> dict[str, Any]:
        """After a crash: make the telemetry readable and say what was recovered
        (``duration_s``, ``ticks``, ``telemetry_files``...)."""
        ...

    def shutdown(self) -> None:
        """Stop every session safely (status ``interrupted``) and free the worker."""
        ...
