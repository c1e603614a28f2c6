"""The ``exo`` command. Each sub-command lives in its own module and registers itself here."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="exo",
    help="ExoClinic: exoskeleton therapy — models, simulation, server, replay.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

# Sub-command modules: each defines ``register(app)``. Keep this list sorted.
_COMMAND_MODULES: tuple[str, ...] = (
    "batch",
    "db",
    "host",
    "model",
    "replay",
    "resimulate",
    "serve",
    "simulate",
    "users",
)


def _register_all() -> None:
    import importlib

    for name in _COMMAND_MODULES:
        importlib.import_module(f"backend.cli.{name}").register(app)


_register_all()


def main() -> None:  # pragma: no cover - entry point
    app()
