"""``exo db upgrade``: apply the Alembic migrations to the configured database."""

from __future__ import annotations

from typing import Annotated

import typer

from backend.cli._common import fail

db_app = typer.Typer(help="Database schema (Alembic migrations).", no_args_is_help=True)


@db_app.command("upgrade")
def upgrade(
    database_url: Annotated[
        str | None,
        typer.Option("--database-url", help="SQLAlchemy URL (default: EXO_DATABASE_URL)"),
    ] = None,
    revision: Annotated[str, typer.Option(help="target revision")] = "head",
) -> None:
    """Upgrade the database schema to REVISION (default: the newest)."""
    from sqlalchemy.exc import ArgumentError, OperationalError

    from backend.config import DatabaseSettings
    from backend.db.engine import make_engine
    from backend.db.migrate import upgrade as do_upgrade

    url = database_url or DatabaseSettings().resolved_database_url
    try:
        engine = make_engine(url)
        reached = do_upgrade(engine, revision)
        engine.dispose()
    except ArgumentError as exc:
        fail("db upgrade", f"--database-url: not a database URL ({exc})")
    except OperationalError as exc:
        fail("db upgrade", f"cannot reach the database: {str(exc.orig).strip().splitlines()[0]}", 1)
    except Exception as exc:  # alembic: unknown revision etc.
        fail("db upgrade", f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    typer.echo(f"database at revision {reached}")


def register(app: typer.Typer) -> None:
    app.add_typer(db_app, name="db")
