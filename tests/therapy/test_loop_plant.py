"""A small rigid-body plant (ExoDevice) for the control tests that need no MuJoCo.

It integrates the device model's own forward dynamics (semi-implicit Euler, like MuJoCo's
default): M(q) q̈ = τ + τ_patient − h(q, q̇) − friction. Unactuated joints follow a given
trajectory kinematically (the healthy leg in mirror therapy). The physics tests that compare
with the paper run on the real simulator (sim.SimulatedExo) instead.
"""

from __future__ import annotations

from collections.abc import Callable
from types import TracebackType
from typing import Any

import numpy as np

from therapy.control import DeviceModel, device_model
from therapy.device import DeviceState, FaultEvent
from therapy.devices import load_device

Float = np.ndarray


class ChainPlant:
    def __init__(
        self,
        device: str = "treadmill-3dof",
        patient: dict[str, Any] | None = None,
        *,
        dt_s: float = 0.001,
        q0: Float | None = None,
        friction: bool = False,
        passive_motion: Callable[[float], tuple[Float, Float]] | None = None,
        patient_torque: Callable[[float, Float, Float], Float] | None = None,
    ) -> None:
        self.profile = load_device(device)
        self.patient = patient or {"height_m": 1.7, "mass_kg": 70.0, "affected_side": "right"}
        self.model: DeviceModel = device_model(self.profile, self.patient, friction=friction)
        self._joint_names = tuple(self.profile.device_joint_names())
        side = self.patient.get("affected_side", "right")
        self._act = tuple(self.profile.actuated_joint_names(side))
        self.act_idx = self.model.act_idx
        n = len(self._joint_names)
        self.q = np.zeros(n) if q0 is None else np.array(q0, dtype=float)
        self.qd = np.zeros(n)
        self.t = 0.0
        self._dt = dt_s
        self.tau = np.zeros(len(self._act))
        self.friction = friction
        self.passive_motion = passive_motion
        self.patient_torque = patient_torque
        self.tau_patient = np.zeros(n)
        self.faults: list[FaultEvent] = []
        self.estopped = False
        self.nan_at_s: float | None = None
        self.freeze_at_s: float | None = None
        self._m_inv: Float | None = None
        self._ticks = 0

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._joint_names

    @property
    def actuated_joint_names(self) -> tuple[str, ...]:
        return self._act

    @property
    def dt_s(self) -> float:
        return self._dt

    def start(self) -> None:
        pass

    def read(self) -> DeviceState:
        q, qd = self.q.copy(), self.qd.copy()
        t = self.t
        if self.nan_at_s is not None and self.t >= self.nan_at_s:
            q[0] = np.nan
        if self.freeze_at_s is not None and self.t >= self.freeze_at_s:
            t = self.freeze_at_s
        tau = np.zeros(len(self._joint_names))
        tau[self.act_idx] = self.tau
        faults, self.faults = tuple(self.faults), []  # each fault reported once
        return DeviceState(
            t, self._joint_names, q, qd, tau, tau_patient_nm=self.tau_patient.copy(), faults=faults
        )

    def command(self, torque_nm: Float) -> None:
        self.tau = np.array(torque_nm, dtype=float)

    def advance(self) -> None:
        idx = self.act_idx
        m = self.model
        m.set_state(self.q, self.qd)
        qa, qda = self.q[idx], self.qd[idx]
        if self.patient_torque is not None:
            self.tau_patient[idx] = self.patient_torque(self.t, qa, qda)
        drive = (0.0 if self.estopped else self.tau) + self.tau_patient[idx]
        bias = m.inverse_dynamics(qa, qda, np.zeros_like(qa))
        if self.friction:
            bias = bias + m.friction_torque(qda)
        if self._m_inv is None or self._ticks % 5 == 0:  # M changes slowly: every 5 ms
            self._m_inv = np.linalg.inv(m.mass_matrix(qa))
        self._ticks += 1
        qdd = self._m_inv @ (drive - bias)
        self.qd[idx] = qda + self._dt * qdd
        self.q[idx] = qa + self._dt * self.qd[idx]
        self.t += self._dt
        if self.passive_motion is not None:
            others = np.setdiff1d(np.arange(len(self._joint_names)), idx)
            q_p, qd_p = self.passive_motion(self.t)
            self.q[others] = q_p
            self.qd[others] = qd_p

    def estop(self) -> None:
        self.estopped = True

    def close(self) -> None:
        pass

    def __enter__(self) -> ChainPlant:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.estop()


def test_plant_falls_under_gravity_and_holds_with_gravity_torque() -> None:
    """Sanity of the test plant itself: with G(q) commanded it stays, without it it falls."""
    q0 = np.zeros(6)
    q0[[0, 3]] = 0.5  # hips flexed
    held = ChainPlant(q0=q0)
    free = ChainPlant(q0=q0)
    for _ in range(200):
        held.model.set_state(held.q, held.qd)
        held.command(held.model.gravity_torque(held.q[held.act_idx]))
        held.advance()
        free.advance()
    assert np.max(np.abs(held.q - q0)) < 1e-6
    assert free.q[0] < 0.5 - 0.05  # the flexed hip drops toward hanging
