"""/sessions: create from a plan or ad hoc, control (start/pause/resume/stop/estop, live
parameters), live status, events, report. The status machine is enforced in the database
(atomic transitions; an illegal one is 409), the loop itself runs in the session runner; what
happens between the two is ``backend.services.sessions`` (these routes parse, find the rows
the caller may see, call it and shape the response)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Header, Query, Request, Response, status

from backend.api.deps import (
    Clinician,
    CurrentUser,
    OptionalRunnerDep,
    ParameterLocksDep,
    SessionDep,
    SessionIdPath,
    SessionSinkDep,
    SettingsDep,
    audit,
    client_ip,
    get_patient_for_user,
    get_plan_for_user,
    get_session_for_user,
)
from backend.api.errors import error_responses
from backend.db import crud
from backend.db.models import TherapySession
from backend.schemas.common import INT32_MAX, Page
from backend.schemas.sessions import (
    ParameterChange,
    ReportOut,
    SessionCreate,
    SessionEventOut,
    SessionOut,
    SessionStatus,
)
from backend.services import sessions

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
    out.parameters_etag = sessions.parameters_etag(row.parameters)
    out.live = live
    out.events = events
    return out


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
        plan = None
        patient = get_patient_for_user(db, user, body.patient_id, request)
    else:
        plan = get_plan_for_user(db, user, body.plan_id, request)
        patient = get_patient_for_user(db, user, plan.patient_id, request)
    row = sessions.create(
        db, user=user, ip=client_ip(request), data=body.model_dump(), patient=patient, plan=plan
    )
    return session_out(row)


@router.get("/{session_id}", response_model=SessionOut, responses=error_responses(401, 404))
def read_session(
    session_id: SessionIdPath,
    request: Request,
    db: SessionDep,
    user: CurrentUser,
    runner: OptionalRunnerDep,
) -> SessionOut:
    row = get_session_for_user(db, user, session_id, request)
    row, live, rows = sessions.status(db, row=row, user=user, ip=client_ip(request), runner=runner)
    events = [SessionEventOut.model_validate(e) for e in rows]
    return session_out(row, live=live, events=events)


@router.delete("/{session_id}", status_code=status.HTTP_204_NO_CONTENT, responses=CONTROL_RESPONSES)
def delete_session(
    session_id: SessionIdPath, request: Request, db: SessionDep, user: Clinician
) -> Response:
    row = get_session_for_user(db, user, session_id, request)
    crud.delete_session(db, session=row)
    audit(db, request, user, "delete", "session", session_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post("/{session_id}/start", response_model=SessionOut, responses=CONTROL_RESPONSES)
def start_session(
    session_id: SessionIdPath,
    request: Request,
    db: SessionDep,
    user: Clinician,
    runner: OptionalRunnerDep,
    sink: SessionSinkDep,
    settings: SettingsDep,
) -> SessionOut:
    row = get_session_for_user(db, user, session_id, request)
    row, live = sessions.start(
        db, row=row, user=user, ip=client_ip(request), runner=runner, sink=sink, settings=settings
    )
    return session_out(row, live=live)


def _control(
    action: str,
    session_id: int,
    request: Request,
    db: SessionDep,
    user: Clinician,
    runner: OptionalRunnerDep,
) -> SessionOut:
    row = get_session_for_user(db, user, session_id, request)
    return session_out(
        sessions.control(
            db, action=action, row=row, user=user, ip=client_ip(request), runner=runner
        )
    )


@router.post("/{session_id}/pause", response_model=SessionOut, responses=CONTROL_RESPONSES)
def pause_session(
    session_id: SessionIdPath,
    request: Request,
    db: SessionDep,
    user: Clinician,
    runner: OptionalRunnerDep,
) -> SessionOut:
    return _control("pause", session_id, request, db, user, runner)


@router.post("/{session_id}/resume", response_model=SessionOut, responses=CONTROL_RESPONSES)
def resume_session(
    session_id: SessionIdPath,
    request: Request,
    db: SessionDep,
    user: Clinician,
    runner: OptionalRunnerDep,
) -> SessionOut:
    return _control("resume", session_id, request, db, user, runner)


@router.post("/{session_id}/stop", response_model=SessionOut, responses=CONTROL_RESPONSES)
def stop_session(
    session_id: SessionIdPath,
    request: Request,
    db: SessionDep,
    user: Clinician,
    runner: OptionalRunnerDep,
) -> SessionOut:
    return _control("stop", session_id, request, db, user, runner)


@router.post(
    "/{session_id}/estop",
    response_model=SessionOut,
    responses=CONTROL_RESPONSES,
    summary="Emergency stop: reaches the loop first, then the record",
)
def estop_session(
    session_id: SessionIdPath,
    request: Request,
    db: SessionDep,
    user: Clinician,
    runner: OptionalRunnerDep,
) -> SessionOut:
    row = get_session_for_user(db, user, session_id, request)
    return session_out(sessions.estop(db, row=row, user=user, ip=client_ip(request), runner=runner))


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
    runner: OptionalRunnerDep,
    locks: ParameterLocksDep,
    if_match: IfMatchParameters = None,
) -> SessionOut:
    """A live change is a command to the running loop: it is applied and recorded in the order
    received and never refused because the session row changed meanwhile (status, summary,
    version); only ``If-Match`` guards against a concurrent change of the parameters."""
    row = get_session_for_user(db, user, session_id, request)
    current = sessions.set_parameters(
        db,
        row=row,
        user=user,
        ip=client_ip(request),
        parameters=body.parameters,
        if_match=if_match,
        runner=runner,
        locks=locks,
    )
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
