"""Shared by the service CLI commands: one-line errors with exit code 2."""

from __future__ import annotations

from typing import TYPE_CHECKING, NoReturn

import typer

if TYPE_CHECKING:  # not imported at run time: every `exo` command loads this module
    from pydantic import ValidationError


def fail(command: str, message: str, code: int = 2) -> NoReturn:
    typer.echo(f"exo {command}: {message}", err=True)
    raise typer.Exit(code)


def validation_message(exc: ValidationError) -> str:
    """The first error as ``field: message`` (pydantic's 'Value error, ' prefix dropped)."""
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err.get("loc", ()))
    msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
    return f"{loc}: {msg}" if loc else msg
