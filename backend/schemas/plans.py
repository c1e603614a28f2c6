"""Therapy plans: a prescription a session is created from."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from backend.schemas.common import Id, Identifier, Mode, NameText, Parameters, ParamName, Strict

Duration = Annotated[float, Field(gt=0.0, le=4 * 3600.0, allow_inf_nan=False)]
Strides = Annotated[int, Field(ge=1, le=100_000)]
Bound = Annotated[float, Field(ge=-1e9, le=1e9, allow_inf_nan=False)]


class ProgressionRule(Strict):
    """Each later session of the plan changes ``parameter`` by ``step_per_session``, clamped."""

    parameter: ParamName
    step_per_session: Bound
    min: Bound | None = None
    max: Bound | None = None


Progression = Annotated[list[ProgressionRule], Field(max_length=16)]

_EXAMPLE: dict[str, Any] = {
    "patient_id": 1,
    "name": "Passive gait, week 1",
    "device": "full-7dof",
    "mode": "passive",
    "trajectory": "gait",
    "parameters": {"speed": "Free", "guidance_pct": 100},
    "duration_s": 600,
    "progression": [{"parameter": "guidance_pct", "step_per_session": -10, "min": 30, "max": 100}],
}


def _one_length(duration_s: float | None, strides: int | None) -> None:
    if duration_s is None and strides is None:
        raise ValueError("give duration_s or strides")


class PlanCreate(Strict):
    patient_id: Id
    name: NameText
    device: Identifier
    mode: Mode
    trajectory: Identifier
    parameters: Parameters = Field(default_factory=dict)
    duration_s: Duration | None = None
    strides: Strides | None = None
    progression: Progression = Field(default_factory=list)

    @model_validator(mode="after")
    def _length(self) -> PlanCreate:
        _one_length(self.duration_s, self.strides)
        return self

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [_EXAMPLE]})


class PlanUpdate(Strict):
    name: NameText | None = None
    device: Identifier | None = None
    mode: Mode | None = None
    trajectory: Identifier | None = None
    parameters: Parameters | None = None
    duration_s: Duration | None = None
    strides: Strides | None = None
    progression: Progression | None = None
    active: bool | None = None


class PlanOut(BaseModel):
    id: int
    patient_id: int
    name: str
    device: str
    mode: str
    trajectory: str
    parameters: dict[str, Any]
    duration_s: float | None
    strides: int | None
    progression: list[dict[str, Any]]
    active: bool
    created_at: datetime
    updated_at: datetime
    version: int

    model_config = ConfigDict(from_attributes=True)
