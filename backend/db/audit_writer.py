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

import asyncio
import contextlib
import logging
import threading
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from sqlalchemy import Table, event, insert
from sqlalchemy.engine import make_url

from backend.db.base import utcnow
from backend.db.engine import Database
from backend.db.models import AuditLog

log = logging.getLogger(__name__)

_AUDIT_TABLE: Table = AuditLog.__table__  # type: ignore[assignment]
#: Rows per transaction at most (a burst larger than this is split).
MAX_BATCH = 500

#: Commits for rows submitted from an event loop (:meth:`AuditWriter.submit_async`): shared by
#: every writer; a thread only while a batch is being committed.
_LEADERS = ThreadPoolExecutor(max_workers=4, thread_name_prefix="audit-commit")

_Waiter = Future[None] | tuple[asyncio.AbstractEventLoop, "asyncio.Future[None]"]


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
        self._queue: list[tuple[dict[str, Any], _Waiter]] = []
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

    def submit_async(self, values: dict[str, Any]) -> asyncio.Future[None]:
        """:meth:`submit` for a caller on an event loop: the loop never runs a commit and no
        request hops to a thread; if no commit is under way one is started on a commit
        thread. The asyncio future is done once the row is committed (or failed); all the
        loop's futures of a batch are settled in one call from the committing thread."""
        if self.database.is_postgresql:
            return self._pg_async().submit(values)
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[None] = loop.create_future()
        with self._lock:
            self._queue.append((values, (loop, fut)))
            lead = not self._leading
            self._leading = True
        if lead:
            _LEADERS.submit(self._lead)
        return fut

    def _pg_async(self) -> _AsyncPgBatches:
        batches = self.__dict__.get("_pg_batches")
        if batches is None:
            batches = self.__dict__["_pg_batches"] = _AsyncPgBatches(self)
            event.listen(self.database.engine, "engine_disposed", lambda _e: batches.close())
        return batches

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
                _settle(batch, exc)
                continue
            self.batches += 1
            self.rows += len(batch)
            _settle(batch, None)


def _settle(batch: list[tuple[dict[str, Any], _Waiter]], exc: BaseException | None) -> None:
    """Complete the waiters of a batch: thread futures directly, each event loop's futures
    in one thread-safe call (one wake-up of the loop per batch, not per row)."""
    per_loop: dict[asyncio.AbstractEventLoop, list[asyncio.Future[None]]] = {}
    for _, waiter in batch:
        if isinstance(waiter, Future):
            if exc is None:
                waiter.set_result(None)
            else:
                waiter.set_exception(exc)
        else:
            per_loop.setdefault(waiter[0], []).append(waiter[1])
    for loop, futures in per_loop.items():
        with contextlib.suppress(RuntimeError):  # a closed loop: nobody waits any more
            loop.call_soon_threadsafe(_resolve, futures, exc)


def _resolve(futures: list[asyncio.Future[None]], exc: BaseException | None) -> None:
    for fut in futures:
        if fut.done():  # the request was cancelled (client gone)
            continue
        if exc is None:
            fut.set_result(None)
        else:
            fut.set_exception(exc)


_COLUMNS = ("at", "user_id", "username", "role", "action", "resource_type", "resource_id",
            "outcome", "ip", "detail")  # fmt: skip


def pg_insert_sql(n_rows: int) -> str:
    """One multi-row INSERT of ``n_rows`` audit rows (psycopg placeholders)."""
    row = "(" + ",".join(["%s"] * len(_COLUMNS)) + ")"
    return f"INSERT INTO audit_log ({','.join(_COLUMNS)}) VALUES " + ",".join([row] * n_rows)


class _AsyncPgBatches:
    """PostgreSQL, rows submitted from an event loop: group commit *on* that loop.

    A thread committing for the loop contends for the GIL with it: each of its wake-ups
    (send, result, commit, fsync) can wait a switch interval (5 ms) behind a busy loop, which
    made a batch take ~10 ms for a 4 ms commit. Here one async connection (autocommit) sends
    each batch as a single INSERT statement, which PostgreSQL commits before it answers
    (synchronous_commit: the WAL is flushed): one round trip per batch, no thread. Rows that
    arrive while a batch is in flight go in the next one."""

    def __init__(self, writer: AuditWriter) -> None:
        self.writer = writer
        url = make_url(writer.database.url).set(drivername="postgresql")
        self.conninfo = url.render_as_string(hide_password=False)
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._conn: Any = None
        self._queue: list[tuple[dict[str, Any], asyncio.Future[None]]] = []
        self._running = False

    def submit(self, values: dict[str, Any]) -> asyncio.Future[None]:
        loop = asyncio.get_running_loop()
        with self._lock:
            if self._loop is not loop:  # a new event loop (test clients): a new connection
                _finish(self._conn)
                self._loop, self._conn, self._queue, self._running = loop, None, [], False
        fut: asyncio.Future[None] = loop.create_future()
        self._queue.append((values, fut))
        if not self._running:
            self._running = True
            loop.create_task(self._serve())
        return fut

    async def _serve(self) -> None:
        try:
            while self._queue:
                batch = self._queue[: self.writer.max_batch]
                del self._queue[: self.writer.max_batch]
                try:
                    await self._insert([values for values, _ in batch])
                except Exception as exc:  # every waiter learns that its row is not written
                    log.exception("audit: a batch of %d rows failed", len(batch))
                    _finish(self._conn)
                    self._conn = None
                    _resolve([fut for _, fut in batch], exc)
                    continue
                except BaseException:  # cancelled (loop shutting down): nobody is answered
                    for _, fut in batch:
                        fut.cancel()
                    raise
                self.writer.batches += 1
                self.writer.rows += len(batch)
                _resolve([fut for _, fut in batch], None)
        finally:
            self._running = False

    async def _insert(self, rows: list[dict[str, Any]]) -> None:
        import psycopg
        from psycopg.types.json import Json

        if self._conn is None or self._conn.closed:
            self._conn = await psycopg.AsyncConnection.connect(self.conninfo, autocommit=True)
        params: list[Any] = []
        for row in rows:
            params.extend(row[c] for c in _COLUMNS[:-1])
            params.append(Json(row["detail"]))
        await self._conn.execute(pg_insert_sql(len(rows)), params, prepare=False)

    def close(self) -> None:
        with self._lock:
            conn, self._conn, self._loop = self._conn, None, None
        _finish(conn)


def _finish(conn: Any) -> None:
    """Close a psycopg async connection from any thread (libpq's finish; no await)."""
    if conn is not None and not conn.closed:
        conn.pgconn.finish()
