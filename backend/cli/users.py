"""``exo users create --username U --password P --role therapist|admin|researcher``."""

from __future__ import annotations

from typing import Annotated

import typer

from backend.cli._common import fail, validation_message

users_app = typer.Typer(
    help="Service users (therapists, admins, researchers).", no_args_is_help=True
)


@users_app.command("create")
def create(
    username: Annotated[str, typer.Option(help="3–64 of A–Z a–z 0–9 _ . @ -")],
    role: Annotated[str, typer.Option(help="therapist | admin | researcher")],
    password: Annotated[
        str | None, typer.Option(help="8–128 characters (prompted when omitted)")
    ] = None,
    full_name: Annotated[str, typer.Option(help="shown in the dashboard")] = "",
    database_url: Annotated[
        str | None, typer.Option("--database-url", help="default: EXO_DATABASE_URL")
    ] = None,
) -> None:
    """Create a user (the database is migrated first)."""
    from pydantic import ValidationError
    from sqlalchemy.exc import OperationalError

    from backend.config import DatabaseSettings
    from backend.db import crud
    from backend.db.engine import Database
    from backend.db.migrate import upgrade
    from backend.schemas.users import UserCreate

    if password is None:
        password = typer.prompt("password", hide_input=True, confirmation_prompt=True)
    try:
        body = UserCreate(username=username, password=password, role=role, full_name=full_name)  # type: ignore[arg-type]
    except ValidationError as exc:
        fail("users create", validation_message(exc))
    database = Database(database_url or DatabaseSettings().resolved_database_url)
    try:
        upgrade(database.engine)
        with database.session() as db:
            user = crud.create_user(
                db, username=body.username, password=body.password, role=body.role,
                full_name=body.full_name,
            )  # fmt: skip
            crud.add_audit(db, action="create", username="cli", resource_type="user",
                           resource_id=user.id, detail={"role": user.role})  # fmt: skip
            user_id = user.id
    except crud.ConflictError as exc:
        fail("users create", str(exc))
    except OperationalError as exc:
        fail(
            "users create", f"cannot reach the database: {str(exc.orig).strip().splitlines()[0]}", 1
        )
    finally:
        database.dispose()
    typer.echo(f"created {body.role} {body.username!r} (id {user_id})")


def register(app: typer.Typer) -> None:
    app.add_typer(users_app, name="users")
