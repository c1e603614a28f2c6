"""The whole emulated hardware stack: simulated legs, emulated drives, the real driver.

``EmulatedCanopenExo`` is what ``EXO_DEVICE=canopen-emulated`` and
``exo simulate --backend canopen-emulated`` run: a ``sim.SimulatedExo`` whose actuated joints
are turned by emulated CiA 402 drives on python-can's virtual bus, driven by ``CanopenExo``
exactly as real drives would be. Joints without a drive (003's measured healthy leg, passive
joints) and the foot/harness sensors are read from the simulation directly: on real hardware
they come from their own sensors, not from the joint drives.
"""

from __future__ import annotations

import itertools
import os
from types import TracebackType
from typing import Any

import numpy as np

from hardware._emulated import merge_states
from hardware.canopen.driver import CanopenConfig, CanopenExo
from hardware.canopen.emulator import DriveEmulator, DriveSpec, FaultInjectingBus
from therapy.device import DeviceState, ExoDevice, FloatArray, SafeContext

_channel_ids = itertools.count()


def drive_specs(
    device: ExoDevice,
    profile: Any,
    *,
    first_node_id: int = 1,
    encoder_increments_per_rev: int = 4096,
) -> list[DriveSpec]:
    """One drive per actuated joint of ``device``, with the units of the device profile."""
    by_name = {j.name: j for j in profile.joints}
    specs: list[DriveSpec] = []
    for k, joint in enumerate(device.actuated_joint_names):
        leg_joint = joint.split("_", 1)[1] if joint.startswith(("left_", "right_")) else joint
        spec = by_name.get(leg_joint)
        if spec is None or spec.actuator is None:
            raise ValueError(f"{profile.name}: joint {joint} has no actuator in the profile")
        act = spec.actuator
        specs.append(
            DriveSpec(
                joint=joint,
                node_id=first_node_id + k,
                gear_ratio=float(act.gear_ratio),
                motor_rated_torque_nm=round(float(act.rated_torque_nm) / float(act.gear_ratio), 4),
                peak_torque_nm=float(act.peak_torque_nm),
                encoder_increments_per_rev=encoder_increments_per_rev,
                max_speed_rad_s=float(act.max_speed_rad_s),
            )
        )
    return specs


class EmulatedCanopenExo(SafeContext):
    """``ExoDevice``: the CANopen driver against emulated drives whose motors are a simulation."""

    def __init__(
        self,
        device: str = "full-7dof",
        patient: Any = None,
        scenario: str = "suspended",
        *,
        seed: int = 0,
        dt_s: float = 0.001,
        config: CanopenConfig | None = None,
        emulator_options: dict[str, Any] | None = None,
        **sim_options: Any,
    ) -> None:
        from sim import SimulatedExo
        from therapy.devices import load_device

        self.sim = SimulatedExo(
            device=device, patient=patient, scenario=scenario, seed=seed, dt_s=dt_s, **sim_options
        )
        self.profile = load_device(device)
        specs = drive_specs(self.sim, self.profile)
        channel = f"exo-emulated-{os.getpid()}-{next(_channel_ids)}"
        # Emulation shares a host (and a GIL) with everything else: longer PDO waits and
        # heartbeat periods than the real-hardware defaults, so a busy host is not a fault; the
        # start-up SDO waits too (a loaded CI host once left one unanswered for 0.5 s).
        base = config or CanopenConfig(
            pdo_timeout_s=0.02,
            missed_cycles_fault=10,
            heartbeat_ms=200,
            master_heartbeat_ms=200,
            sdo_timeout_s=2.0,
        )
        self.config = CanopenConfig(**{**base.__dict__, "channel": channel, "interface": "virtual"})
        self.emulator = DriveEmulator(
            self.sim, specs, channel=channel, interface="virtual", **(emulator_options or {})
        )
        self.bus = FaultInjectingBus(channel)
        self.driver = CanopenExo(specs, config=self.config, dt_s=dt_s, bus=self.bus)
        self._drive_index = np.array(
            [self.sim.joint_names.index(j) for j in self.driver.joint_names], dtype=np.int64
        )

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self.sim.joint_names)

    @property
    def actuated_joint_names(self) -> tuple[str, ...]:
        return self.driver.actuated_joint_names

    @property
    def dt_s(self) -> float:
        return self.driver.dt_s

    def start(self) -> None:
        self.emulator.start()
        try:
            self.driver.start()
        except BaseException:
            self.emulator.close()
            raise

    def read(self) -> DeviceState:
        return merge_states(self.driver.read(), self.sim.read(), self._drive_index)

    def command(self, torque_nm: FloatArray) -> None:
        self.driver.command(torque_nm)

    def advance(self) -> None:
        self.driver.advance()

    def estop(self) -> None:
        self.driver.estop()

    def reset(self) -> None:
        self.driver.reset()

    def close(self) -> None:
        try:
            self.driver.close()
        finally:
            self.bus.shutdown()
            self.emulator.close()
            self.sim.close()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            self.driver.estop()
            for _ in range(3):  # let the quick stop reach the drives
                self.driver.advance()
        finally:
            self.close()
