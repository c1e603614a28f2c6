"""The API's :class:`backend.services.SessionSink`: what the runner reports becomes rows."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

from backend.db import crud
from backend.db.engine import Database
from backend.services import FinishStatus

log = logging.getLogger(__name__)

#: Event kinds that are e-stops (recorded in the audit log as well as the session).
ESTOP_KINDS: frozenset[str] = frozenset({"estop", "estop_applied"})
#: The runner's word that the device made itself safe (a fault, the watchdog, a planned or
#: commanded e-stop): the session is ``estopped`` from that moment, not when its hold ends.
SAFETY_STOP_KIND = "safety_stop"


def _jsonable(value: Any) -> Any:
    """Plain JSON data (numpy scalars and arrays from the worker become floats/lists)."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return _jsonable(value.tolist())
    if isinstance(value, float) and value != value:
        return None  # NaN is not JSON
    if isinstance(value, float) and abs(value) == float("inf"):
        return None
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)


class DbSessionSink:
    """Writes events, the final status, summary and report of sessions to the database."""

    def __init__(self, database: Database) -> None:
        self.database = database

    def on_event(
        self, session_id: int, kind: str, t_s: float | None, data: Mapping[str, Any]
    ) -> None:
        try:
            with self.database.session() as db:
                crud.add_event(
                    db, session_id=session_id, kind=kind, t_s=t_s, data=_jsonable(dict(data))
                )
                if kind == SAFETY_STOP_KIND:
                    crud.settle_safety_stop(db, session_id=session_id)
                if kind in ESTOP_KINDS or (kind == "fault"):
                    crud.add_audit(
                        db,
                        action="estop" if kind in ESTOP_KINDS else "fault",
                        username="runner",
                        resource_type="session",
                        resource_id=session_id,
                        detail={"kind": kind, "t_s": t_s, **_jsonable(dict(data))},
                    )
        except Exception:
            log.exception("session %s: could not record event %s", session_id, kind)

    def on_finished(
        self,
        session_id: int,
        status: FinishStatus,
        report: Mapping[str, Any] | None,
        summary: Mapping[str, Any],
    ) -> None:
        try:
            with self.database.session() as db:
                crud.finish_session(
                    db,
                    session_id=session_id,
                    status=status,
                    report=_jsonable(dict(report)) if report is not None else None,
                    summary=_jsonable(dict(summary)),
                )
        except Exception:
            log.exception("session %s: could not record the end (%s)", session_id, status)
