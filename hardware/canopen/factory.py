"""Build the CANopen exoskeleton for a session: real drives from settings, or emulated ones.

Real bus settings come from the environment (``EXO_CAN_*``), so that a clinic configures its
hardware without touching code:

- ``EXO_CAN_INTERFACE`` (python-can interface, default ``socketcan``), ``EXO_CAN_CHANNEL``
  (default ``can0``), ``EXO_CAN_BITRATE`` (default 1000000);
- ``EXO_CAN_NODE_IDS``: comma-separated node ids in the order of the device's actuated joints
  (default 1, 2, …);
- ``EXO_CAN_ENCODER_INCREMENTS``: increments per motor revolution the drives must report
  (default 4096); ``EXO_CAN_HEARTBEAT_MS`` (default 50); ``EXO_CAN_EDS``: the drives' EDS file.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from hardware.canopen.driver import CanopenConfig, CanopenExo
from hardware.canopen.emulated import EmulatedCanopenExo
from hardware.canopen.emulator import DriveSpec
from therapy.device import ExoDevice


class CanSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="EXO_CAN_", extra="ignore")

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = Field(default=1_000_000, ge=10_000, le=1_000_000)
    node_ids: str = ""
    encoder_increments: int = Field(default=4096, ge=1)
    heartbeat_ms: int = Field(default=50, ge=5, le=1000)
    eds: str | None = None

    @field_validator("node_ids")
    @classmethod
    def _ids(cls, value: str) -> str:
        for part in filter(None, (p.strip() for p in value.split(","))):
            if not part.isdigit() or not 1 <= int(part) <= 127:
                raise ValueError(f"EXO_CAN_NODE_IDS: {part!r} is not a node id 1..127")
        return value

    def node_id_list(self) -> list[int]:
        return [int(p) for p in self.node_ids.split(",") if p.strip()]


def specs_from_profile(
    profile: Any, patient: Mapping[str, Any], settings: CanSettings
) -> list[DriveSpec]:
    side = str(patient.get("affected_side", "right"))
    joints = profile.actuated_joint_names(side if side in ("left", "right") else "right")
    ids = settings.node_id_list() or list(range(1, len(joints) + 1))
    if len(ids) != len(joints):
        raise ValueError(
            f"EXO_CAN_NODE_IDS lists {len(ids)} nodes but {profile.name} drives {len(joints)} "
            f"joints ({', '.join(joints)})"
        )
    by_name = {j.name: j for j in profile.joints}
    specs = []
    for node_id, joint in zip(ids, joints, strict=True):
        act = by_name[joint.split("_", 1)[1]].actuator
        specs.append(
            DriveSpec(
                joint=joint,
                node_id=node_id,
                gear_ratio=float(act.gear_ratio),
                motor_rated_torque_nm=round(float(act.rated_torque_nm) / float(act.gear_ratio), 4),
                peak_torque_nm=float(act.peak_torque_nm),
                encoder_increments_per_rev=settings.encoder_increments,
                max_speed_rad_s=float(act.max_speed_rad_s),
            )
        )
    return specs


def build_exo(
    profile: str,
    *,
    patient: Mapping[str, Any],
    dt_s: float = 0.001,
    emulated: bool = False,
    seed: int = 0,
    **options: Any,
) -> ExoDevice:
    """The session's device: ``emulated`` → simulation behind emulated drives; else real drives."""
    if emulated:
        opts = dict(options)
        scenario = str(opts.pop("scenario", "treadmill"))
        return EmulatedCanopenExo(
            device=profile, patient=dict(patient), scenario=scenario, seed=seed, dt_s=dt_s, **opts
        )
    from therapy.devices import load_device

    settings = CanSettings()
    prof = load_device(profile)
    config = CanopenConfig(
        channel=settings.channel,
        interface=settings.interface,
        bitrate=settings.bitrate,
        heartbeat_ms=settings.heartbeat_ms,
        master_heartbeat_ms=settings.heartbeat_ms,
        eds_path=settings.eds,
    )
    return CanopenExo(specs_from_profile(prof, patient, settings), config=config, dt_s=dt_s)
