"""Strict field types shared by the request/response models (NUL bytes, huge strings and
overflowing numbers are refused with 422 before anything reaches the database)."""

from __future__ import annotations

from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints

INT32_MAX = 2**31 - 1


def clean_text(value: str) -> str:
    """Refuse NUL bytes and unpaired surrogates (neither can be stored as UTF-8 text)."""
    if "\x00" in value:
        raise ValueError("must not contain NUL bytes")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise ValueError("must be valid UTF-8 text") from exc
    return value


ShortText = Annotated[
    str,
    StringConstraints(strip_whitespace=True, min_length=1, max_length=100),
    AfterValidator(clean_text),
]
NameText = ShortText
OptionalText500 = Annotated[
    str, StringConstraints(strip_whitespace=True, max_length=500), AfterValidator(clean_text)
]
LongText = Annotated[str, StringConstraints(max_length=10_000), AfterValidator(clean_text)]
Identifier = Annotated[
    str,
    StringConstraints(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:-]*$"),
]
Id = Annotated[int, Field(ge=1, le=INT32_MAX)]
Role = Literal["therapist", "admin", "researcher"]
Sex = Literal["female", "male", "other", "unknown"]
Side = Literal["left", "right", "none"]
Mode = Literal["passive", "active", "active-assist", "active-resist", "mirror"]
#: One-leg joint names (docs/CONTRACTS.md).
LegJoint = Literal[
    "hip_abduction",
    "hip_flexion",
    "hip_rotation",
    "knee_flexion",
    "knee_displacement",
    "shank_rotation",
    "ankle_dorsiflexion",
    "ankle_pronation",
]
Finite = Annotated[float, Field(allow_inf_nan=False)]
ParamName = Annotated[
    str, StringConstraints(min_length=1, max_length=48, pattern=r"^[a-z][a-z0-9_]*$")
]
ParamValue = (
    bool
    | Annotated[float, Field(allow_inf_nan=False, ge=-1e9, le=1e9)]
    | Annotated[str, StringConstraints(max_length=64), AfterValidator(clean_text)]
)


def _registered(value: dict[str, Any]) -> dict[str, Any]:
    """Only names in ``therapy.parameters``' registry (a typo is refused, not ignored)."""
    from therapy.parameters import check_parameter_names

    check_parameter_names(value)
    return value


def _registered_live(value: dict[str, Any]) -> dict[str, Any]:
    from therapy.parameters import LIVE_PARAMETERS, check_parameter_names

    check_parameter_names(value, accepted=LIVE_PARAMETERS)
    return value


#: A session's or plan's parameters (names: ``therapy.parameters.API_PARAMETERS``).
Parameters = Annotated[
    dict[ParamName, ParamValue], Field(max_length=64), AfterValidator(_registered)
]
#: A change of a session's parameters: also ``mode`` and the modes' live spellings (the route
#: refuses those unless the session is running or paused).
LiveParameters = Annotated[
    dict[ParamName, ParamValue], Field(max_length=64), AfterValidator(_registered_live)
]

T = TypeVar("T")


class Strict(BaseModel):
    """Request bodies: unknown fields are an error, not silently dropped."""

    model_config = ConfigDict(extra="forbid")


class Page(BaseModel, Generic[T]):
    items: list[T]
    total: int
    limit: int
    offset: int


class ErrorOut(BaseModel):
    """Every 4xx except 422 validation errors: a human-readable message."""

    detail: str

    model_config = ConfigDict(json_schema_extra={"examples": [{"detail": "patient not found"}]})


class HostPauseOut(BaseModel):
    ended_unix_s: float = Field(description="when the pause ended (Unix time, s)")
    pause_ms: float


class HostHealthOut(BaseModel):
    """The machine's own pauses, from the session runner's host witness (a tiny real-time
    process started with the first session; absent without SCHED_FIFO)."""

    witness: bool = Field(description="the host witness is running")
    window_s: float = Field(description="how far back the figures go (at most 1 h)")
    pauses_over_watchdog: int = Field(
        description="times the machine itself paused longer than the safety watchdog's 20 ms"
        " (each would e-stop a running session)"
    )
    longest_pause_ms: float | None
    recent_pauses: list[HostPauseOut] = Field(
        default_factory=list,
        description="the latest of those pauses (up to 20), when each ended: a session stopped"
        " for missed ticks at that moment names the same pause in its fault",
    )


class HealthOut(BaseModel):
    status: Literal["ok"]
    version: str
    database: str
    runner: bool
    host: HostHealthOut | None = Field(
        default=None, description="present when the service runs sessions"
    )
