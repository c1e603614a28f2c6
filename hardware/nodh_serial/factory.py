"""Build the NOD-H exoskeleton for a session: the real board from settings, or an emulated one.

The serial settings come from the environment (``EXO_NODH_*``), so that a clinic configures
its hardware without touching code:

- ``EXO_NODH_PORT``: the board's serial device (default ``/dev/ttyACM0``, an Arduino Mega);
- ``EXO_NODH_REPLY_TIMEOUT_MS``: how long the driver waits for the board's answer to one
  control period (default 20 ms); ``EXO_NODH_MISSED_REPLIES_FAULT``: unanswered periods in a
  row that safe-stop the session (default 3).

The board drives paper 003's two joints (hip and knee flexion of the affected leg) and reads the
potentiometers of both legs: only a profile with exactly that leg (``hemiplegic-2dof``) runs on
it. The motors' gear ratios are the profile's; their electrical constants are ``DcMotor``'s.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from hardware.nodh_serial.driver import NodhSerialExo
from hardware.nodh_serial.protocol import DcMotor
from therapy.device import ExoDevice

#: The joints of one leg the NOD-H board reads (both legs) and drives (the affected leg).
NODH_LEG_JOINTS: tuple[str, str] = ("hip_flexion", "knee_flexion")


class NodhSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="EXO_NODH_", extra="ignore")

    port: str = "/dev/ttyACM0"
    reply_timeout_ms: int = Field(default=20, ge=1, le=1000)
    missed_replies_fault: int = Field(default=3, ge=1, le=100)


def motors_from_profile(profile: Any, affected_side: str) -> tuple[DcMotor, DcMotor]:
    """The board's two motors (hip, knee) with the profile's gear ratios; ValueError when the
    profile is not a NOD-H leg (hip and knee flexion, both driven, on the affected leg only)."""
    if tuple(profile.leg_joint_names) != NODH_LEG_JOINTS or tuple(
        profile.actuated_joint_names(affected_side)
    ) != tuple(f"{affected_side}_{j}" for j in NODH_LEG_JOINTS):
        raise ValueError(
            f"the NOD-H board reads hip and knee flexion of both legs and drives them on the "
            f"affected leg only; device profile {profile.name!r} has joints "
            f"{', '.join(profile.leg_joint_names)} driven on {profile.actuated_legs} leg(s) "
            f"(use hemiplegic-2dof)"
        )
    motors = []
    for name in NODH_LEG_JOINTS:
        actuator = profile.joint(name).actuator
        motors.append(DcMotor(gear_ratio=float(actuator.gear_ratio)))
    return motors[0], motors[1]


def build_exo(
    profile: str,
    *,
    patient: Mapping[str, Any],
    dt_s: float = 0.001,
    emulated: bool = False,
    seed: int = 0,
    **options: Any,
) -> ExoDevice:
    """The session's device: ``emulated`` → a simulation behind an emulated board on a pty;
    else the board on ``EXO_NODH_PORT``. ``options`` go to the simulation (emulated only)."""
    from therapy.devices import load_device

    side = str(patient.get("affected_side", "right"))
    if side not in ("left", "right"):
        raise ValueError(
            f"the NOD-H drives the affected leg: affected_side must be left or right, got {side!r}"
        )
    motors = motors_from_profile(load_device(profile), side)
    if emulated:
        from hardware.nodh_serial.emulated import EmulatedNodhExo

        opts = dict(options)
        scenario = str(opts.pop("scenario", "hemiplegic"))
        return EmulatedNodhExo(
            profile,
            patient=dict(patient),
            scenario=scenario,
            seed=seed,
            dt_s=dt_s,
            motors=motors,
            **opts,
        )
    settings = NodhSettings()
    mass_kg = patient.get("mass_kg")
    return NodhSerialExo(
        settings.port,
        affected_side=side,
        motors=motors,
        patient_mass_kg=None if mass_kg is None else float(mass_kg),
        dt_s=dt_s,
        reply_timeout_s=settings.reply_timeout_ms / 1000.0,
        missed_replies_fault=settings.missed_replies_fault,
    )
