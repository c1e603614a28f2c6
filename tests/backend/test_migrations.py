"""Alembic migrations build exactly the ORM's schema, on SQLite and PostgreSQL, and go down
and up again."""

from __future__ import annotations

from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect

from backend.db.base import Base
from backend.db.engine import make_engine
from backend.db.migrate import alembic_config, upgrade


def test_migrated_schema_equals_the_orm_models(db_url: str) -> None:
    engine = make_engine(db_url)
    assert upgrade(engine) == "0002"
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True})
        diff = compare_metadata(ctx, Base.metadata)
    assert diff == [], diff
    engine.dispose()


def test_sqlite_pragmas_wal_and_foreign_keys(db_url: str) -> None:
    engine = make_engine(db_url)
    if engine.dialect.name != "sqlite":
        assert engine.dialect.driver == "psycopg"
        engine.dispose()
        return
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    engine.dispose()


def test_downgrade_to_base_and_upgrade_again(tmp_path: object) -> None:
    from pathlib import Path

    assert isinstance(tmp_path, Path)
    url = f"sqlite:///{tmp_path / 'm.db'}"
    engine = make_engine(url)
    upgrade(engine)
    cfg = alembic_config(url)
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.downgrade(cfg, "base")
    assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    assert upgrade(engine) == "0002"
    assert {"patients", "therapy_sessions", "audit_log"} <= set(inspect(engine).get_table_names())
    engine.dispose()
