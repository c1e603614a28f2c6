"""one spelling per parameter: live parameters recorded under a retired spelling get their kept
name (band_rad → band_deg in degrees, tolerance_rad → band_deg, viscous_nm_s_per_rad →
resistance, stiffness → stiffness_nm_per_rad)

Revision ID: 0003
Revises: 0002

A session's ``parameters`` (live changes update them) and its ``parameter_change`` events may
hold the spellings the API accepted before; the product now refuses them, naming the kept one
(``therapy.parameters.RETIRED_SPELLINGS``). Rewriting the records keeps those sessions
readable, exportable and re-simulatable. Downgrade leaves the kept names (they were accepted
before as well).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from alembic import op

from therapy.parameters import RETIRED_SPELLINGS, upgrade_spellings

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _as_dict(value: Any) -> dict[str, Any] | None:
    if isinstance(value, str):  # JSON stored as text (SQLite)
        try:
            value = json.loads(value)
        except ValueError:
            return None
    return value if isinstance(value, dict) else None


def _retired(params: dict[str, Any] | None) -> bool:
    return bool(params) and any(k in RETIRED_SPELLINGS for k in params)  # type: ignore[union-attr]


def upgrade() -> None:
    bind = op.get_bind()
    sessions = sa.table("therapy_sessions", sa.column("id"), sa.column("parameters", sa.JSON))
    for row in bind.execute(sa.select(sessions.c.id, sessions.c.parameters)).all():
        params = _as_dict(row.parameters)
        if params is not None and _retired(params):
            bind.execute(
                sessions.update()
                .where(sessions.c.id == row.id)
                .values(parameters=upgrade_spellings(params))
            )
    events = sa.table(
        "session_events", sa.column("id"), sa.column("kind"), sa.column("data", sa.JSON)
    )
    query = sa.select(events.c.id, events.c.data).where(events.c.kind == "parameter_change")
    for row in bind.execute(query).all():
        data = _as_dict(row.data)
        if data is None:
            continue
        inner = _as_dict(data.get("parameters"))
        if inner is not None and _retired(inner):
            new = {**data, "parameters": upgrade_spellings(inner)}
        elif "parameters" not in data and _retired(data):
            new = upgrade_spellings(data)
        else:
            continue
        bind.execute(events.update().where(events.c.id == row.id).values(data=new))


def downgrade() -> None:
    """Nothing to undo: the kept names were accepted before this revision too."""
