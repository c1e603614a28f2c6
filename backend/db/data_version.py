"""A data version for the patient lists: bumped by the database in every transaction that
changes ``patients`` or ``care_team``, readable in one indexed row.

Why: ``GET /patients`` serves a cached page (see ``backend.api.page_cache``) only while the
data it was built from is unchanged. In-process hooks cannot know that (another server
process, ``exo`` on the command line, a cascade from deleting a user, raw SQL), so the
database keeps the counter itself: triggers in migration ``0002`` add 1 to the ``patients``
row of ``data_versions`` in the same transaction as any insert, update or delete on either
table (and a TRUNCATE on PostgreSQL). The bump commits atomically with the change, so a
reader that sees version N sees exactly the data of version N.

PostgreSQL: the row trigger is a deferred constraint trigger (it runs at COMMIT), so a writer
takes the counter row's lock last, just before committing: writers queue on it briefly but
can never deadlock on it (a writer holding the counter holds no lock it still has to wait
for). SQLite: writers are serialised by the database lock anyway; a plain AFTER trigger.
"""

from __future__ import annotations

from sqlalchemy import BigInteger, Column, String, Table, select
from sqlalchemy.orm import Session

from backend.db.base import Base

#: The counter's row for the patient lists (patients + care_team).
PATIENTS = "patients"

data_versions = Table(
    "data_versions",
    Base.metadata,
    Column("name", String(32), primary_key=True),
    Column("version", BigInteger, nullable=False),
)

#: Tables whose changes bump the ``patients`` version.
WATCHED_TABLES: tuple[str, ...] = ("patients", "care_team")

_BUMP = "UPDATE data_versions SET version = version + 1 WHERE name = 'patients'"
PG_FUNCTION = "exo_bump_patients_data_version"


def sqlite_trigger_ddl() -> list[str]:
    return [
        f"CREATE TRIGGER dv_{table}_{op.lower()} AFTER {op} ON {table} "
        f"FOR EACH ROW BEGIN {_BUMP}; END"
        for table in WATCHED_TABLES
        for op in ("INSERT", "UPDATE", "DELETE")
    ]


def sqlite_drop_ddl() -> list[str]:
    return [
        f"DROP TRIGGER IF EXISTS dv_{table}_{op.lower()}"
        for table in WATCHED_TABLES
        for op in ("INSERT", "UPDATE", "DELETE")
    ]


def postgresql_trigger_ddl() -> list[str]:
    out = [
        f"CREATE FUNCTION {PG_FUNCTION}() RETURNS trigger LANGUAGE plpgsql AS $$ "
        f"BEGIN {_BUMP}; RETURN NULL; END $$"
    ]
    for table in WATCHED_TABLES:
        out.append(
            f"CREATE CONSTRAINT TRIGGER dv_{table} AFTER INSERT OR UPDATE OR DELETE ON {table} "
            f"DEFERRABLE INITIALLY DEFERRED FOR EACH ROW EXECUTE FUNCTION {PG_FUNCTION}()"
        )
        out.append(
            f"CREATE TRIGGER dv_{table}_truncate AFTER TRUNCATE ON {table} "
            f"FOR EACH STATEMENT EXECUTE FUNCTION {PG_FUNCTION}()"
        )
    return out


def postgresql_drop_ddl() -> list[str]:
    out = []
    for table in WATCHED_TABLES:
        out.append(f"DROP TRIGGER IF EXISTS dv_{table} ON {table}")
        out.append(f"DROP TRIGGER IF EXISTS dv_{table}_truncate ON {table}")
    out.append(f"DROP FUNCTION IF EXISTS {PG_FUNCTION}()")
    return out


#: The one statement a reader runs (plain SQL: also for raw DB-API connections).
READ_SQL = "SELECT version FROM data_versions WHERE name = 'patients'"


def read_version(db: Session) -> int | None:
    """The current patients data version (None if the table or row is missing)."""
    value = db.execute(
        select(data_versions.c.version).where(data_versions.c.name == PATIENTS)
    ).scalar()
    return None if value is None else int(value)
