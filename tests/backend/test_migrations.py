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
    assert upgrade(engine) == "0003"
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
    assert upgrade(engine) == "0003"
    assert {"patients", "therapy_sessions", "audit_log"} <= set(inspect(engine).get_table_names())
    engine.dispose()


def test_sessions_recorded_with_a_retired_spelling_are_rewritten(tmp_path: object) -> None:
    """A live change stored under a spelling the product now refuses (band_rad, stiffness …)
    gets its kept name and unit from the data migration, in the session row and its events."""
    import json
    import math
    from pathlib import Path
    from typing import Any

    from sqlalchemy import text

    assert isinstance(tmp_path, Path)
    url = f"sqlite:///{tmp_path / 'spell.db'}"
    engine = make_engine(url)
    cfg = alembic_config(url)
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "0002")
    old = {"guidance_pct": 50.0, "band_rad": math.radians(8.0), "stiffness": 12.0}

    def insert(conn: Any, table: str, values: dict[str, Any]) -> None:
        # the other NOT NULL columns get a placeholder of their type (the rows' only purpose
        # is to carry the parameters)
        for _cid, name, typ, notnull, default, pk in conn.exec_driver_sql(
            f"PRAGMA table_info({table})"
        ).all():
            if notnull and default is None and not pk and name not in values:
                t = str(typ).upper()
                values[name] = (
                    0
                    if ("INT" in t or "FLOAT" in t or "BOOL" in t)
                    else "2020-01-01"
                    if ("DATE" in t or "TIME" in t)
                    else "{}"
                    if "JSON" in t
                    else "x"
                )
        cols = ", ".join(values)
        marks = ", ".join(f":{k}" for k in values)
        conn.execute(text(f"INSERT INTO {table} ({cols}) VALUES ({marks})"), values)

    with engine.begin() as conn:
        insert(conn, "patients", {"id": 1, "mrn": "M1"})
        insert(
            conn,
            "therapy_sessions",
            {"id": 1, "patient_id": 1, "status": "completed", "parameters": json.dumps(old)},
        )
        insert(
            conn,
            "session_events",
            {
                "id": 1,
                "session_id": 1,
                "kind": "parameter_change",
                "data": json.dumps({"parameters": {"viscous_nm_s_per_rad": 9.0}}),
            },
        )
    assert upgrade(engine) == "0003"
    with engine.connect() as conn:
        params = json.loads(conn.execute(text("SELECT parameters FROM therapy_sessions")).scalar())
        data = json.loads(conn.execute(text("SELECT data FROM session_events")).scalar())
    assert params == {"guidance_pct": 50.0, "band_deg": 8.0, "stiffness_nm_per_rad": 12.0}
    assert data == {"parameters": {"resistance": 9.0}}
    engine.dispose()
