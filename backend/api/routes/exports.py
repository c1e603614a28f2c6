"""GET /sessions/{id}/export?format=csv|parquet|mot|sto|c3d|json — one audit row per export.

Researchers get de-identified files (no name, MRN, birth date or notes; the patient is a
pseudonym). The work happens in FastAPI's thread pool (a sync route), not on the event loop.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request, Response
from fastapi.responses import FileResponse, StreamingResponse

from backend.api.deps import (
    CurrentUser,
    SessionDep,
    SessionIdPath,
    SettingsDep,
    audit,
    get_session_for_user,
)
from backend.api.errors import error_responses
from backend.db import crud
from backend.db.models import Patient, TherapySession
from backend.services import exports
from backend.services import telemetry_store as store

router = APIRouter(tags=["exports"], responses=error_responses(401, 403, 404))

FormatQuery = Annotated[
    exports.ExportFormat,
    Query(
        alias="format",
        description="csv | parquet (every telemetry channel at the control rate), mot (OpenSim "
        "joint angles, degrees), sto (OpenSim torques and forces), c3d (angles as points, every "
        "channel as analog), json (session record and report)",
        examples=["mot"],
    ),
]
#: Roles that may see who the patient is; everyone else gets de-identified exports.
IDENTIFIED_ROLES = frozenset({"therapist", "admin"})


def session_info(db: Any, row: TherapySession) -> dict[str, Any]:
    """The session record as plain data (identified; ``exports.deidentify`` strips it)."""
    patient = db.get(Patient, row.patient_id)
    row, events = crud.session_with_events(db, row)
    return {
        "session": {
            "id": row.id,
            "patient_id": row.patient_id,
            "therapist_id": row.therapist_id,
            "plan_id": row.plan_id,
            "device": row.device,
            "status": row.status,
            "created_at": row.created_at,
            "started_at": row.started_at,
            "ended_at": row.ended_at,
            "parameters": row.parameters,
            "summary": row.summary,
        },
        "plan": row.plan_snapshot,
        "patient": {
            "id": patient.id,
            "mrn": patient.mrn,
            "first_name": patient.first_name,
            "last_name": patient.last_name,
            "birth_date": patient.birth_date,
            "age_years": crud.age_years(patient.birth_date),
            "sex": patient.sex,
            "height_m": patient.height_m,
            "mass_kg": patient.mass_kg,
            "affected_side": patient.affected_side,
            "diagnosis": patient.diagnosis,
            "notes": patient.notes,
        }
        if patient is not None
        else {},
        "events": [{"at": e.at, "t_s": e.t_s, "kind": e.kind, "data": e.data} for e in events],
    }


@router.get(
    "/sessions/{session_id}/export",
    summary="Export a session's telemetry or report",
    response_class=Response,
    responses={
        200: {
            "description": "the file (Content-Disposition: attachment)",
            "content": {media: {} for media in sorted(set(exports.MEDIA_TYPES.values()))},
        },
        409: {"description": "the session has no telemetry yet"},
    },
)
def export_session(
    session_id: SessionIdPath,
    fmt: FormatQuery,
    request: Request,
    db: SessionDep,
    user: CurrentUser,
    settings: SettingsDep,
) -> Response:
    row = get_session_for_user(db, user, session_id, request)
    deidentified = user.role not in IDENTIFIED_ROLES
    directory = Path(row.telemetry_dir) if row.telemetry_dir else None
    files = store.list_files(directory) if directory is not None else None
    if fmt != "json" and (files is None or not files.readable):
        raise HTTPException(status_code=409, detail="this session has no telemetry yet")
    disposition = {"Content-Disposition": f'attachment; filename="session-{row.id}.{fmt}"'}

    def audited(size: int | None) -> None:
        detail: dict[str, Any] = {"format": fmt, "deidentified": deidentified}
        if size is not None:
            detail["bytes"] = size
        audit(db, request, user, "export", "session", session_id, detail=detail)

    # Whole-session channels at 1 kHz can be large: CSV streams from the Parquet files in
    # pieces, and the finished session's Parquet file is sent as it is stored (it holds no
    # identity: columns, clocks, session id, device).
    if fmt == "csv" and files is not None:
        audited(None)
        return StreamingResponse(
            store.iter_csv(files.readable[0].parent), media_type="text/csv", headers=disposition
        )
    if fmt == "parquet" and files is not None and files.final is not None:
        audited(files.final.stat().st_size)
        return FileResponse(
            files.final, media_type=exports.MEDIA_TYPES["parquet"], headers=disposition
        )
    info = session_info(db, row)
    report_row = crud.get_report(db, session_id=row.id)
    report = report_row.content if report_row is not None else None
    columns = None
    if fmt != "json" and directory is not None:
        columns = store.read_columns(directory, as_stored=True)
    try:
        result = exports.build_export(
            fmt,
            columns=columns,
            info=info,
            report=report,
            deidentified=deidentified,
            salt=settings.secret,
        )
    except exports.ExportError as exc:
        raise HTTPException(status_code=409, detail=str(exc)) from exc
    audited(len(result.content))
    return Response(content=result.content, media_type=result.media_type, headers=disposition)
