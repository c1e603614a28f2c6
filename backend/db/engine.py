"""Engine and sessions. SQLite: WAL, foreign keys on, writers take the lock up front."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import StaticPool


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

    def dispose(self) -> None:
        self.engine.dispose()
