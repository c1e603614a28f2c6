"""The rigid-body model a controller uses: one D-H chain per leg, seen from the actuated joints.

Controllers work on the actuated joints only; a chain also has passive joints (full-7dof's knee
displacement). The loop calls `DeviceModel.set_state` with the whole measured device state each
tick, so the passive joints' positions are the measured ones; their accelerations are taken as
zero. Reflected rotor inertia (``gear² · J_rotor``, MuJoCo's armature) is added on the diagonal.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from therapy.control._base import FloatArray


class _Chain(Protocol):
    @property
    def n(self) -> int: ...

    def inverse_dynamics(self, q: Any, qd: Any, qdd: Any) -> FloatArray: ...

    def mass_matrix(self, q: Any) -> FloatArray: ...

    def gravity_torque(self, q: Any) -> FloatArray: ...


class DeviceModel:
    """Dynamics over ``actuated_joint_names`` from per-side chains (device joint order)."""

    def __init__(
        self,
        joint_names: Sequence[str],
        actuated_joint_names: Sequence[str],
        chains: Mapping[str, _Chain],
        chain_joint_names: Mapping[str, Sequence[str]],
        *,
        armature_kgm2: FloatArray | None = None,
        friction: Sequence[Callable[[float], float] | None] | None = None,
    ) -> None:
        self.joint_names = tuple(joint_names)
        self.actuated_joint_names = tuple(actuated_joint_names)
        self._n = len(self.actuated_joint_names)
        idx = {name: i for i, name in enumerate(self.joint_names)}
        self.act_idx = np.array([idx[a] for a in self.actuated_joint_names], dtype=np.intp)
        self._legs: list[tuple[_Chain, np.ndarray, np.ndarray, np.ndarray]] = []
        act_pos = {a: i for i, a in enumerate(self.actuated_joint_names)}
        for side, chain in chains.items():
            names = [f"{side}_{j}" for j in chain_joint_names[side]]
            dev = np.array([idx[nm] for nm in names], dtype=np.intp)  # chain joint → device
            in_act = np.array([nm in act_pos for nm in names], dtype=bool)
            out = np.array([act_pos[nm] for nm in names if nm in act_pos], dtype=np.intp)
            self._legs.append((chain, dev, in_act, out))
        self.armature_kgm2 = (
            np.zeros(self._n) if armature_kgm2 is None else np.asarray(armature_kgm2, float)
        )
        self._friction = list(friction) if friction is not None else []
        self.q_full = np.zeros(len(self.joint_names))
        self.qd_full = np.zeros(len(self.joint_names))
        self._tau = np.zeros(self._n)

    @property
    def n(self) -> int:
        return self._n

    def set_state(self, q_rad: FloatArray, qd_rad_s: FloatArray) -> None:
        """Whole measured device state (device joint order); gives passive joints' positions."""
        self.q_full[:] = q_rad
        self.qd_full[:] = qd_rad_s

    def _full(self, q_act: FloatArray, qd_act: FloatArray | None) -> None:
        self.q_full[self.act_idx] = q_act
        if qd_act is not None:
            self.qd_full[self.act_idx] = qd_act

    def inverse_dynamics(
        self, q_rad: FloatArray, qd_rad_s: FloatArray, qdd_rad_s2: FloatArray
    ) -> FloatArray:
        self._full(q_rad, qd_rad_s)
        tau = self._tau
        tau.fill(0.0)
        for chain, dev, in_act, out in self._legs:
            qdd = np.zeros(dev.size)
            qdd[in_act] = qdd_rad_s2[out]
            t = chain.inverse_dynamics(self.q_full[dev], self.qd_full[dev], qdd)
            tau[out] = np.asarray(t)[in_act]
        tau += self.armature_kgm2 * qdd_rad_s2
        return tau

    def gravity_torque(self, q_rad: FloatArray) -> FloatArray:
        self._full(q_rad, None)
        tau = self._tau
        tau.fill(0.0)
        for chain, dev, in_act, out in self._legs:
            tau[out] = np.asarray(chain.gravity_torque(self.q_full[dev]))[in_act]
        return tau

    def mass_matrix(self, q_rad: FloatArray) -> FloatArray:
        self._full(q_rad, None)
        m = np.diag(self.armature_kgm2.astype(float))
        for chain, dev, in_act, out in self._legs:
            mc = np.asarray(chain.mass_matrix(self.q_full[dev]))
            m[np.ix_(out, out)] += mc[np.ix_(in_act, in_act)]
        return m

    def friction_torque(self, qd_rad_s: FloatArray) -> FloatArray:
        tau = np.zeros(self._n)
        for i, f in enumerate(self._friction):
            if f is not None:
                tau[i] = f(float(qd_rad_s[i]))
        return tau


def device_model(profile: Any, patient: Any = None, *, with_patient: bool = True) -> DeviceModel:
    """Build the model of a `therapy.devices` profile (exo + patient limbs, or the exo alone)."""
    legs = ("left", "right")
    leg_names = tuple(profile.leg_joint_names)
    joint_names = [f"{s}_{j}" for s in legs for j in leg_names]
    actuated_legs = getattr(profile, "actuated_legs", "both")
    affected = _get(patient, "affected_side", "right") if patient is not None else "right"
    act_sides = (
        legs if actuated_legs == "both" else ((affected,) if affected in legs else ("right",))
    )
    actuated = [
        f"{s}_{js.name}" for s in legs if s in act_sides for js in profile.joints if js.actuated
    ]
    chains = {}
    for side in legs:
        chain = profile.chain(patient if with_patient else None, side=side)
        chains[side] = chain
    armature = []
    friction: list[Callable[[float], float] | None] = []
    for s in legs:
        if s not in act_sides:
            continue
        for js in profile.joints:
            if not js.actuated:
                continue
            act = js.actuator
            armature.append(
                0.0 if act is None else float(act.gear_ratio) ** 2 * float(act.rotor_inertia_kgm2)
            )
            friction.append(_friction_fn(getattr(js, "friction", None)))
    return DeviceModel(
        joint_names,
        actuated,
        chains,
        {s: leg_names for s in legs},
        armature_kgm2=np.array(armature),
        friction=friction,
    )


def _get(obj: Any, key: str, default: Any) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(key, default)
    return getattr(obj, key, default)


def _friction_fn(spec: Any) -> Callable[[float], float] | None:
    if spec is None:
        return None
    if hasattr(spec, "torque_nm"):
        return lambda w: float(spec.torque_nm(w))
    return None
