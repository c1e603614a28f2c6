"""Therapy sessions, their events and reports."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from backend.schemas.common import Id, Identifier, LiveParameters, Mode, Parameters, Strict
from backend.schemas.plans import Duration, Strides

SessionStatus = Literal[
    "scheduled", "running", "paused", "completed", "stopped", "estopped", "interrupted"
]


class SessionCreate(Strict):
    """From a plan (``plan_id``; progression applied) or ad hoc (``patient_id``, ``device``,
    ``mode``, ``trajectory``, ``duration_s`` or ``strides``, ``parameters``)."""

    plan_id: Id | None = None
    patient_id: Id | None = None
    device: Identifier | None = None
    mode: Mode | None = None
    trajectory: Identifier | None = None
    duration_s: Duration | None = None
    strides: Strides | None = None
    parameters: Parameters | None = None

    @model_validator(mode="after")
    def _either(self) -> SessionCreate:
        if self.plan_id is not None:
            return self
        missing = [
            n for n in ("patient_id", "device", "mode", "trajectory") if getattr(self, n) is None
        ]
        if self.duration_s is None and self.strides is None:
            missing.append("duration_s or strides")
        if missing:
            raise ValueError("without plan_id, give " + ", ".join(missing))
        return self

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"plan_id": 1},
                {
                    "patient_id": 1,
                    "device": "full-7dof",
                    "mode": "passive",
                    "trajectory": "gait",
                    "duration_s": 30,
                    "parameters": {"speed": "Free"},
                },
            ]
        },
    )


class ParameterChange(Strict):
    parameters: LiveParameters

    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"parameters": {"guidance_pct": 60}}]}
    )


class SessionEventOut(BaseModel):
    id: int
    at: datetime
    t_s: float | None
    kind: str
    user_id: int | None
    data: dict[str, Any]

    model_config = ConfigDict(from_attributes=True)


class SessionOut(BaseModel):
    id: int
    patient_id: int
    therapist_id: int | None
    plan_id: int | None
    device: str
    plan_snapshot: dict[str, Any]
    parameters: dict[str, Any]
    status: SessionStatus
    created_at: datetime
    started_at: datetime | None
    ended_at: datetime | None
    summary: dict[str, Any]
    version: int
    parameters_etag: str = Field(
        default="",
        description="tag of the current parameters (changes only when they do, not with the "
        "status): send it as If-Match to PATCH /sessions/{id}/parameters to refuse a change "
        "made on top of parameters someone else has changed meanwhile (412)",
    )
    live: dict[str, Any] | None = Field(
        default=None, description="live figures from the runner while running or paused"
    )
    events: list[SessionEventOut] | None = Field(
        default=None, description="only in GET /sessions/{id}"
    )

    model_config = ConfigDict(from_attributes=True)


class ReportOut(BaseModel):
    session_id: int
    status: SessionStatus
    created_at: datetime
    report: dict[str, Any]
