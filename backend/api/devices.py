"""Device profiles for the API: views for GET /devices; names and checks from the sessions
service (re-exported here for the routes)."""

from __future__ import annotations

from functools import cache

from backend.schemas.devices import DeviceOut, JointOut
from backend.services.sessions import check_device, device_names, with_gait_defaults

__all__ = ["check_device", "device_names", "device_view", "with_gait_defaults"]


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
