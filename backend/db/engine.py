"""Engine and sessions. SQLite: WAL, foreign keys on, writers take the lock up front.

``Database.session()`` is a read-write transaction (on SQLite: ``BEGIN IMMEDIATE`` behind the
in-process write gate). ``Database.read_session()`` is for reads: on a SQLite file it runs on
its own pool of ``query_only`` connections in autocommit mode (each statement reads the last
committed snapshot; WAL readers never wait for writers); on PostgreSQL it uses the same pool
and always rolls back, so nothing done in it is ever committed.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import StaticPool

if TYPE_CHECKING:
    from backend.db.audit_writer import AuditWriter


def normalise_url(url: str) -> str:
    """``postgresql://`` and ``postgres://`` mean psycopg 3 here."""
    for prefix in ("postgres://", "postgresql://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix) :]
    return url


def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
    # Let SQLAlchemy's "begin" event emit BEGIN itself (pysqlite's implicit BEGIN is deferred).
    dbapi_conn.isolation_level = None
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.close()


class _WriteGate:
    """One SQLite writer per process at a time, queued on a lock.

    Every API transaction writes (at least an audit row), so each takes SQLite's write lock at
    BEGIN (IMMEDIATE: a read→write upgrade never fails with SQLITE_BUSY). Left to SQLite alone,
    waiting writers poll with sleeps of up to 100 ms (its busy handler) and latency goes
    bimodal under load; queuing them here first hands the lock over without the sleeps.
    Other processes still meet SQLite's busy timeout.
    """

    def __init__(self, timeout_s: float = 30.0) -> None:
        self.lock = threading.Lock()
        self.timeout_s = timeout_s

    def begin(self, conn: Any) -> None:
        if not self.lock.acquire(timeout=self.timeout_s):
            raise TimeoutError("database busy: no write slot within 30 s")
        conn.info["exo_gate"] = True
        try:
            conn.exec_driver_sql("BEGIN IMMEDIATE")
        except BaseException:
            self.end(conn)
            raise

    def end(self, conn: Any) -> None:
        if conn.info.pop("exo_gate", False):
            self.lock.release()


def _sqlite_read_only(dbapi_conn: Any, record: Any) -> None:
    _sqlite_pragmas(dbapi_conn, record)
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA query_only=ON")  # a write on a read session is an error, not a lock
    cur.close()


def is_sqlite_file(url: str) -> bool:
    parsed = make_url(normalise_url(url))
    return parsed.get_backend_name() == "sqlite" and parsed.database not in (None, "", ":memory:")


def make_read_engine(url: str, *, pool_size: int = 20, max_overflow: int = 40) -> Engine | None:
    """SQLite file: a second engine of read-only connections (no write gate); else None."""
    url = normalise_url(url)
    if not is_sqlite_file(url):
        return None
    engine = create_engine(
        url,
        connect_args={"check_same_thread": False, "timeout": 30},
        pool_size=pool_size,
        max_overflow=max_overflow,
    )
    # No BEGIN: each statement is its own snapshot (pysqlite in autocommit mode), which is
    # all a one-statement read needs and saves a BEGIN/ROLLBACK pair per request.
    event.listen(engine, "connect", _sqlite_read_only)
    return engine


def make_engine(url: str, *, pool_size: int = 20, max_overflow: int = 40) -> Engine:
    """An engine for ``url`` (SQLite file or PostgreSQL through psycopg 3)."""
    url = normalise_url(url)
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        database = parsed.database or ""
        connect_args = {"check_same_thread": False, "timeout": 30}
        if database and database != ":memory:":
            Path(database).parent.mkdir(parents=True, exist_ok=True)
            engine = create_engine(
                url, connect_args=connect_args, pool_size=pool_size, max_overflow=max_overflow
            )
        else:  # in memory: one shared connection, or every thread would see its own database
            engine = create_engine(url, connect_args=connect_args, poolclass=StaticPool)
        gate = _WriteGate()
        event.listen(engine, "connect", _sqlite_pragmas)
        event.listen(engine, "begin", gate.begin)
        event.listen(engine, "commit", gate.end)
        event.listen(engine, "rollback", gate.end)
        return engine
    return create_engine(url, pool_size=pool_size, max_overflow=max_overflow, pool_pre_ping=True)


class Database:
    """An engine plus its session factory; one per app."""

    def __init__(self, url: str) -> None:
        self.url = normalise_url(url)
        self.engine = make_engine(self.url)
        self.sessionmaker = sessionmaker(self.engine, expire_on_commit=False)
        self.read_engine = make_read_engine(self.url)
        self.read_sessionmaker = sessionmaker(
            self.read_engine or self.engine, expire_on_commit=False, autoflush=False
        )
        self.is_postgresql = self.engine.dialect.name == "postgresql"

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session whose transaction commits on success and rolls back on an exception."""
        with self.sessionmaker() as db:
            try:
                yield db
                db.commit()
            except BaseException:
                db.rollback()
                raise

    @functools.cached_property
    def audit_writer(self) -> AuditWriter:
        """Group commit of the audit rows of reads (one per database)."""
        from backend.db.audit_writer import AuditWriter

        return AuditWriter(self)

    @contextmanager
    def read_session(self) -> Iterator[Session]:
        """A session for reads, never committed (rolled back at the end).

        SQLite file: its own ``query_only`` connections, autocommit per statement, no write
        gate. PostgreSQL: the same pool, rolled back. SQLite in memory (one shared connection):
        a plain :meth:`session`. Use one statement where the snapshot matters."""
        if self.read_engine is None and not self.is_postgresql:
            with self.session() as db:
                yield db
            return
        with self.read_sessionmaker() as db:
            try:
                yield db
            finally:
                db.rollback()

    def dispose(self) -> None:
        self.engine.dispose()
        if self.read_engine is not None:
            self.read_engine.dispose()
