"""Dependencies every route uses: the DB session, the current user, role checks, audit, and
the server's services (session runner, stream hub, 3D viewers, simulation jobs).

The services are built once in the app's lifespan (``backend.main``); a route reaches them only
through the ``Annotated`` dependencies below (``RunnerDep``, ``StreamHubDep``, ``ViewerDep``,
``JobsDep``...), so a test swaps one with ``app.dependency_overrides[get_runner] = ...`` or
builds the app with its own factories (``create_app(runner_factory=..., jobs_factory=...)``).

Other parts' routes (exports, stream, simulations) use these too::

    @router.get("/sessions/{session_id}/export")
    def export(session_id: SessionIdPath, db: SessionDep, user: CurrentUser, request: Request):
        row = get_session_for_user(db, user, session_id)       # 404 unless visible
        audit(db, request, user, "export", "session", session_id, detail={"format": fmt})
"""

from __future__ import annotations

import asyncio
import functools
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from typing import Annotated, Any, TypeVar

import anyio
from fastapi import Depends, HTTPException, Path, Request, status
from fastapi.security import OAuth2PasswordBearer
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from backend.api.principal import USERS_EPOCH, Principal, PrincipalCache
from backend.config import Settings
from backend.db import crud
from backend.db.audit_writer import AuditWriter, audit_values
from backend.db.engine import Database
from backend.db.models import Patient, TherapyPlan, TherapySession, User
from backend.schemas.common import INT32_MAX
from backend.security import (
    RateLimiter,
    TokenError,
    decode_access_token,
    decode_access_token_claims,
)
from backend.services import SessionRunner, SessionSink
from backend.services.sessions import SessionLocks
from backend.services.simulations import JobManager
from backend.services.streaming import StreamHub
from backend.services.viewer import ViewerManager

_Row = TypeVar("_Row")

API_PREFIX = "/api/v1"

oauth2_scheme = OAuth2PasswordBearer(tokenUrl=f"{API_PREFIX}/auth/token", auto_error=False)


async def get_settings(conn: HTTPConnection) -> Settings:
    # async: FastAPI runs a sync dependency on the threadpool (a thread hop for nothing)
    settings: Settings = conn.app.state.settings
    return settings


async def get_database(conn: HTTPConnection) -> Database:
    database: Database = conn.app.state.db
    return database


def get_db(request: Request) -> Iterator[Session]:
    """One transaction per request: committed after the route returns, rolled back on error."""
    database: Database = request.app.state.db
    with database.session() as db:
        yield db


SettingsDep = Annotated[Settings, Depends(get_settings)]
DatabaseDep = Annotated[Database, Depends(get_database)]
# scope="function": the transaction commits when the route returns, *before* the response is
# sent (FastAPI's default for yield dependencies ends them after the response: a client could
# hold a 201 for a write whose commit then failed, or read before it is committed).
SessionDep = Annotated[Session, Depends(get_db, scope="function")]
TokenDep = Annotated[str | None, Depends(oauth2_scheme)]


# -- the server's services (built in the app's lifespan, ``backend.main``) --------------------
# Every getter is async and works for HTTP and WebSocket routes alike (an HTTPConnection).


async def get_optional_runner(conn: HTTPConnection) -> SessionRunner | None:
    """The session runner, or None in a server started without one (``start_runner=False``)."""
    runner: SessionRunner | None = getattr(conn.app.state, "runner", None)
    return runner


async def get_runner(conn: HTTPConnection) -> SessionRunner:
    """The session runner; 409 in a server started without one."""
    runner = await get_optional_runner(conn)
    if runner is None:
        raise crud.ConflictError("no session runner in this server (started without one)")
    return runner


async def get_session_sink(conn: HTTPConnection) -> SessionSink:
    sink: SessionSink = conn.app.state.session_sink
    return sink


async def get_stream_hub(conn: HTTPConnection) -> StreamHub:
    hub: StreamHub = conn.app.state.stream_hub
    return hub


async def get_viewers(conn: HTTPConnection) -> ViewerManager:
    manager: ViewerManager = conn.app.state.viewer_manager
    return manager


async def get_jobs(conn: HTTPConnection) -> JobManager:
    jobs: JobManager = conn.app.state.simulations
    return jobs


async def get_parameter_locks(conn: HTTPConnection) -> SessionLocks:
    """One lock per session for its parameter changes (``backend.services.sessions``)."""
    locks: SessionLocks = conn.app.state.parameter_locks
    return locks


async def get_login_limiter(conn: HTTPConnection) -> RateLimiter:
    limiter: RateLimiter = conn.app.state.login_limiter
    return limiter


OptionalRunnerDep = Annotated[SessionRunner | None, Depends(get_optional_runner)]
RunnerDep = Annotated[SessionRunner, Depends(get_runner)]
SessionSinkDep = Annotated[SessionSink, Depends(get_session_sink)]
StreamHubDep = Annotated[StreamHub, Depends(get_stream_hub)]
ViewerDep = Annotated[ViewerManager, Depends(get_viewers)]
JobsDep = Annotated[JobManager, Depends(get_jobs)]
ParameterLocksDep = Annotated[SessionLocks, Depends(get_parameter_locks)]
LoginLimiterDep = Annotated[RateLimiter, Depends(get_login_limiter)]


def client_ip(request: Request) -> str:
    return request.client.host if request.client else ""


def _unauthorized(message: str) -> HTTPException:
    return HTTPException(
        status_code=status.HTTP_401_UNAUTHORIZED,
        detail=message,
        headers={"WWW-Authenticate": "Bearer"},
    )


def authenticate_token(db: Session, token: str | None, settings: Settings) -> User:
    """The active user a bearer token belongs to; HTTPException 401 otherwise.

    Also for WebSocket routes (token in a query parameter or first message)."""
    if not token:
        raise _unauthorized("not authenticated: send Authorization: Bearer <token>")
    if len(token) > 4096:
        raise _unauthorized("invalid token")
    try:
        user_id = decode_access_token(
            token, secret=settings.secret, algorithm=settings.jwt_algorithm
        )
    except TokenError as exc:
        raise _unauthorized(str(exc)) from exc
    user = db.get(User, user_id)
    if user is None or not user.is_active:
        raise _unauthorized("user not found or inactive")
    return user


def get_current_user(db: SessionDep, settings: SettingsDep, token: TokenDep) -> User:
    return authenticate_token(db, token, settings)


CurrentUser = Annotated[User, Depends(get_current_user)]


_R = TypeVar("_R")


async def run_read(request: Request, fn: Callable[..., _R], *args: Any, **kwargs: Any) -> _R:
    """``fn(*args, **kwargs)`` on a worker thread, at most ``db_read_concurrency`` at a time.

    The cap is FIFO (waiters queue fairly on the event loop) and small: on a 2-core host more
    threads in the GIL only make every request slower and the tail longer."""
    return await run_read_on(request.app.state, fn, *args, **kwargs)


async def run_read_on(state: Any, fn: Callable[..., _R], *args: Any, **kwargs: Any) -> _R:
    """:func:`run_read` given the app's ``state`` (for ASGI-level handlers without a
    Request)."""
    loop = asyncio.get_running_loop()
    held: tuple[Any, anyio.CapacityLimiter] | None = getattr(state, "read_limiter", None)
    if held is None or held[0] is not loop:  # one per event loop (a test client makes new ones)
        held = state.read_limiter = (
            loop,
            anyio.CapacityLimiter(state.settings.db_read_concurrency),
        )
    return await anyio.to_thread.run_sync(functools.partial(fn, *args, **kwargs), limiter=held[1])


def load_principal(
    database: Database,
    token: str | None,
    settings: Settings,
    cache: PrincipalCache | None = None,
) -> Principal:
    """Decode ``token`` and read its user (id, username, role, active): a read-only
    transaction, no ORM objects. HTTPException 401 as :func:`authenticate_token`."""
    if not token:
        raise _unauthorized("not authenticated: send Authorization: Bearer <token>")
    if len(token) > 4096:
        raise _unauthorized("invalid token")
    try:
        user_id, exp_unix_s = decode_access_token_claims(
            token, secret=settings.secret, algorithm=settings.jwt_algorithm
        )
    except TokenError as exc:
        raise _unauthorized(str(exc)) from exc
    epoch = USERS_EPOCH.value  # read before the row: a change after this empties the entry
    table = User.__table__
    with database.read_session() as db:
        row = db.execute(
            select(table.c.id, table.c.username, table.c.role, table.c.is_active).where(
                table.c.id == user_id
            )
        ).first()
    if row is None or not row.is_active:
        raise _unauthorized("user not found or inactive")
    principal = Principal(id=row.id, username=row.username, role=row.role)
    if cache is not None:
        cache.put(token, principal, exp_unix_s, epoch)
    return principal


async def get_principal(request: Request, token: TokenDep) -> Principal:
    """The caller of a read-only route: from the per-token cache, else the database (on the
    threadpool; the event loop never waits for it)."""
    cache: PrincipalCache | None = getattr(request.app.state, "principals", None)
    if token and cache is not None:
        hit = cache.get(token)
        if hit is not None:
            return hit
    return await run_read(
        request, load_principal, request.app.state.db, token, request.app.state.settings, cache
    )


PrincipalDep = Annotated[Principal, Depends(get_principal)]


def read_audit_values(
    request: Request,
    principal: Principal,
    action: str,
    resource_type: str = "",
    resource_id: int | str = "",
    *,
    detail: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The audit row of a read by ``principal`` (for :func:`write_read_audit`)."""
    return audit_values(
        action=action,
        user_id=principal.id,
        username=principal.username,
        role=principal.role,
        resource_type=resource_type,
        resource_id=resource_id,
        ip=client_ip(request),
        detail=detail,
    )


_AUDIT_UNAVAILABLE = "the audit log could not be written; try again"


def audit_failed(exc: BaseException) -> HTTPException:
    return HTTPException(
        status_code=status.HTTP_503_SERVICE_UNAVAILABLE,
        detail=_AUDIT_UNAVAILABLE,
        headers={"Retry-After": "1"},
    )


def write_read_audit(writer: AuditWriter, values: dict[str, Any]) -> None:
    """Audit a read outside the request's (read-only) transaction, group-committed by the
    database's :class:`~backend.db.audit_writer.AuditWriter`; returns once the row is
    committed. A failure is a 503: a read is never acknowledged without its row. Worker
    threads only."""
    try:
        writer.write(values)
    except Exception as exc:
        raise audit_failed(exc) from exc


async def await_read_audit(pending: Future[None]) -> None:
    """Wait (on the event loop, holding no worker thread) for a row submitted with
    ``AuditWriter.submit``; a failure is a 503 as in :func:`write_read_audit`."""
    try:
        await asyncio.wrap_future(pending)
    except Exception as exc:
        raise audit_failed(exc) from exc


async def audit_read(
    request: Request,
    principal: Principal,
    action: str,
    resource_type: str = "",
    resource_id: int | str = "",
    *,
    detail: dict[str, Any] | None = None,
) -> None:
    """Audit a read from an async route; returns once the row is committed (503 if not)."""
    values = read_audit_values(
        request, principal, action, resource_type, resource_id, detail=detail
    )
    writer = request.app.state.db.audit_writer
    await await_read_audit(await run_read(request, writer.submit, values))


def audit(
    db: Session,
    request: Request | None,
    user: User | None,
    action: str,
    resource_type: str = "",
    resource_id: int | str = "",
    *,
    outcome: str = "success",
    detail: dict[str, Any] | None = None,
    username: str = "",
) -> None:
    """Append an audit row to this request's transaction."""
    crud.add_audit(
        db,
        action=action,
        user=user,
        username=username,
        resource_type=resource_type,
        resource_id=resource_id,
        outcome=outcome,
        ip=client_ip(request) if request is not None else "",
        detail=detail,
    )


def deny(
    db: Session,
    request: Request,
    user: User | None,
    action: str,
    resource_type: str,
    resource_id: int | str,
    status_code: int,
    message: str,
) -> HTTPException:
    """Record a refused access (committed now, the request then rolls back) and return the
    HTTPException to raise."""
    db.rollback()
    audit(
        db,
        request,
        user,
        action,
        resource_type,
        resource_id,
        outcome="denied",
        detail={"status": status_code},
    )
    db.commit()
    return HTTPException(status_code=status_code, detail=message)


def require_roles(*roles: str) -> Callable[..., User]:
    """A dependency that lets only ``roles`` through (403 and an audit row otherwise)."""

    def check(request: Request, db: SessionDep, user: CurrentUser) -> User:
        if user.role not in roles:
            route = request.scope.get("route")
            path = str(getattr(route, "path", request.url.path))
            raise deny(
                db,
                request,
                user,
                "forbidden",
                "endpoint",
                f"{request.method} {path}",
                status.HTTP_403_FORBIDDEN,
                f"role {user.role!r} may not do this (needs {' or '.join(roles)})",
            )
        return user

    return check


Clinician = Annotated[User, Depends(require_roles("therapist", "admin"))]
Admin = Annotated[User, Depends(require_roles("admin"))]

PatientIdPath = Annotated[int, Path(ge=1, le=INT32_MAX, description="patient id")]
PlanIdPath = Annotated[int, Path(ge=1, le=INT32_MAX, description="plan id")]
SessionIdPath = Annotated[int, Path(ge=1, le=INT32_MAX, description="session id")]


def _get_or_deny(
    db: Session,
    user: User,
    request: Request | None,
    kind: str,
    object_id: int,
    fetch: Callable[[], _Row],
) -> _Row:
    """The record if ``user`` may see it; 404 (never 403: existence is not revealed)."""
    try:
        return fetch()
    except LookupError as exc:
        if request is None:
            raise HTTPException(status_code=404, detail=str(exc)) from exc
        raise deny(db, request, user, "read", kind, object_id, 404, str(exc)) from exc


def get_patient_for_user(
    db: Session, user: User, patient_id: int, request: Request | None = None
) -> Patient:
    return _get_or_deny(
        db,
        user,
        request,
        "patient",
        patient_id,
        lambda: crud.get_patient(db, user=user, patient_id=patient_id),
    )


def get_plan_for_user(
    db: Session, user: User, plan_id: int, request: Request | None = None
) -> TherapyPlan:
    return _get_or_deny(
        db, user, request, "plan", plan_id, lambda: crud.get_plan(db, user=user, plan_id=plan_id)
    )


def get_session_for_user(
    db: Session, user: User, session_id: int, request: Request | None = None
) -> TherapySession:
    return _get_or_deny(
        db,
        user,
        request,
        "session",
        session_id,
        lambda: crud.get_session(db, user=user, session_id=session_id),
    )
