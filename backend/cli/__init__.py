"""The ``exo`` command. Each sub-command lives in its own module and registers itself here."""

from __future__ import annotations

import os

import typer

# Nothing of ExoClinic renders through MuJoCo's OpenGL (the 3D view is viser's, in the
# browser): without this `import mujoco` loads GLFW, ~60 ms of every command's and every
# session worker's start. A MUJOCO_GL set by the user is kept.
os.environ.setdefault("MUJOCO_GL", "disable")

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
