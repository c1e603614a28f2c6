"""Group commit for the audit rows of reads: many requests, one transaction, none lost.

A read (``GET /patients``) must leave an audit row, but it has nothing else to commit: giving
each read its own write transaction puts every read in the writers' queue (SQLite: one write
lock held for the whole request; PostgreSQL: one WAL flush per read). Here the rows of the
reads that arrive together are inserted in one transaction. :meth:`AuditWriter.write` returns
only once its row is committed and the API answers the read only after that, so an
acknowledged read always has its audit row on disk ("nothing acknowledged is ever lost"); if
the commit fails, ``write`` raises and the read fails (503), never silently succeeds.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from concurrent.futures import Future
from typing import Any

from sqlalchemy import Table, insert

from backend.db.base import utcnow
from backend.db.engine import Database
from backend.db.models import AuditLog

log = logging.getLogger(__name__)

_AUDIT_TABLE: Table = AuditLog.__table__  # type: ignore[assignment]
#: Rows per transaction at most (a burst larger than this is split).
MAX_BATCH = 500


def audit_values(
    *,
    action: str,
    user_id: int | None,
    username: str,
    role: str,
    resource_type: str = "",
    resource_id: int | str = "",
    outcome: str = "success",
    ip: str = "",
    detail: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """One audit_log row, cut to the column sizes like ``crud.add_audit``; stamped now."""
    return {
        "at": utcnow(),
        "user_id": user_id,
        "username": username[:64],
        "role": role,
        "action": action[:48],
        "resource_type": resource_type[:32],
        "resource_id": str(resource_id)[:64],
        "outcome": outcome[:16],
        "ip": ip[:64],
        "detail": dict(detail or {}),
    }


class AuditWriter:
    """Group commit of audit rows, leader/follower: no thread of its own (nothing to stop;
    every :meth:`write` has returned only after its commit).

    :meth:`write` queues the row; if no commit is under way the caller becomes the leader and
    commits everything queued (its own row and whatever arrives meanwhile, batch after batch);
    otherwise it waits for the leader's commit that holds its row. One caller alone commits
    its row directly (no hand-over to another thread); N concurrent callers share few commits.
    """

    def __init__(self, database: Database, *, max_batch: int = MAX_BATCH) -> None:
        self.database = database
        self.max_batch = max_batch
        self._lock = threading.Lock()
        self._queue: list[tuple[dict[str, Any], Future[None]]] = []
        self._leading = False
        self.batches = 0  # transactions committed (for tests and the benchmark)
        self.rows = 0

    def submit(self, values: dict[str, Any]) -> Future[None]:
        """Queue one row; the future is done once it is committed (or failed).

        If no commit is under way, this caller leads: it commits now (its row and all that
        queue up meanwhile) before returning, so its future is already done. Otherwise it
        returns at once and the leader's next commit completes the future."""
        fut: Future[None] = Future()
        with self._lock:
            self._queue.append((values, fut))
            lead = not self._leading
            self._leading = True
        if lead:
            self._lead()
        return fut

    def write(self, values: dict[str, Any], timeout_s: float = 60.0) -> None:
        """Queue one row and return once it is committed; raises what the commit raised."""
        self.submit(values).result(timeout_s)

    def _lead(self) -> None:
        while True:
            with self._lock:
                batch = self._queue[: self.max_batch]
                del self._queue[: self.max_batch]
                if not batch:
                    self._leading = False
                    return
            try:  # Core, not the ORM: one executemany in one transaction (the write gate's)
                with self.database.engine.begin() as conn:
                    conn.execute(insert(_AUDIT_TABLE), [values for values, _ in batch])
            except BaseException as exc:  # every waiter learns that its row is not written
                log.exception("audit: a batch of %d rows failed", len(batch))
                for _, fut in batch:
                    fut.set_exception(exc)
                continue
            self.batches += 1
            self.rows += len(batch)
            for _, fut in batch:
                fut.set_result(None)
