"""/sessions: create from a plan or ad hoc, control (start/pause/resume/stop/estop, live
parameters), live status, events, report. The status machine is enforced in the database
(atomic transitions; an illegal one is 409), the loop itself runs in the session runner."""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Header, Query, Request, Response, status

from backend.api.deps import (
    Clinician,
    CurrentUser,
    SessionDep,
    SessionIdPath,
    audit,
    get_patient_for_user,
    get_plan_for_user,
    get_session_for_user,
)
from backend.api.devices import check_device, with_gait_defaults
from backend.api.errors import error_responses
from backend.api.routes.plans import check_session_feasible
from backend.config import Settings
from backend.db import crud
from backend.db.models import Patient, TherapySession, User
from backend.schemas.common import INT32_MAX, Page
from backend.schemas.sessions import (
    ParameterChange,
    ReportOut,
    SessionCreate,
    SessionEventOut,
    SessionOut,
    SessionStatus,
)
from backend.services import PatientSpec, SessionHalted, SessionRunner, SessionSink, SessionSpec
from therapy.parameters import check_parameter_names

log = logging.getLogger(__name__)

router = APIRouter(prefix="/sessions", tags=["sessions"], responses=error_responses(401, 403))

SessionSort = Literal["id", "-id", "created_at", "-created_at", "started_at", "-started_at"]
CONTROL_RESPONSES = error_responses(401, 403, 404, 409)


def session_out(
    row: TherapySession,
    *,
    live: dict[str, Any] | None = None,
    events: list[SessionEventOut] | None = None,
) -> SessionOut:
    out = SessionOut.model_validate(row)
    out.parameters_etag = parameters_etag(row.parameters)
    out.live = live
    out.events = events
    return out


def parameters_etag(parameters: Mapping[str, Any] | None) -> str:
    """A strong entity tag of a session's parameters: their content, so the status, summary
    or version of the row changing (start, pause, the runner's end) leaves it as it is."""
    text = json.dumps(dict(parameters or {}), sort_keys=True, separators=(",", ":"), default=str)
    return '"p-' + hashlib.sha256(text.encode()).hexdigest()[:20] + '"'


def _tag_matches(if_match: str, current: str) -> bool:
    """``If-Match`` (RFC 9110: ``*`` or a list of entity tags; strong comparison)."""
    tags = [t.strip() for t in if_match.split(",")]
    bare = current.strip('"')
    return any(t == "*" or t in (current, bare) for t in tags)


class _SessionLocks:
    """One lock per session for parameter changes in this process (one server process per
    database): the If-Match check, the runner's change and the row's merge happen as one step,
    and the runner and the record see the changes in the same order."""

    def __init__(self) -> None:
        self._guard = threading.Lock()
        self._locks: weakref.WeakValueDictionary[int, threading.Lock] = (
            weakref.WeakValueDictionary()
        )

    def get(self, session_id: int) -> threading.Lock:
        with self._guard:
            lock = self._locks.get(session_id)
            if lock is None:
                lock = threading.Lock()
                self._locks[session_id] = lock
            return lock


def _parameter_lock(request: Request, session_id: int) -> threading.Lock:
    state = request.app.state
    locks: _SessionLocks | None = getattr(state, "parameter_locks", None)
    if locks is None:
        with _LOCKS_GUARD:
            locks = getattr(state, "parameter_locks", None)
            if locks is None:
                locks = state.parameter_locks = _SessionLocks()
    return locks.get(session_id)


_LOCKS_GUARD = threading.Lock()


def _runner(request: Request) -> SessionRunner:
    runner: SessionRunner | None = getattr(request.app.state, "runner", None)
    if runner is None:
        raise crud.ConflictError("no session runner in this server (started without one)")
    return runner


def _sink(request: Request) -> SessionSink:
    sink: SessionSink = request.app.state.session_sink
    return sink


def telemetry_dir(settings: Settings, session_id: int) -> Path:
    return (settings.data_dir / "sessions" / str(session_id)).resolve()


def build_spec(row: TherapySession, patient: Patient, settings: Settings) -> SessionSpec:
    """The runner's view of a session: the prescription plus the patient's body, no identity."""
    snap = row.plan_snapshot
    return SessionSpec(
        session_id=row.id,
        device=row.device,
        mode=str(snap["mode"]),
        trajectory=str(snap["trajectory"]),
        parameters=dict(row.parameters or {}),
        duration_s=snap.get("duration_s"),
        strides=snap.get("strides"),
        patient=PatientSpec(
            height_m=patient.height_m,
            mass_kg=patient.mass_kg,
            affected_side=patient.affected_side,
            rom_rad={
                k: [float(v[0]), float(v[1])] for k, v in (patient.rom_limits_rad or {}).items()
            },
        ),
        telemetry_dir=str(telemetry_dir(settings, row.id)),
    )


@router.get("", response_model=Page[SessionOut], responses=error_responses(401))
def list_sessions(
    request: Request,
    db: SessionDep,
    user: CurrentUser,
    patient_id: Annotated[int | None, Query(ge=1, le=INT32_MAX)] = None,
    status_: Annotated[SessionStatus | None, Query(alias="status")] = None,
    device: Annotated[str | None, Query(max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")] = None,
    sort: SessionSort = "-created_at",
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0, le=INT32_MAX)] = 0,
) -> Page[SessionOut]:
    rows, total = crud.search_sessions(
        db, user=user, patient_id=patient_id, status=status_, device=device, sort=(sort,),
        limit=limit, offset=offset,
    )  # fmt: skip
    audit(db, request, user, "list", "session", "", detail={"count": len(rows)})
    return Page[SessionOut](
        items=[session_out(r) for r in rows], total=total, limit=limit, offset=offset
    )


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=SessionOut,
    responses=error_responses(401, 403, 404, 409),
    summary="Schedule a session from a plan (progression applied) or ad hoc",
)
def create_session(
    body: SessionCreate, request: Request, db: SessionDep, user: Clinician
) -> SessionOut:
    if body.plan_id is None:
        assert body.patient_id is not None
        get_patient_for_user(db, user, body.patient_id, request)
    else:
        get_plan_for_user(db, user, body.plan_id, request)
    if body.device is not None:
        check_device(body.device)
        if body.plan_id is None and body.mode is not None and body.trajectory is not None:
            body.parameters = with_gait_defaults(
                body.device, body.mode, body.trajectory, body.parameters
            )
    data = body.model_dump()
    check_session_feasible(db, user, request, body)  # 422 for a plan known to fault
    row = crud.create_session(db, user=user, data=data)
    crud.add_event(db, session_id=row.id, kind="scheduled", user=user)
    audit(db, request, user, "create", "session", row.id, detail={"patient_id": row.patient_id})
    return session_out(row)


@router.get("/{session_id}", response_model=SessionOut, responses=error_responses(401, 404))
def read_session(
    session_id: SessionIdPath, request: Request, db: SessionDep, user: CurrentUser
) -> SessionOut:
    row = get_session_for_user(db, user, session_id, request)
    runner: SessionRunner | None = getattr(request.app.state, "runner", None)
    live = runner.live_status(row.id) if runner is not None else None
    row, rows = crud.session_with_events(db, row)
    events = [SessionEventOut.model_validate(e) for e in rows]
    audit(db, request, user, "read", "session", row.id)
    return session_out(row, live=live, events=events)


@router.delete("/{session_id}", status_code=status.HTTP_204_NO_CONTENT, responses=CONTROL_RESPONSES)
def delete_session(
    session_id: SessionIdPath, request: Request, db: SessionDep, user: Clinician
) -> Response:
    row = get_session_for_user(db, user, session_id, request)
    crud.delete_session(db, session=row)
    audit(db, request, user, "delete", "session", session_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


def _reload(db: SessionDep, row: TherapySession) -> TherapySession:
    db.refresh(row)
    return row


#: Live modes of a loop that stopped for safety (`therapy.loop.MODE_CODES`).
HALTED_MODES = frozenset({"estop", "stopping"})


def _refuse_if_halted(runner: SessionRunner, session_id: int, what: str) -> None:
    """409 when the session's loop has stopped for safety (a fault or an e-stop): it cannot be
    paused, resumed or changed any more, whatever its row still says until the runner ends."""
    live = runner.live_status(session_id) or {}
    if live.get("mode") in HALTED_MODES:
        cause = live.get("fault") or "e-stop"
        raise crud.ConflictError(
            f"the session has stopped for safety ({cause}) at t = {live.get('t_s', 0.0):.2f} s;"
            f" it cannot {what}: it ends after its hold"
        )


def _control(
    action: str, session_id: int, request: Request, db: SessionDep, user: User
) -> TherapySession:
    """pause / resume / stop: DB transition first (atomic, 409 if illegal), then the runner."""
    row = get_session_for_user(db, user, session_id, request)
    crud.transition(db, session_id=row.id, action=action)  # 409 first if illegal
    runner = _runner(request)
    if action in ("pause", "resume"):
        _refuse_if_halted(runner, row.id, action)  # rolled back with the transition
    crud.add_event(db, session_id=row.id, kind=action, user=user)
    audit(db, request, user, action, "session", row.id)
    db.commit()  # committed before the runner acts: its sink writes from another thread
    try:
        getattr(runner, action)(row.id)
    except SessionHalted as exc:  # stopped for safety after the check above: undo the resume
        crud.transition(db, session_id=row.id, action="pause")
        crud.add_event(db, session_id=row.id, kind="refused", data={"command": action})
        db.commit()
        raise crud.ConflictError(str(exc)) from exc
    except KeyError as exc:
        if action != "stop":
            crud.transition(db, session_id=row.id, action="interrupt")
            crud.add_event(
                db,
                session_id=row.id,
                kind="interrupted",
                data={"reason": "runner does not know the session"},
            )
            db.commit()
            raise crud.ConflictError(
                "the session is not running in this server; marked interrupted"
            ) from exc
    return _reload(db, row)


@router.post("/{session_id}/start", response_model=SessionOut, responses=CONTROL_RESPONSES)
def start_session(
    session_id: SessionIdPath, request: Request, db: SessionDep, user: Clinician
) -> SessionOut:
    row = get_session_for_user(db, user, session_id, request)
    patient = db.get(Patient, row.patient_id)
    assert patient is not None
    settings: Settings = request.app.state.settings
    spec = build_spec(row, patient, settings)
    crud.transition(db, session_id=row.id, action="start")  # 409 first if illegal
    runner = _runner(request)
    row = _reload(db, row)
    row.telemetry_dir = spec["telemetry_dir"]
    crud.add_event(db, session_id=row.id, kind="start", user=user)
    audit(db, request, user, "start", "session", row.id)
    db.commit()
    Path(spec["telemetry_dir"]).mkdir(parents=True, exist_ok=True)
    try:
        runner.start(spec, _sink(request))
    except Exception as exc:
        # Never ran: back to scheduled, with the reason on record.
        db.rollback()
        crud.revert_start(db, session_id=row.id)
        crud.add_event(db, session_id=row.id, kind="start_failed", data={"error": str(exc)[:500]})
        db.commit()
        if isinstance(exc, ValueError):
            raise
        log.exception("session %s: runner could not start", row.id)
        raise crud.ConflictError(f"could not start the session: {exc}") from exc
    return session_out(_reload(db, row), live=runner.live_status(row.id))


@router.post("/{session_id}/pause", response_model=SessionOut, responses=CONTROL_RESPONSES)
def pause_session(
    session_id: SessionIdPath, request: Request, db: SessionDep, user: Clinician
) -> SessionOut:
    return session_out(_control("pause", session_id, request, db, user))


@router.post("/{session_id}/resume", response_model=SessionOut, responses=CONTROL_RESPONSES)
def resume_session(
    session_id: SessionIdPath, request: Request, db: SessionDep, user: Clinician
) -> SessionOut:
    return session_out(_control("resume", session_id, request, db, user))


@router.post("/{session_id}/stop", response_model=SessionOut, responses=CONTROL_RESPONSES)
def stop_session(
    session_id: SessionIdPath, request: Request, db: SessionDep, user: Clinician
) -> SessionOut:
    return session_out(_control("stop", session_id, request, db, user))


@router.post(
    "/{session_id}/estop",
    response_model=SessionOut,
    responses=CONTROL_RESPONSES,
    summary="Emergency stop: reaches the loop first, then the record",
)
def estop_session(
    session_id: SessionIdPath, request: Request, db: SessionDep, user: Clinician
) -> SessionOut:
    row = get_session_for_user(db, user, session_id, request)
    runner: SessionRunner | None = getattr(request.app.state, "runner", None)
    reached = False
    db.commit()  # hold no database lock while the runner acts (its sink writes from a thread)
    if runner is not None:
        try:
            runner.estop(row.id)  # safety first: before any database work
            reached = True
        except KeyError:
            pass
    try:
        crud.transition(db, session_id=row.id, action="estop")
    except crud.ConflictError:
        db.rollback()
        audit(
            db,
            request,
            user,
            "estop",
            "session",
            row.id,
            outcome="refused",
            detail={"status": row.status, "reached_runner": reached},
        )
        db.commit()
        raise
    crud.add_event(
        db,
        session_id=row.id,
        kind="estop",
        user=user,
        data={"source": "api", "reached_runner": reached},
    )
    audit(db, request, user, "estop", "session", row.id, detail={"reached_runner": reached})
    db.commit()
    return session_out(_reload(db, row))


IfMatchParameters = Annotated[
    str | None,
    Header(
        alias="If-Match",
        max_length=200,
        description="the session's parameters_etag you read: the change is refused with 412 "
        "if the parameters were changed since (the status changing does not count)",
    ),
]


@router.patch(
    "/{session_id}/parameters",
    response_model=SessionOut,
    responses={
        **CONTROL_RESPONSES,
        **error_responses(412),
    },
    summary="Change mode parameters, live while running or paused",
)
def change_parameters(
    session_id: SessionIdPath,
    body: ParameterChange,
    request: Request,
    response: Response,
    db: SessionDep,
    user: Clinician,
    if_match: IfMatchParameters = None,
) -> SessionOut:
    """A live change is a command to the running loop: it is applied and recorded in the order
    received and never refused because the session row changed meanwhile (status, summary,
    version); only ``If-Match`` guards against a concurrent change of the parameters."""
    row = get_session_for_user(db, user, session_id, request)
    # Hold no database lock (SQLite: the write gate) while waiting for the session's lock:
    # its holder needs the database to finish.
    db.commit()
    with _parameter_lock(request, row.id):
        current = crud.lock_session(db, session_id=row.id)  # as committed now, not as read
        if if_match is not None and not _tag_matches(if_match, parameters_etag(current.parameters)):
            raise crud.PreconditionFailed(
                "the session's parameters were changed since you read them"
                f" (now {parameters_etag(current.parameters)}); re-read and retry"
            )
        live = current.status in ("running", "paused")
        if not live:  # stored for the start, where a live-only name would be refused
            check_parameter_names(body.parameters)
        if live:
            runner = _runner(request)
            _refuse_if_halted(runner, row.id, "change parameters")
            # End the transaction first: the runner's reader thread records the worker's
            # events (sink → DB) before it reads the reply this call waits for.
            db.commit()
            try:
                runner.set_parameters(row.id, body.parameters)  # ValueError → 422, no change
            except SessionHalted as exc:
                raise crud.ConflictError(str(exc)) from exc
            except KeyError as exc:
                raise crud.ConflictError("the session is not running in this server") from exc
            current = crud.lock_session(db, session_id=row.id)
        crud.set_session_parameters(
            db, session=current, parameters=body.parameters, applied_live=live
        )
        crud.add_event(
            db,
            session_id=row.id,
            kind="parameter_change",
            user=user,
            data={"parameters": dict(body.parameters)},
        )
        audit(
            db,
            request,
            user,
            "parameter_change",
            "session",
            row.id,
            detail={"parameters": sorted(body.parameters)},
        )
        db.commit()  # under the lock: the next change's If-Match check sees this one
    out = session_out(current)
    response.headers["ETag"] = out.parameters_etag
    return out


@router.get(
    "/{session_id}/events",
    response_model=list[SessionEventOut],
    responses=error_responses(401, 404),
)
def list_session_events(
    session_id: SessionIdPath, request: Request, db: SessionDep, user: CurrentUser
) -> list[SessionEventOut]:
    row = get_session_for_user(db, user, session_id, request)
    audit(db, request, user, "read", "session_events", row.id)
    return [SessionEventOut.model_validate(e) for e in crud.list_events(db, session_id=row.id)]


@router.get(
    "/{session_id}/report",
    response_model=ReportOut,
    responses=error_responses(401, 404, 409),
    summary="The session report (metrics, per-stride table) once the session has ended",
)
def read_report(
    session_id: SessionIdPath, request: Request, db: SessionDep, user: CurrentUser
) -> ReportOut:
    row = get_session_for_user(db, user, session_id, request)
    report = crud.get_report(db, session_id=row.id)
    if report is None:
        raise crud.ConflictError(f"no report yet (the session is {row.status})")
    audit(db, request, user, "read", "report", row.id)
    return ReportOut(
        session_id=row.id,
        status=row.status,  # type: ignore[arg-type]
        created_at=report.created_at,
        report=report.content,
    )
