"""patients data version: a counter the database bumps with every patients/care_team change

Revision ID: 0002
Revises: 0001

See ``backend/db/data_version.py``: the cached ``GET /patients`` pages are valid only while
this counter is unchanged, in every process sharing the database.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

from backend.db import data_version as dv

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "data_versions",
        sa.Column("name", sa.String(length=32), nullable=False),
        sa.Column("version", sa.BigInteger(), nullable=False),
        sa.PrimaryKeyConstraint("name", name=op.f("pk_data_versions")),
    )
    # Start from the clock (µs), not 0: a database dropped and migrated again never reuses a
    # version a running cache might still hold.
    start = int(time.time() * 1e6)
    op.execute(
        sa.text("INSERT INTO data_versions (name, version) VALUES (:n, :v)").bindparams(
            n=dv.PATIENTS, v=start
        )
    )
    ddl = dv.postgresql_trigger_ddl() if _is_postgresql() else dv.sqlite_trigger_ddl()
    for statement in ddl:
        op.execute(statement)


def downgrade() -> None:
    ddl = dv.postgresql_drop_ddl() if _is_postgresql() else dv.sqlite_drop_ddl()
    for statement in ddl:
        op.execute(statement)
    op.drop_table("data_versions")


def _is_postgresql() -> bool:
    return bool(op.get_context().dialect.name == "postgresql")
