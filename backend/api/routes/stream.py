"""WebSocket /sessions/{id}/stream: live decimated telemetry for the dashboard's charts.

Browsers cannot set headers on a WebSocket, so the bearer token comes as ``?token=`` or as the
first text message ``{"token": "..."}``. The socket is accepted, then closed with 4401 (not
authenticated), 4403 (role), 4404 (no such session / not yours) or 4410 (not live: over, or not
started within 30 min) before any telemetry is sent. A stream opened before the session starts
stays open and carries its data from the first moment it runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from typing import Any

from fastapi import APIRouter, HTTPException, WebSocket, WebSocketDisconnect
from starlette.concurrency import run_in_threadpool

from backend.api.deps import (
    DatabaseDep,
    OptionalRunnerDep,
    SettingsDep,
    StreamHubDep,
    authenticate_token,
    get_session_for_user,
)
from backend.config import Settings
from backend.db.engine import Database
from backend.schemas.common import INT32_MAX
from backend.services.streaming import pump

router = APIRouter(tags=["stream"])

FIRST_MESSAGE_TIMEOUT_S = 5.0
CLOSE_UNAUTHENTICATED = 4401
CLOSE_FORBIDDEN = 4403
CLOSE_NOT_FOUND = 4404
CLOSE_NOT_LIVE = 4410
STREAM_ROLES = ("therapist", "admin", "researcher")


def check_access(
    database: Database, settings: Settings, token: str | None, session_id: int
) -> int | None:
    """None when the token's user may watch the session, else the close code."""
    with database.session() as db:
        try:
            user = authenticate_token(db, token, settings)
        except HTTPException:
            return CLOSE_UNAUTHENTICATED
        if user.role not in STREAM_ROLES:
            return CLOSE_FORBIDDEN
        try:
            get_session_for_user(db, user, session_id)
        except HTTPException:
            return CLOSE_NOT_FOUND
    return None


async def _first_message_token(websocket: WebSocket) -> str | None:
    try:
        text = await asyncio.wait_for(websocket.receive_text(), FIRST_MESSAGE_TIMEOUT_S)
    except (TimeoutError, WebSocketDisconnect, KeyError, RuntimeError):
        return None
    if len(text) > 8192:
        return None
    try:
        msg = json.loads(text)
    except ValueError:
        return None
    token = msg.get("token") if isinstance(msg, dict) else None
    return token if isinstance(token, str) else None


@router.websocket("/sessions/{session_id}/stream")
async def stream(
    websocket: WebSocket,
    session_id: int,
    database: DatabaseDep,
    settings: SettingsDep,
    hub: StreamHubDep,
    runner: OptionalRunnerDep,
    token: str | None = None,
) -> None:
    await websocket.accept()
    if not 1 <= session_id <= INT32_MAX:
        await websocket.close(CLOSE_NOT_FOUND, "no such session")
        return
    if token is None:
        token = await _first_message_token(websocket)
    code = await run_in_threadpool(check_access, database, settings, token, session_id)
    if code is not None:
        reason = {
            CLOSE_UNAUTHENTICATED: "not authenticated: pass ?token=<bearer token>",
            CLOSE_FORBIDDEN: "your role may not watch sessions",
            CLOSE_NOT_FOUND: "no such session",
        }[code]
        await websocket.close(code, reason)
        return
    # Incoming messages are not used; read them so a close from the browser is noticed.
    reader = asyncio.create_task(_drain(websocket))
    # (a server without a session runner never runs a session: nothing to wait for)
    wait_s = WAIT_FOR_START_S if runner is not None else 0.0
    connected = await _connect_when_live(hub, database, session_id, reader, wait_s)
    if connected is None:
        reader.cancel()
        with contextlib.suppress(Exception):
            await websocket.close(CLOSE_NOT_LIVE, "session is not live")
        return
    client, header = connected
    try:
        await websocket.send_text(header)
        sender = asyncio.create_task(pump(client, websocket.send_bytes, websocket.send_text))
        done, pending = await asyncio.wait({reader, sender}, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
        for task in pending:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        if sender in done and sender.exception() is None:
            # The stream ended (session over, or dropped for a test): close cleanly.
            with contextlib.suppress(Exception):
                await websocket.close(1000, "stream ended")
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.disconnect(session_id, client)


#: A page opened before Start keeps its stream open this long, waiting for the session to run:
#: its first data then comes the moment the session's loop has it, with no reconnect.
WAIT_FOR_START_S = 1800.0
LIVE_POLL_S = 0.05  # how often a waiting stream looks for the session in the runner
STATUS_POLL_S = 1.0  # how often it reads the session's status (scheduled, or over)
#: A session the records call running or paused but the runner does not know yet: the moment
#: between the start's commit and the runner's start (longer means it is not running).
START_GRACE_S = 2.0


def _session_status(database: Database, session_id: int) -> str | None:
    from backend.db.models import TherapySession

    with database.session() as db:
        row = db.get(TherapySession, session_id)
        return None if row is None else str(row.status)


async def _connect_when_live(
    hub: Any, database: Database, session_id: int, reader: asyncio.Task[None], wait_s: float
) -> tuple[Any, str] | None:
    """The hub's client for the session as soon as it is live; None when it is over (or was
    not started within ``wait_s``, or the browser left while waiting)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + wait_s
    grace_until: float | None = None
    next_status = 0.0
    while not reader.done():
        try:
            connected: tuple[Any, str] = await hub.connect(session_id)
            return connected
        except KeyError:
            pass
        now = loop.time()
        if now >= deadline:
            return None
        if now >= next_status:
            status = await run_in_threadpool(_session_status, database, session_id)
            if status in ("running", "paused"):
                grace_until = grace_until or now + START_GRACE_S
            elif status != "scheduled":
                return None
            next_status = loop.time() + STATUS_POLL_S
        if grace_until is not None and now >= grace_until:
            return None
        await asyncio.sleep(LIVE_POLL_S)
    return None


async def _drain(websocket: WebSocket) -> None:
    with contextlib.suppress(WebSocketDisconnect, RuntimeError):
        while True:
            message = await websocket.receive()
            if message.get("type") == "websocket.disconnect":
                return
