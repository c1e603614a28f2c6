"""The commands a running session takes between two ticks (a light module: the CLI and the
services name commands without loading the engine)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

#: The commands a session takes between two ticks.
COMMANDS: tuple[str, ...] = ("pause", "resume", "stop", "estop", "set_parameters")


@dataclass(frozen=True)
class Command:
    """One in-session command, applied before tick ``tick`` (as the session worker applies a
    therapist's command: at the start of a tick, before its control step)."""

    tick: int
    kind: str  # one of COMMANDS
    parameters: Mapping[str, Any] = field(default_factory=dict)  # set_parameters only

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"tick": self.tick, "kind": self.kind}
        if self.kind == "set_parameters":
            out["parameters"] = dict(self.parameters)
        return out
