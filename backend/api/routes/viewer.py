"""The live 3D view: an authenticated reverse proxy (HTTP + WebSocket) to the session's viser
server, which listens on 127.0.0.1 only.

``POST /sessions/{id}/viewer`` (bearer token, object-level check) starts the view if needed and
sets a short-lived signed HttpOnly cookie scoped to ``/api/v1/sessions/{id}/viewer``; the
dashboard then loads ``/api/v1/sessions/{id}/viewer/`` in an iframe. viser's client opens its
WebSocket at the page's own URL (``.../viewer``), which this module proxies too. Every proxied
request checks the cookie: without it, 401 (HTTP) or close 4401 before the handshake (WS).
"""

from __future__ import annotations

import asyncio
import contextlib
from datetime import UTC, datetime, timedelta

import httpx
import jwt
import websockets
from fastapi import APIRouter, HTTPException, Request, Response, WebSocket, WebSocketDisconnect
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from backend.api.deps import (
    API_PREFIX,
    CurrentUser,
    OptionalRunnerDep,
    SessionDep,
    SessionIdPath,
    SettingsDep,
    ViewerDep,
    audit,
    get_session_for_user,
)
from backend.api.errors import error_responses
from backend.db.models import Patient
from backend.services.viewer import ViewerManager

router = APIRouter(tags=["viewer"])

VIEWER_COOKIE = "exo_viewer"
VIEWER_TOKEN_S = 600
CLOSE_UNAUTHENTICATED = 4401


class ViewerOut(BaseModel):
    url: str
    expires_in_s: int
    port_is_loopback: bool = True


def viewer_path(session_id: int) -> str:
    return f"{API_PREFIX}/sessions/{session_id}/viewer"


def make_viewer_token(*, user_id: int, session_id: int, secret: str, ttl_s: int) -> str:
    now = datetime.now(UTC)
    claims = {
        "sub": str(user_id),
        "sid": session_id,
        "typ": "viewer",
        "iat": now,
        "exp": now + timedelta(seconds=ttl_s),
    }
    return jwt.encode(claims, secret, algorithm="HS256")


def check_viewer_token(token: str | None, *, session_id: int, secret: str) -> bool:
    """True when ``token`` is our unexpired viewer token for exactly this session."""
    if not token or len(token) > 4096:
        return False
    try:
        claims = jwt.decode(
            token, secret, algorithms=["HS256"], options={"require": ["exp", "sub", "sid"]}
        )
    except jwt.PyJWTError:
        return False
    return claims.get("typ") == "viewer" and claims.get("sid") == session_id


@router.post(
    "/sessions/{session_id}/viewer",
    response_model=ViewerOut,
    responses=error_responses(401, 404, 409),
)
def open_viewer(
    session_id: SessionIdPath,
    request: Request,
    response: Response,
    db: SessionDep,
    user: CurrentUser,
    settings: SettingsDep,
    runner: OptionalRunnerDep,
    viewers: ViewerDep,
) -> ViewerOut:
    """Start (or reuse) the session's 3D view and authorise this browser to load it."""
    row = get_session_for_user(db, user, session_id, request)
    if runner is None or row.status not in ("running", "paused"):
        raise HTTPException(409, f"session {session_id} is not live (status {row.status})")
    patient = db.get(Patient, row.patient_id)
    height_m = float(patient.height_m) if patient is not None else 1.70
    try:
        viewers.ensure(
            session_id,
            lambda: runner.subscribe(session_id, max_queue=8),  # type: ignore[attr-defined]
            device=row.device,
            height_m=min(max(height_m, 0.5), 2.5),
            mass_kg=float(patient.mass_kg) if patient is not None else 70.0,
            affected_side=patient.affected_side if patient is not None else "right",
            label=f"Session {session_id}",
        )
    except KeyError as exc:
        raise HTTPException(409, f"session {session_id} is not live") from exc
    except (RuntimeError, ValueError) as exc:
        raise HTTPException(409, f"3D view unavailable: {exc}") from exc
    token = make_viewer_token(
        user_id=user.id,
        session_id=session_id,
        secret=settings.secret,
        ttl_s=VIEWER_TOKEN_S,
    )
    response.set_cookie(
        VIEWER_COOKIE,
        token,
        max_age=VIEWER_TOKEN_S,
        path=viewer_path(session_id),
        httponly=True,
        samesite="strict",
        secure=request.url.scheme == "https",
    )
    audit(db, request, user, "viewer_open", "session", session_id)
    return ViewerOut(url=viewer_path(session_id) + "/", expires_in_s=VIEWER_TOKEN_S)


def _upstream_port(viewers: ViewerManager, session_id: int) -> int | None:
    viewer = viewers.get(session_id)
    return None if viewer is None else viewer.port


_HOP_HEADERS = {"content-length", "transfer-encoding", "connection", "content-encoding"}


@router.get("/sessions/{session_id}/viewer/{path:path}", include_in_schema=False)
async def proxy_http(
    session_id: int, path: str, request: Request, settings: SettingsDep, viewers: ViewerDep
) -> Response:
    if not check_viewer_token(
        request.cookies.get(VIEWER_COOKIE), session_id=session_id, secret=settings.secret
    ):
        raise HTTPException(401, "not authorised for this 3D view: open it from the dashboard")
    port = _upstream_port(viewers, session_id)
    if port is None:
        raise HTTPException(404, "no live 3D view for this session")
    async with httpx.AsyncClient(timeout=10.0) as client:
        upstream = await client.get(
            f"http://127.0.0.1:{port}/{path}",
            params=request.query_params,
            headers={"Accept-Encoding": "identity"},
        )
    headers = {k: v for k, v in upstream.headers.items() if k.lower() not in _HOP_HEADERS}
    headers["Cache-Control"] = "no-store"
    return Response(upstream.content, status_code=upstream.status_code, headers=headers)


@router.websocket("/sessions/{session_id}/viewer")
async def proxy_ws(
    websocket: WebSocket, session_id: int, settings: SettingsDep, viewers: ViewerDep
) -> None:
    if not check_viewer_token(
        websocket.cookies.get(VIEWER_COOKIE), session_id=session_id, secret=settings.secret
    ):
        await websocket.close(CLOSE_UNAUTHENTICATED, "not authorised for this 3D view")
        return
    port = await run_in_threadpool(_upstream_port, viewers, session_id)
    if port is None:
        await websocket.close(4404, "no live 3D view for this session")
        return
    protocols = [
        p.strip()
        for p in websocket.headers.get("sec-websocket-protocol", "").split(",")
        if p.strip()
    ]
    try:
        upstream = await websockets.connect(
            f"ws://127.0.0.1:{port}/",
            subprotocols=[websockets.Subprotocol(p) for p in protocols] or None,
            max_size=50 * 1024 * 1024,
            compression=None,
            open_timeout=5.0,
        )
    except (OSError, websockets.WebSocketException, TimeoutError):
        await websocket.close(1011, "3D view unavailable")
        return
    await websocket.accept(subprotocol=upstream.subprotocol)

    async def browser_to_viewer() -> None:
        while True:
            msg = await websocket.receive()
            if msg["type"] == "websocket.disconnect":
                return
            data = msg.get("bytes")
            await upstream.send(data if data is not None else msg.get("text", ""))

    async def viewer_to_browser() -> None:
        async for data in upstream:
            if isinstance(data, bytes):
                await websocket.send_bytes(data)
            else:
                await websocket.send_text(data)

    tasks = [asyncio.create_task(browser_to_viewer()), asyncio.create_task(viewer_to_browser())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        await upstream.close()
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            await websocket.close()
