"""Device profiles as the API shows them (read-only, from therapy.devices)."""

from __future__ import annotations

from pydantic import BaseModel


class JointOut(BaseModel):
    name: str
    kind: str
    actuated: bool
    mech_limit_rad: list[float]
    rom_rad: list[float]
    rated_torque_nm: float | None
    peak_torque_nm: float | None
    max_speed_rad_s: float | None


class DeviceOut(BaseModel):
    name: str
    title: str
    paper: str
    actuated_legs: str
    joints: list[JointOut]
    segment_length_range_m: dict[str, list[float]]
    #: the passive gait a new session starts with (the fastest feasible speed class for the
    #: reference patient; ``default_belt_adapted``: the belt-adapted treadmill gait)
    default_gait_speed: str = "Free"
    default_belt_adapted: bool = False
