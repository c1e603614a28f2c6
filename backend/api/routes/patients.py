"""/patients: records, search, progress. Therapists see their care team's patients only."""

from __future__ import annotations

import functools
from concurrent.futures import Future
from typing import Annotated, Any, Literal, get_args
from urllib.parse import parse_qsl

from fastapi import APIRouter, Header, Query, Request, Response, status
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from pydantic import TypeAdapter
from starlette.types import Receive, Scope, Send

from backend.api.deps import (
    Clinician,
    CurrentUser,
    DatabaseDep,
    PatientIdPath,
    PrincipalDep,
    SessionDep,
    audit,
    audit_failed,
    await_read_audit,
    get_patient_for_user,
    load_principal,
    read_audit_values,
    run_read,
    run_read_on,
)
from backend.api.errors import error_responses
from backend.api.page_cache import (
    PageCache,
    SingleFlight,
    page_and_version,
    version_source,
    view_scope,
)
from backend.api.principal import Principal, PrincipalCache
from backend.db import crud
from backend.db.audit_writer import audit_values
from backend.db.crud import UserLike
from backend.db.engine import Database
from backend.db.models import Patient, User
from backend.schemas.common import INT32_MAX, Page, Sex, Side
from backend.schemas.patients import (
    PatientCreate,
    PatientDeidentifiedOut,
    PatientOut,
    PatientUpdate,
    ProgressOut,
    ProgressPoint,
)
from backend.schemas.therapy import SessionChoiceOut, SessionChoicesOut, WithheldChoiceOut

router = APIRouter(prefix="/patients", tags=["patients"], responses=error_responses(401, 403))

PatientSort = Literal[
    "id", "-id", "mrn", "-mrn", "last_name", "-last_name", "first_name", "-first_name",
    "birth_date", "-birth_date", "created_at", "-created_at", "updated_at", "-updated_at",
]  # fmt: skip
IfMatch = Annotated[
    str | None,
    Header(
        alias="If-Match",
        pattern=r'^(W/)?"?[0-9]{1,9}"?$',
        description="the version you read (ETag); the update is refused with 412 if stale",
    ),
]


def parse_if_match(value: str | None) -> int | None:
    if value is None:
        return None
    return int(value.removeprefix("W/").strip('"'))


def patient_out(p: Patient, team_ids: list[int] | None = None) -> PatientOut:
    return PatientOut(
        id=p.id,
        mrn=p.mrn,
        first_name=p.first_name,
        last_name=p.last_name,
        birth_date=p.birth_date,
        sex=p.sex,
        height_m=p.height_m,
        mass_kg=p.mass_kg,
        affected_side=p.affected_side,
        diagnosis=p.diagnosis,
        notes=p.notes,
        rom_limits_rad={k: list(v) for k, v in (p.rom_limits_rad or {}).items()},
        care_team_ids=sorted(u.id for u in p.care_team) if team_ids is None else team_ids,
        created_at=p.created_at,
        updated_at=p.updated_at,
        version=p.version,
    )


def patient_deidentified(p: Patient) -> PatientDeidentifiedOut:
    return PatientDeidentifiedOut(
        id=p.id,
        age_years=crud.age_years(p.birth_date),
        sex=p.sex,
        height_m=p.height_m,
        mass_kg=p.mass_kg,
        affected_side=p.affected_side,
        diagnosis=p.diagnosis,
        rom_limits_rad={k: list(v) for k, v in (p.rom_limits_rad or {}).items()},
    )


def patient_view(p: Patient, user: User) -> PatientOut | PatientDeidentifiedOut:
    return patient_deidentified(p) if user.role == "researcher" else patient_out(p)


_PATIENT_PAGE = TypeAdapter(Page[PatientOut])
_DEIDENTIFIED_PAGE = TypeAdapter(Page[PatientDeidentifiedOut])


def patient_page_json(
    database: Database,
    user: UserLike,
    *,
    q: str | None = None,
    sex: str | None = None,
    affected_side: str | None = None,
    sort: str = "last_name",
    limit: int = 50,
    offset: int = 0,
) -> tuple[bytes, int]:
    """One page of the patients ``user`` may see, as the response's JSON, and its row count.

    A read-only session, one statement for the page with its care teams (plain rows, no ORM
    objects), one validation + serialisation of the whole page in pydantic-core. The benchmark's floor route
    calls this too (with every patient visible and no audit)."""
    with database.read_session() as db:
        rows, total = crud.search_patient_rows(
            db,
            user=user,
            q=q,
            sex=sex,
            affected_side=affected_side,
            sort=(sort,),
            limit=limit,
            offset=offset,
            with_care_team=user.role != "researcher",
        )
    if user.role == "researcher":
        items: list[dict[str, Any]] = [patient_deidentified_dict(r) for r in rows]
        adapter: TypeAdapter[Any] = _DEIDENTIFIED_PAGE
    else:
        items = [patient_dict(r, crud.team_ids_of(r.care_team_csv)) for r in rows]
        adapter = _PATIENT_PAGE
    page = adapter.validate_python(
        {"items": items, "total": total, "limit": limit, "offset": offset}
    )
    return adapter.dump_json(page), len(rows)


def patient_dict(r: Any, team_ids: list[int]) -> dict[str, Any]:
    """A patients-table row as :class:`PatientOut`'s fields."""
    return {
        "id": r.id,
        "mrn": r.mrn,
        "first_name": r.first_name,
        "last_name": r.last_name,
        "birth_date": r.birth_date,
        "sex": r.sex,
        "height_m": r.height_m,
        "mass_kg": r.mass_kg,
        "affected_side": r.affected_side,
        "diagnosis": r.diagnosis,
        "notes": r.notes,
        "rom_limits_rad": r.rom_limits_rad or {},
        "care_team_ids": team_ids,
        "created_at": r.created_at,
        "updated_at": r.updated_at,
        "version": r.version,
    }


def patient_deidentified_dict(r: Any) -> dict[str, Any]:
    return {
        "id": r.id,
        "age_years": crud.age_years(r.birth_date),
        "sex": r.sex,
        "height_m": r.height_m,
        "mass_kg": r.mass_kg,
        "affected_side": r.affected_side,
        "diagnosis": r.diagnosis,
        "rom_limits_rad": r.rom_limits_rad or {},
    }


async def list_patients(
    request: Request,
    user: PrincipalDep,
    database: DatabaseDep,
    q: Annotated[
        str | None,
        Query(max_length=100, pattern=r"^[^\x00]*$", description="name, MRN or diagnosis"),
    ] = None,
    sex: Sex | None = None,
    affected_side: Side | None = None,
    sort: Annotated[
        PatientSort | None,
        Query(description="default last_name (researchers: id, and only id/created/updated)"),
    ] = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0, le=INT32_MAX)] = 0,
) -> Response:
    # The hot read: async, the caller from the token cache; the query + serialisation (a read
    # session: no write lock) and the group-committed audit row in one worker-thread call;
    # answered only once the audit row is committed.
    if sort is None:
        sort = "id" if user.role == "researcher" else "last_name"
    if user.role == "researcher" and sort.lstrip("-") not in crud.DEIDENTIFIED_SORT_FIELDS:
        allowed = sorted(crud.DEIDENTIFIED_SORT_FIELDS)
        raise RequestValidationError(
            [
                {
                    "loc": ("query", "sort"),
                    "msg": f"researchers may sort by {allowed}",
                    "type": "value_error",
                }
            ]
        )

    def page_and_audit() -> tuple[bytes, Future[None]]:
        # one worker-thread call: the read, then its audit row queued (or committed, when
        # this request leads the group commit); the thread is free while others commit
        body, count = patient_page_json(
            database,
            user,
            q=q,
            sex=sex,
            affected_side=affected_side,
            sort=sort,
            limit=limit,
            offset=offset,
        )
        values = read_audit_values(request, user, "list", "patient", "", detail={"count": count})
        return body, database.audit_writer.submit(values)

    body, pending = await run_read(request, page_and_audit)
    await await_read_audit(pending)  # answered only once its audit row is committed
    return Response(content=body, media_type="application/json")


class HotListRoute(APIRoute):
    """``GET /patients`` with a fast path in front of FastAPI's request handling.

    The route is an ordinary APIRoute (OpenAPI, validation errors, 401s all as documented);
    :func:`serve_list_fast` answers first when it can do so exactly as the full route would:
    a bearer token (the principal from the cache, else read as ``get_principal`` reads it),
    query parameters in their plain form (anything else, e.g. a repeated or non-canonical
    value, goes the documented way), a known data version. It then serves
    the cached page of that version (or builds and caches it) and awaits the audit row, with
    no dependency resolution, no Request object and no thread hop on a hit."""

    async def handle(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["method"] == "GET" and await serve_list_fast(scope, send):
            return
        await super().handle(scope, receive, send)


_KNOWN_PARAMS = frozenset({"q", "sex", "affected_side", "sort", "limit", "offset"})
_SEXES = frozenset(get_args(Sex))
_SIDES = frozenset(get_args(Side))
_SORTS = frozenset(get_args(PatientSort))
_Q_MAX_CHARS = 100


def _plain_int(text: str, low: int, high: int) -> int | None:
    """A canonical decimal (no sign, space or leading zero) in [low, high]; else None (the
    full route then validates it and answers exactly as documented)."""
    if not text.isascii() or not text.isdigit() or len(text) > 10:
        return None
    if len(text) > 1 and text[0] == "0":
        return None
    value = int(text)
    return value if low <= value <= high else None


def fast_list_query(query_string: bytes) -> dict[str, Any] | None:
    """The list's query parameters if every one given is plainly valid, else None.

    Parsed as Starlette parses them (latin-1, ``parse_qsl`` keeping blanks); unknown keys
    are ignored as FastAPI ignores them; a known key given twice is left to the full route."""
    given: dict[str, str] = {}
    for key, value in parse_qsl(query_string.decode("latin-1"), keep_blank_values=True):
        if key in _KNOWN_PARAMS:
            if key in given:
                return None
            given[key] = value
    q = given.get("q")
    if q is not None and (len(q) > _Q_MAX_CHARS or "\x00" in q):
        return None
    sex = given.get("sex")
    side = given.get("affected_side")
    sort = given.get("sort")
    if (sex is not None and sex not in _SEXES) or (side is not None and side not in _SIDES):
        return None
    if sort is not None and sort not in _SORTS:
        return None
    limit = _plain_int(given["limit"], 1, 200) if "limit" in given else 50
    offset = _plain_int(given["offset"], 0, INT32_MAX) if "offset" in given else 0
    if limit is None or offset is None:
        return None
    return {
        "q": q or None,  # "" filters nothing, as in the full route
        "sex": sex,
        "affected_side": side,
        "sort": sort,
        "limit": limit,
        "offset": offset,
    }


def _bearer(scope: Scope) -> str | None:
    """The bearer token as OAuth2PasswordBearer reads it (first Authorization header)."""
    for name, value in scope["headers"]:
        if name == b"authorization":
            scheme, _, param = value.decode("latin-1").partition(" ")
            return param.strip() if scheme.lower() == "bearer" else None
    return None


def patient_pages(state: Any) -> PageCache:
    cache: PageCache | None = getattr(state, "patient_pages", None)
    if cache is None:
        cache = state.patient_pages = PageCache()
    return cache


def page_builds(state: Any) -> SingleFlight:
    flights: SingleFlight | None = getattr(state, "patient_page_builds", None)
    if flights is None:
        flights = state.patient_page_builds = SingleFlight()
    return flights


async def serve_list_fast(scope: Scope, send: Send) -> bool:
    """Answer ``GET /patients`` from the page cache; False (nothing sent, nothing written)
    when the full route must answer instead."""
    state = scope["app"].state
    token = _bearer(scope)
    principals: PrincipalCache | None = getattr(state, "principals", None)
    if not token or principals is None:
        return False
    query = fast_list_query(scope.get("query_string", b""))
    if query is None:
        return False
    user: Principal | None = principals.get(token)
    if user is None:  # as get_principal: decode and read the user on a worker thread (401
        # raised as the dependency raises it), cached again for the next requests
        user = await run_read_on(state, load_principal, state.db, token, state.settings, principals)
    if query["sort"] is None:
        query["sort"] = "id" if user.role == "researcher" else "last_name"
    elif (
        user.role == "researcher" and query["sort"].lstrip("-") not in crud.DEIDENTIFIED_SORT_FIELDS
    ):
        return False  # the full route's 422
    database: Database = state.db
    source = version_source(database)
    version = await source.current() if source is not None else None
    if source is None or version is None:
        return False
    pages = patient_pages(state)
    key = (view_scope(user.role, user.id), *query.values())
    hit = pages.get(key, version)
    if hit is not None:
        body, count = hit
    else:
        page_json = functools.partial(patient_page_json, database, user, **query)

        async def build() -> tuple[bytes, int]:
            body, count, built = await run_read_on(state, page_and_version, page_json, source)
            if built is not None:
                pages.put(key, built, body, count)
            return body, count

        # the requests that missed on the same page and version share one build
        body, count = await page_builds(state).run((key, version), build)
    client = scope.get("client")
    values = audit_values(
        action="list",
        user_id=user.id,
        username=user.username,
        role=user.role,
        resource_type="patient",
        ip=client[0] if client else "",
        detail={"count": count},
    )
    try:
        await database.audit_writer.submit_async(values)  # answered only once committed
    except Exception as exc:
        raise audit_failed(exc) from exc
    await send(
        {
            "type": "http.response.start",
            "status": 200,
            "headers": [
                (b"content-length", str(len(body)).encode()),
                (b"content-type", b"application/json"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})
    return True


router.add_api_route(
    "",
    list_patients,
    methods=["GET"],
    response_model=Page[PatientOut] | Page[PatientDeidentifiedOut],
    responses=error_responses(401, 503),
    summary="Search patients (researchers get de-identified rows)",
    route_class_override=HotListRoute,
)


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=PatientOut,
    responses=error_responses(401, 403, 409),
)
def create_patient(
    body: PatientCreate, request: Request, response: Response, db: SessionDep, user: Clinician
) -> PatientOut:
    patient = crud.create_patient(db, user=user, data=body.model_dump())
    audit(db, request, user, "create", "patient", patient.id)
    response.headers["ETag"] = f'"{patient.version}"'
    return patient_out(patient)


@router.get(
    "/{patient_id}",
    response_model=PatientOut | PatientDeidentifiedOut,
    responses=error_responses(401, 404),
)
def read_patient(
    patient_id: PatientIdPath,
    request: Request,
    response: Response,
    db: SessionDep,
    user: CurrentUser,
) -> PatientOut | PatientDeidentifiedOut:
    patient = get_patient_for_user(db, user, patient_id, request)
    audit(db, request, user, "read", "patient", patient.id)
    response.headers["ETag"] = f'"{patient.version}"'
    return patient_view(patient, user)


@router.patch(
    "/{patient_id}",
    response_model=PatientOut,
    responses=error_responses(401, 403, 404, 409, 412),
)
def update_patient(
    patient_id: PatientIdPath,
    body: PatientUpdate,
    request: Request,
    response: Response,
    db: SessionDep,
    user: Clinician,
    if_match: IfMatch = None,
) -> PatientOut:
    patient = get_patient_for_user(db, user, patient_id, request)
    changes = body.model_dump(exclude_unset=True)
    changes = {k: v for k, v in changes.items() if v is not None or k in ("care_team_ids",)}
    if changes.get("care_team_ids") is None:
        changes.pop("care_team_ids", None)
    patient = crud.update_patient(
        db, patient=patient, changes=changes, if_match=parse_if_match(if_match)
    )
    audit(db, request, user, "update", "patient", patient.id, detail={"fields": sorted(changes)})
    response.headers["ETag"] = f'"{patient.version}"'
    return patient_out(patient)


@router.delete(
    "/{patient_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=error_responses(401, 403, 404, 409),
)
def delete_patient(
    patient_id: PatientIdPath, request: Request, db: SessionDep, user: Clinician
) -> Response:
    patient = get_patient_for_user(db, user, patient_id, request)
    crud.delete_patient(db, patient=patient)
    audit(db, request, user, "delete", "patient", patient_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/{patient_id}/session-choices",
    response_model=SessionChoicesOut,
    responses=error_responses(401, 404),
    summary="The sessions a device offers this patient, and the ones it withholds and why",
)
def patient_session_choices(
    patient_id: PatientIdPath,
    request: Request,
    db: SessionDep,
    user: CurrentUser,
    device: Annotated[str, Query(max_length=64, description="a device profile's name")],
) -> SessionChoicesOut:
    """Every (setting, trajectory, mode, walking speed) the device runs for this patient's
    body, checked as a session's start is; the rest with the reason in plain words. The
    dashboard's new-session form offers only these."""
    from backend.services.sessions import check_device, patient_spec, session_choices_for
    from therapy.catalogue import SPEED_LABELS

    patient = get_patient_for_user(db, user, patient_id, request)
    check_device(device)
    body = dict(patient_spec(patient))
    db.close()  # the answer may take seconds: no connection is held meanwhile
    offered, withheld = session_choices_for(device, body)
    return SessionChoicesOut(
        device=device,
        offered=[SessionChoiceOut(**vars(c)) for c in offered],
        withheld=[WithheldChoiceOut(**vars(w)) for w in withheld],
        speed_labels=SPEED_LABELS,
    )


@router.get(
    "/{patient_id}/progress",
    response_model=ProgressOut,
    responses=error_responses(401, 404),
    summary="Metrics across the patient's finished sessions, with per-session trends",
)
def patient_progress(
    patient_id: PatientIdPath, request: Request, db: SessionDep, user: CurrentUser
) -> ProgressOut:
    patient = get_patient_for_user(db, user, patient_id, request)
    rows = crud.patient_progress(db, patient=patient)
    points = [
        ProgressPoint(
            session_id=s.id,
            started_at=s.started_at,
            status=s.status,
            mode=str(s.plan_snapshot.get("mode", "")),
            device=s.device,
            duration_s=_float_or_none(s.summary.get("duration_s")),
            metrics=m,
        )
        for s, m in rows
    ]
    audit(db, request, user, "read", "progress", patient.id)
    return ProgressOut(
        patient_id=patient.id,
        sessions=points,
        trends=crud.trend_per_session([p.metrics for p in points]),
    )


def _float_or_none(value: object) -> float | None:
    if isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    return None
