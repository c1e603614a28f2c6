"""Serialised ``GET /patients`` pages, reused while the patients data version is unchanged.

Building a page (read session, statement, row processing, pydantic validation, JSON) is most
of the cost of the hot list. Between writes, every caller with the same view and the same
query gets the same bytes, so they are kept here keyed by ``(scope, query)`` and tagged with
the data version they were built from (``backend.db.data_version``: a counter the database
bumps in the same transaction as every patients/care_team change, also from other processes).

A cached page is served only if its version equals the version read *for this request*, after
it arrived: so a read never misses a write that committed before it was sent (any process).

* SQLite file: the version is one indexed read on a dedicated read-only connection, on the
  event loop itself (WAL readers take no lock; no thread hop), shared by the requests
  handled in the same turn of the loop (made after all of them arrived).
* PostgreSQL: one async connection per event loop; concurrent requests share a read, but
  only one that *started* after they arrived (the next one, if one is already in flight).

A page is stored only if the version was the same before and after it was built (a seqlock:
the page is then exactly that version's data). Authorization is in the key: a therapist's
pages are theirs alone; admins share one view; researchers share the de-identified view of
the day (``age_years`` depends on the date). The audit row is written for every request,
hit or miss; the cache saves only the building of the body.
"""

from __future__ import annotations

import asyncio
import logging
import sqlite3
import threading
from collections.abc import Awaitable, Callable, Hashable
from datetime import date
from typing import Any

from sqlalchemy import event
from sqlalchemy.engine import make_url

from backend.db.data_version import READ_SQL, read_version
from backend.db.engine import Database, is_sqlite_file

log = logging.getLogger(__name__)


class PageCache:
    """``key → (version, body, row count)``, bounded; only the newest version is kept."""

    def __init__(self, max_entries: int = 256, max_body_bytes: int = 1 << 20) -> None:
        self.max_entries = max_entries
        self.max_body_bytes = max_body_bytes
        self._version: int | None = None
        self._entries: dict[Hashable, tuple[bytes, int]] = {}
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key: Hashable, version: int) -> tuple[bytes, int] | None:
        with self._lock:
            hit = self._entries.get(key) if version == self._version else None
            if hit is None:
                self.misses += 1
            else:
                self.hits += 1
            return hit

    def put(self, key: Hashable, version: int, body: bytes, count: int) -> None:
        if len(body) > self.max_body_bytes:
            return
        with self._lock:
            if self._version is None or version > self._version:
                self._entries.clear()  # every older page is stale now
                self._version = version
            elif version < self._version:
                return  # built from older data than what is cached
            if key not in self._entries and len(self._entries) >= self.max_entries:
                del self._entries[next(iter(self._entries))]  # the oldest entry
            self._entries[key] = (body, count)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
            self._version = None


class SingleFlight:
    """One build per ``(key, version)`` at a time on an event loop; the others wait for it.

    After a write every request in flight misses at once; without this each would build the
    same page (32 builds of ~3 ms on a loaded core: a 100-250 ms stall after every write).
    Sharing is correct: a request that read version V (after it arrived) may be given the
    page of a build begun by a request that also read V; that page is V's data or newer,
    since no write committed between the two version reads (the counter did not move)."""

    def __init__(self) -> None:
        self._loop: asyncio.AbstractEventLoop | None = None
        self._flights: dict[Hashable, asyncio.Future[Any]] = {}
        self.shared = 0  # requests served by another's build (for tests)

    async def run(self, key: Hashable, build: Callable[[], Awaitable[Any]]) -> Any:
        loop = asyncio.get_running_loop()
        if self._loop is not loop:  # a new event loop (test clients): nothing in flight
            self._loop, self._flights = loop, {}
        pending = self._flights.get(key)
        if pending is not None:
            try:
                result = await asyncio.shield(pending)
            except asyncio.CancelledError:
                if not pending.cancelled():
                    raise  # this request was cancelled, not the build
            else:
                self.shared += 1
                return result
            return await build()  # the leader was cancelled: build for ourselves
        fut: asyncio.Future[Any] = loop.create_future()
        fut.add_done_callback(_retrieve)
        self._flights[key] = fut
        try:
            result = await build()
        except Exception as exc:
            fut.set_exception(exc)
            raise
        except BaseException:
            fut.cancel()
            raise
        finally:
            if self._flights.get(key) is fut:
                del self._flights[key]
        fut.set_result(result)
        return result


def _retrieve(fut: asyncio.Future[Any]) -> None:
    """Mark a flight's exception as seen (its waiters, if any, raise it themselves)."""
    if not fut.cancelled():
        fut.exception()


def view_scope(role: str, user_id: int, today: date | None = None) -> Hashable:
    """Who sees the same page: a therapist alone (their care team), all admins, all
    researchers on one day (de-identified, ages as of today)."""
    if role == "therapist":
        return ("care-team", user_id)
    if role == "researcher":
        return ("deidentified", (today or date.today()).toordinal())
    return ("all", role)


class VersionSource:
    """Reads the patients data version; None when it cannot (then the cache is bypassed)."""

    async def current(self) -> int | None:  # pragma: no cover - interface
        raise NotImplementedError

    def read_sync(self) -> int | None:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        """Drop connections (the next read opens new ones)."""


class SqliteVersion(VersionSource):
    """A dedicated ``query_only`` connection; the read runs inline (it never waits for a
    writer in WAL mode), serialised by a lock so any thread may use it."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._conn: sqlite3.Connection | None = None
        self._lock = threading.Lock()
        self._waiting: dict[asyncio.AbstractEventLoop, list[asyncio.Future[int | None]]] = {}
        self.reads = 0  # statements run for requests (for tests: shared under load)

    def _read(self) -> int | None:
        with self._lock:
            try:
                if self._conn is None:
                    conn = sqlite3.connect(
                        self.path, timeout=0.5, isolation_level=None, check_same_thread=False
                    )
                    conn.execute("PRAGMA query_only=ON")
                    self._conn = conn
                rows = self._conn.execute(READ_SQL).fetchall()  # to the end: no read left open
            except sqlite3.Error:
                log.warning("data version: SQLite read failed; page cache bypassed", exc_info=True)
                self._close_locked()
                return None
        return int(rows[0][0]) if rows else None

    async def current(self) -> int | None:
        # Requests handled in the same turn of the event loop share one read, made after
        # all of them arrived (a callback queued behind them): under load one statement
        # serves several requests; alone, a request still gets its own read.
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[int | None] = loop.create_future()
        waiting = self._waiting.get(loop)
        if waiting is None:
            waiting = self._waiting[loop] = []
            loop.call_soon(self._read_for, loop)
        waiting.append(fut)
        return await fut

    def _read_for(self, loop: asyncio.AbstractEventLoop) -> None:
        waiting = self._waiting.pop(loop, [])
        value = self._read()
        self.reads += 1
        for fut in waiting:
            if not fut.done():
                fut.set_result(value)

    def read_sync(self) -> int | None:
        return self._read()

    def _close_locked(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def close(self) -> None:
        with self._lock:
            self._close_locked()


class _LoopState:
    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.conn: Any = None  # psycopg.AsyncConnection
        self.running = False
        self.waiting: list[asyncio.Future[int | None]] = []


class PostgresVersion(VersionSource):
    """One async connection (autocommit) per event loop; reads coalesced: a request waits
    for a read that is sent after it arrived, and every request waiting then shares it."""

    def __init__(self, database: Database) -> None:
        self.database = database
        url = make_url(database.url).set(drivername="postgresql")
        self.conninfo = url.render_as_string(hide_password=False)
        self._state: _LoopState | None = None
        self._lock = threading.Lock()
        self.reads = 0  # statements sent (for tests: fewer than requests under load)

    async def current(self) -> int | None:
        loop = asyncio.get_running_loop()
        with self._lock:
            st = self._state
            if st is None or st.loop is not loop:  # a test client may start new loops
                if st is not None:
                    _finish(st.conn)
                st = self._state = _LoopState(loop)
        fut: asyncio.Future[int | None] = loop.create_future()
        st.waiting.append(fut)
        if not st.running:
            st.running = True
            loop.create_task(self._serve(st))
        return await fut

    async def _serve(self, st: _LoopState) -> None:
        try:
            while st.waiting:
                batch, st.waiting = st.waiting, []  # later arrivals wait for the next read
                value = await self._query(st)
                for fut in batch:
                    if not fut.done():
                        fut.set_result(value)
        finally:
            st.running = False
            for fut in st.waiting:  # only if cancelled mid-way: never leave a waiter hanging
                if not fut.done():
                    fut.set_result(None)
            st.waiting = []

    async def _query(self, st: _LoopState) -> int | None:
        import psycopg

        try:
            if st.conn is None or st.conn.closed:
                st.conn = await psycopg.AsyncConnection.connect(self.conninfo, autocommit=True)
            cur = await st.conn.execute(READ_SQL)
            row = await cur.fetchone()
            self.reads += 1
        except Exception:
            log.warning("data version: PostgreSQL read failed; page cache bypassed", exc_info=True)
            _finish(st.conn)
            st.conn = None
            return None
        return None if row is None else int(row[0])

    def read_sync(self) -> int | None:
        try:
            with self.database.read_session() as db:
                return read_version(db)
        except Exception:
            log.warning("data version: read failed; page cache bypassed", exc_info=True)
            return None

    def close(self) -> None:
        with self._lock:
            st, self._state = self._state, None
        if st is not None:
            _finish(st.conn)


def _finish(conn: Any) -> None:
    """Close a psycopg async connection from any thread (no await: libpq's finish)."""
    if conn is not None and not conn.closed:
        conn.pgconn.finish()


def version_source(database: Database) -> VersionSource | None:
    """The version reader for ``database`` (one per Database; closed with its engine), or
    None where the cache is not used (SQLite in memory: one shared connection)."""
    existing: VersionSource | None = getattr(database, "_exo_version_source", None)
    if existing is not None:
        return existing
    source: VersionSource | None
    if database.is_postgresql:
        source = PostgresVersion(database)
    elif is_sqlite_file(database.url):
        path = make_url(database.url).database
        assert path is not None
        source = SqliteVersion(path)
    else:
        return None
    database._exo_version_source = source  # type: ignore[attr-defined]
    event.listen(database.engine, "engine_disposed", lambda _engine: source.close())
    return source


def page_and_version(build: Any, source: VersionSource) -> tuple[bytes, int, int | None]:
    """``build() -> (body, count)`` between two version reads (worker thread): the version
    the page is exactly the data of, or None if a write committed meanwhile (don't cache)."""
    before = source.read_sync()
    body, count = build()
    after = source.read_sync() if before is not None else None
    return body, count, before if before is not None and before == after else None
