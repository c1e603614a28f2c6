"""Patients: full records for the care team, de-identified views for researchers."""

from __future__ import annotations

from datetime import date, datetime
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

from backend.schemas.common import (
    Finite,
    Id,
    Identifier,
    LegJoint,
    LongText,
    NameText,
    OptionalText500,
    Sex,
    Side,
    Strict,
)

Height = Annotated[float, Field(gt=0.5, lt=2.6, allow_inf_nan=False, description="metres")]
Mass = Annotated[float, Field(gt=10.0, lt=400.0, allow_inf_nan=False, description="kilograms")]
RomLimits = Annotated[
    dict[LegJoint, tuple[Finite, Finite]],
    Field(description="per joint [lo_rad, hi_rad], clinical sign convention"),
]


def _check_rom(
    value: dict[str, tuple[float, float]] | None,
) -> dict[str, tuple[float, float]] | None:
    if value is None:
        return None
    for joint, (lo, hi) in value.items():
        if not -3.2 <= lo < hi <= 3.2:
            raise ValueError(f"rom_limits_rad.{joint}: need -3.2 <= lo < hi <= 3.2 rad")
    return value


def _check_birth_date(value: date | None) -> date | None:
    if value is not None and not date(1900, 1, 1) <= value <= date.today():
        raise ValueError("birth_date must be between 1900-01-01 and today")
    return value


_EXAMPLE: dict[str, Any] = {
    "mrn": "MRN-000123",
    "first_name": "Ada",
    "last_name": "Lovelace",
    "birth_date": "1961-05-04",
    "sex": "female",
    "height_m": 1.68,
    "mass_kg": 61.5,
    "affected_side": "left",
    "diagnosis": "ischaemic stroke, left hemiparesis",
    "notes": "",
    "rom_limits_rad": {"knee_flexion": [0.0, 1.4]},
    "care_team_ids": [2],
}


class PatientCreate(Strict):
    mrn: Identifier
    first_name: NameText
    last_name: NameText
    birth_date: date
    sex: Sex
    height_m: Height
    mass_kg: Mass
    affected_side: Side
    diagnosis: OptionalText500 = ""
    notes: LongText = ""
    rom_limits_rad: RomLimits = Field(default_factory=dict)
    care_team_ids: Annotated[list[Id], Field(max_length=50)] = Field(
        default_factory=list, description="therapist user ids; the creating therapist is added"
    )

    _rom = field_validator("rom_limits_rad")(_check_rom)
    _bd = field_validator("birth_date")(_check_birth_date)

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [_EXAMPLE]})


class PatientUpdate(Strict):
    """Only the fields given change. Send ``If-Match: <version>`` to refuse a lost update."""

    mrn: Identifier | None = None
    first_name: NameText | None = None
    last_name: NameText | None = None
    birth_date: date | None = None
    sex: Sex | None = None
    height_m: Height | None = None
    mass_kg: Mass | None = None
    affected_side: Side | None = None
    diagnosis: OptionalText500 | None = None
    notes: LongText | None = None
    rom_limits_rad: RomLimits | None = None
    care_team_ids: Annotated[list[Id], Field(max_length=50)] | None = None

    _rom = field_validator("rom_limits_rad")(_check_rom)
    _bd = field_validator("birth_date")(_check_birth_date)

    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"notes": "tolerates 60 % guidance"}]}
    )


class PatientOut(BaseModel):
    id: int
    mrn: str
    first_name: str
    last_name: str
    birth_date: date
    sex: str
    height_m: float
    mass_kg: float
    affected_side: str
    diagnosis: str
    notes: str
    rom_limits_rad: dict[str, list[float]]
    care_team_ids: list[int]
    created_at: datetime
    updated_at: datetime
    version: int


class PatientDeidentifiedOut(BaseModel):
    """What a researcher sees: no name, MRN, birth date or free-text notes."""

    id: int
    age_years: int = Field(description="top-coded at 90")
    sex: str
    height_m: float
    mass_kg: float
    affected_side: str
    diagnosis: str
    rom_limits_rad: dict[str, list[float]]
    deidentified: bool = True


class ProgressPoint(BaseModel):
    session_id: int
    started_at: datetime | None
    status: str
    mode: str
    device: str
    duration_s: float | None
    metrics: dict[str, float]


class ProgressOut(BaseModel):
    patient_id: int
    sessions: list[ProgressPoint]
    trends: dict[str, float] = Field(
        description="per metric: least-squares slope per session over the sessions that have it"
    )
