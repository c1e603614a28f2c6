"""Device profiles for the API: names for validation, views for GET /devices."""

from __future__ import annotations

from collections.abc import Mapping
from functools import cache
from typing import Any

from backend.schemas.devices import DeviceOut, JointOut


@cache
def device_names() -> tuple[str, ...]:
    from therapy.devices import list_devices

    return tuple(list_devices())


def check_device(name: str) -> None:
    """ValueError (→ 422) naming the choices when ``name`` is not a device profile."""
    names = device_names()
    if name not in names:
        raise ValueError(f"device: unknown {name!r}; choose one of {', '.join(names)}")


@cache
def device_view(name: str) -> DeviceOut:
    from therapy.devices import load_device

    profile = load_device(name)
    joints = [
        JointOut(
            name=j.name,
            kind=j.kind,
            actuated=j.actuated,
            mech_limit_rad=[float(x) for x in j.mech_limit_rad],
            rom_rad=[float(x) for x in j.rom_rad],
            rated_torque_nm=j.actuator.rated_torque_nm if j.actuator else None,
            peak_torque_nm=j.actuator.peak_torque_nm if j.actuator else None,
            max_speed_rad_s=j.actuator.max_speed_rad_s if j.actuator else None,
        )
        for j in profile.joints
    ]
    return DeviceOut(
        name=profile.name,
        title=profile.title,
        paper=profile.paper,
        actuated_legs=profile.actuated_legs,
        joints=joints,
        segment_length_range_m={
            k: [float(v[0]), float(v[1])] for k, v in profile.segment_length_range_m.items()
        },
        default_gait_speed=str(profile.features.get("default_gait_speed", "Free")),
        default_belt_adapted=bool(profile.features.get("default_belt_adapted", False)),
    )


def with_gait_defaults(
    device: str, mode: str, trajectory: str, parameters: Mapping[str, Any] | None
) -> dict[str, Any]:
    """A passive gait on the treadmill (the default setting) that names no speed gets the
    device profile's own treadmill defaults (``default_gait_speed``, ``default_belt_adapted``:
    what the dashboard's form fills in), so an API client's plan walks as the form's does
    instead of being refused at the generic ``Free``. Explicit values are kept."""
    from therapy.devices import load_device

    prm = dict(parameters or {})
    if (
        trajectory != "gait"
        or mode != "passive"  # the defaults are the passive gait's (feasibility-checked)
        or prm.get("scenario", "treadmill") != "treadmill"
        or "speed" in prm
    ):
        return prm
    features = load_device(device).features
    if "default_gait_speed" not in features:
        return prm
    prm["speed"] = str(features["default_gait_speed"])
    options = prm.get("trajectory_options")
    named = "belt_adapted" in prm or (isinstance(options, Mapping) and "belt_adapted" in options)
    if features.get("default_belt_adapted") and not named:
        prm["belt_adapted"] = True
    return prm
