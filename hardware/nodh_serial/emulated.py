"""The whole emulated NOD-H stack: simulated legs, an emulated board on a pty, the real driver.

``EmulatedNodhExo`` is what ``EXO_DEVICE=nodh-serial-emulated`` runs: a ``sim.SimulatedExo``
whose affected hip and knee are turned by the emulated board's DC motors (``EmulatedBoard``),
driven by ``NodhSerialExo`` over the serial line exactly as the real board would be. Every joint
angle and speed the session sees comes over the line (the board reads the potentiometers of
both legs); the foot and harness sensors, which the NOD-H board does not have, are read from
the simulation directly.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from hardware._emulated import merge_states
from hardware.nodh_serial.board import EmulatedBoard
from hardware.nodh_serial.driver import NodhSerialExo
from hardware.nodh_serial.protocol import DcMotor
from therapy.device import DeviceState, FloatArray, SafeContext


class EmulatedNodhExo(SafeContext):
    """``ExoDevice``: the NOD-H serial driver against an emulated board whose motors are a
    simulation."""

    def __init__(
        self,
        device: str = "hemiplegic-2dof",
        patient: Mapping[str, Any] | None = None,
        scenario: str = "hemiplegic",
        *,
        seed: int = 0,
        dt_s: float = 0.001,
        motors: tuple[DcMotor, DcMotor] | None = None,
        reply_timeout_s: float = 0.05,
        missed_replies_fault: int = 10,
        **sim_options: Any,
    ) -> None:
        from sim import SimulatedExo

        patient = dict(patient or {})
        side = str(patient.get("affected_side", "right"))
        mass_kg = patient.get("mass_kg")
        self.motors = motors or (DcMotor(), DcMotor())
        self.sim = SimulatedExo(
            device=device, patient=patient, scenario=scenario, seed=seed, dt_s=dt_s, **sim_options
        )
        try:
            self.board = EmulatedBoard(self.sim, self.motors, affected_side=side)
        except BaseException:
            self.sim.close()
            raise
        # The emulated board shares a (busy) host with the session: tolerant answer times.
        self.driver = NodhSerialExo(
            self.board.port,
            affected_side=side,
            motors=self.motors,
            patient_mass_kg=None if mass_kg is None else float(mass_kg),
            dt_s=dt_s,
            reply_timeout_s=reply_timeout_s,
            missed_replies_fault=missed_replies_fault,
        )
        sim_names = list(self.sim.joint_names)
        missing = [j for j in self.driver.joint_names if j not in sim_names]
        if missing:
            self.close()
            raise ValueError(f"device {device!r} lacks the NOD-H joints {missing}")
        self._line_index = np.array([sim_names.index(j) for j in self.driver.joint_names])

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
        self.board.start()
        self.driver.start()

    def read(self) -> DeviceState:
        return merge_states(self.driver.read(), self.sim.read(), self._line_index)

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
            try:
                self.board.close()
            finally:
                self.sim.close()
