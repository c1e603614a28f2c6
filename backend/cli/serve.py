"""``exo serve [--host] [--port] [--demo]``: the ExoClinic service (API + dashboard).

Without ``--demo`` it refuses to start with a missing or default ``EXO_SECRET_KEY`` (exit 2).
``--demo`` seeds a demo therapist, admin and patient and prints their credentials.
"""

from __future__ import annotations

from typing import Annotated

import typer

from backend.cli._common import fail, validation_message


def serve(
    host: Annotated[str, typer.Option(help="interface to listen on")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=1, max=65535, help="TCP port")] = 8000,
    demo: Annotated[
        bool, typer.Option("--demo", help="demo mode: seeded users, generated secret")
    ] = False,
) -> None:
    """Run the service (migrates the database first)."""
    from pydantic import ValidationError

    from backend.config import load_settings

    try:
        settings = load_settings(demo=True) if demo else load_settings()
    except ValidationError as exc:
        fail("serve", validation_message(exc))
    import uvicorn

    from backend.main import create_app

    try:
        app = create_app(settings)
    except Exception as exc:  # unreachable DB, bad URL: one line, not a traceback
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        fail("serve", f"cannot open the database: {type(exc).__name__}: {first}", 1)
    url = f"http://{host if host not in ('0.0.0.0', '::') else '127.0.0.1'}:{port}"
    if settings.demo:
        from backend.db.demo import seed_demo

        creds = seed_demo(app.state.db)
        typer.echo("ExoClinic demo — simulated device, data in " + str(settings.data_dir.resolve()))
        typer.echo(f"  open      {url}/")
        typer.echo(f"  API docs  {url}/docs")
        typer.echo(f"  therapist {creds.therapist_username} / {creds.therapist_password}")
        typer.echo(f"  admin     {creds.admin_username} / {creds.admin_password}")
    uvicorn.run(app, host=host, port=port, log_level="info", access_log=False)


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)
