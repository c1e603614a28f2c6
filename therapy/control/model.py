"""The rigid-body model a controller uses: one D-H chain per leg, seen from the actuated joints.

Controllers work on the actuated joints only; a chain may also have passive joints:

- *coupled* passive joints (full-7dof's knee displacement, a function of the knee angle, paper
  002 eq. 1) follow their driver: q_p = f(q_d), q̇_p = f'·q̇_d, q̈_p = f''·q̇_d² + f'·q̈_d, and
  their generalised force reaches the driver by virtual work (τ_d += f'·τ_p);
- other passive joints take the measured position (`DeviceModel.set_state`) and zero
  acceleration.

Reflected rotor inertia (gear² · J_rotor, MuJoCo's armature) is added to the actuated joints,
and joint springs (τ = −k(q − q_rest), paper 003's knee spring) are part of the model, so that
``inverse_dynamics`` is the torque the *motor* must give. Every method accepts one sample (n,)
or a block (T, n) of samples (vectorised over T).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from therapy.control._base import FloatArray
from therapy.friction import StribeckFriction


class _Chain(Protocol):
    @property
    def n(self) -> int: ...

    def inverse_dynamics(self, q: Any, qd: Any, qdd: Any) -> FloatArray: ...


@dataclasses.dataclass(frozen=True)
class Coupling:
    """Passive chain joint ``passive`` = f(chain joint ``driver``)."""

    passive: int
    driver: int
    f: Callable[[FloatArray], FloatArray]
    h: float = 1e-4  # step of the central differences for f', f''

    def derivatives(self, x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        f0 = np.asarray(self.f(x), dtype=np.float64)
        fp = np.asarray(self.f(x + self.h), dtype=np.float64)
        fm = np.asarray(self.f(x - self.h), dtype=np.float64)
        return f0, (fp - fm) / (2.0 * self.h), (fp - 2.0 * f0 + fm) / (self.h * self.h)


@dataclasses.dataclass
class _Leg:
    chain: _Chain
    dev: np.ndarray  # chain joint → device joint index
    act_chain: np.ndarray  # chain indices of actuated joints
    act_out: np.ndarray  # their positions among the actuated joints
    couplings: tuple[Coupling, ...]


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
        spring_k_nm_per_rad: FloatArray | None = None,
        spring_rest_rad: FloatArray | None = None,
        friction: Callable[[FloatArray], FloatArray] | None = None,
        couplings: Mapping[str, Sequence[Coupling]] | None = None,
    ) -> None:
        self.joint_names = tuple(joint_names)
        self.actuated_joint_names = tuple(actuated_joint_names)
        self._n = len(self.actuated_joint_names)
        idx = {name: i for i, name in enumerate(self.joint_names)}
        self.act_idx = np.array([idx[a] for a in self.actuated_joint_names], dtype=np.intp)
        act_pos = {a: i for i, a in enumerate(self.actuated_joint_names)}
        self._legs: list[_Leg] = []
        for side, chain in chains.items():
            names = [f"{side}_{j}" for j in chain_joint_names[side]]
            act_chain = [i for i, nm in enumerate(names) if nm in act_pos]
            if not act_chain:  # a leg the device does not drive (fixed-base legs: independent)
                continue
            self._legs.append(
                _Leg(
                    chain,
                    np.array([idx[nm] for nm in names], dtype=np.intp),
                    np.array(act_chain, dtype=np.intp),
                    np.array([act_pos[names[i]] for i in act_chain], dtype=np.intp),
                    tuple((couplings or {}).get(side, ())),
                )
            )
        n = self._n
        self.armature_kgm2 = (
            np.zeros(n) if armature_kgm2 is None else np.asarray(armature_kgm2, float)
        )
        self.spring_k = (
            np.zeros(n) if spring_k_nm_per_rad is None else np.asarray(spring_k_nm_per_rad, float)
        )
        self.spring_rest = (
            np.zeros(n) if spring_rest_rad is None else np.asarray(spring_rest_rad, float)
        )
        self.friction = friction  # vectorised: joint speeds (n,) → friction torque (n,)
        self.q_full = np.zeros(len(self.joint_names))
        self.qd_full = np.zeros(len(self.joint_names))
        #: some chain joint is neither actuated nor coupled: it takes the measured state
        #: (`set_state`), which is otherwise never read
        self.uses_measured_state = any(
            set(range(leg.dev.size))
            - set(leg.act_chain.tolist())
            - {c.passive for c in leg.couplings}
            for leg in self._legs
        )

    @property
    def n(self) -> int:
        return self._n

    def set_state(self, q_rad: FloatArray, qd_rad_s: FloatArray) -> None:
        """Whole measured device state (device joint order): positions of passive joints.

        Kept by reference (no copy per tick); the model never writes into these arrays."""
        self.q_full = q_rad
        self.qd_full = qd_rad_s

    def _leg_arrays(
        self, leg: _Leg, q: FloatArray, qd: FloatArray, qdd: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        shape = q.shape[:-1] + (leg.dev.size,)
        lq = np.broadcast_to(self.q_full[leg.dev], shape).copy()
        lqd = np.broadcast_to(self.qd_full[leg.dev], shape).copy()
        lqdd = np.zeros(shape)
        lq[..., leg.act_chain] = q[..., leg.act_out]
        lqd[..., leg.act_chain] = qd[..., leg.act_out]
        lqdd[..., leg.act_chain] = qdd[..., leg.act_out]
        for c in leg.couplings:
            x, xd, xdd = lq[..., c.driver], lqd[..., c.driver], lqdd[..., c.driver]
            f0, f1, f2 = c.derivatives(x)
            lq[..., c.passive] = f0
            lqd[..., c.passive] = f1 * xd
            lqdd[..., c.passive] = f2 * xd * xd + f1 * xdd
        return lq, lqd, lqdd

    def inverse_dynamics(
        self, q_rad: FloatArray, qd_rad_s: FloatArray, qdd_rad_s2: FloatArray
    ) -> FloatArray:
        """Motor torque at the actuated joints for q, q̇, q̈ ((n,) or (T, n))."""
        q = np.asarray(q_rad, dtype=np.float64)
        qd = np.asarray(qd_rad_s, dtype=np.float64)
        qdd = np.asarray(qdd_rad_s2, dtype=np.float64)
        tau = np.zeros(q.shape)
        for leg in self._legs:
            lq, lqd, lqdd = self._leg_arrays(leg, q, qd, qdd)
            t = np.asarray(leg.chain.inverse_dynamics(lq, lqd, lqdd), dtype=np.float64)
            for c in leg.couplings:  # virtual work of the passive joint's force on its driver
                t[..., c.driver] += c.derivatives(lq[..., c.driver])[1] * t[..., c.passive]
            tau[..., leg.act_out] = t[..., leg.act_chain]
        tau += self.armature_kgm2 * qdd
        tau += self.spring_k * (q - self.spring_rest)
        return tau

    def gravity_torque(self, q_rad: FloatArray) -> FloatArray:
        """Static torque: gravity (and springs) at q, at rest."""
        z = np.zeros(np.shape(q_rad))
        return self.inverse_dynamics(q_rad, z, z)

    def mass_matrix(self, q_rad: FloatArray) -> FloatArray:
        """Joint-space inertia of the actuated joints at q (n, n): Jᵀ M_leg J per leg, J the
        Jacobian of the leg's joints w.r.t. the actuated ones (coupled joints: f'), + armature.
        A block q (T, n) gives (T, n, n) (one vectorised call per leg)."""
        q = np.asarray(q_rad, dtype=np.float64)
        if q.ndim == 2:
            return self._mass_matrix_block(q)
        n = self._n
        m = np.diag(self.armature_kgm2.astype(np.float64))
        z = np.zeros(n)
        for leg in self._legs:
            lq, _, _ = self._leg_arrays(leg, q, z, z)
            mc = getattr(leg.chain, "mass_matrix", None)
            if mc is None:
                raise ValueError("the chain has no mass_matrix")
            ml = np.asarray(mc(lq), dtype=np.float64)
            jac = np.zeros((leg.dev.size, n))
            jac[leg.act_chain, leg.act_out] = 1.0
            for c in leg.couplings:
                jac[c.passive] = c.derivatives(lq[c.driver : c.driver + 1])[1][0] * jac[c.driver]
            m += jac.T @ ml @ jac
        return np.asarray(0.5 * (m + m.T))

    def _mass_matrix_block(self, q: FloatArray) -> FloatArray:
        t_n, n = q.shape[0], self._n
        m = np.zeros((t_n, n, n))
        m[:, np.arange(n), np.arange(n)] = self.armature_kgm2
        z = np.zeros_like(q)
        for leg in self._legs:
            lq, _, _ = self._leg_arrays(leg, q, z, z)
            mc = getattr(leg.chain, "mass_matrix", None)
            if mc is None:
                raise ValueError("the chain has no mass_matrix")
            ml = np.asarray(mc(lq), dtype=np.float64).reshape(t_n, leg.dev.size, leg.dev.size)
            jac = np.zeros((t_n, leg.dev.size, n))
            jac[:, leg.act_chain, leg.act_out] = 1.0
            for c in leg.couplings:
                fp = c.derivatives(lq[:, c.driver])[1]
                jac[:, c.passive] = fp[:, None] * jac[:, c.driver]
            m += np.swapaxes(jac, 1, 2) @ ml @ jac
        return np.asarray(0.5 * (m + np.swapaxes(m, 1, 2)))

    def friction_torque(self, qd_rad_s: FloatArray) -> FloatArray:
        """Joint friction torque opposing q̇ (what the motor must add to overcome it)."""
        if self.friction is None:
            return np.zeros(np.shape(qd_rad_s))
        return np.asarray(self.friction(qd_rad_s), dtype=np.float64)


def _get(obj: Any, key: str, default: Any) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(key, default)
    return getattr(obj, key, default)


def _exo_only(profile: Any, chain: Any, patient: Any) -> Any:
    """The chain with only the exoskeleton's link masses (human share removed, same shape)."""
    bodies = profile.segment_bodies(patient)
    links = []
    for link, js in zip(chain.links, profile.joints, strict=True):
        exo = sum(float(bodies[s]["exo_mass_kg"]) for s in js.segments)
        tot = exo + sum(float(bodies[s]["human_mass_kg"]) for s in js.segments)
        frac = exo / tot if tot > 0 else 0.0
        links.append(
            dataclasses.replace(
                link, mass=link.mass * frac, inertia=np.asarray(link.inertia) * frac
            )
        )
    return chain.with_links(links)


def device_model(
    profile: Any,
    patient: Any = None,
    *,
    with_patient: bool = True,
    friction: bool = True,
    coupling_fns: Mapping[str, Callable[[FloatArray], FloatArray]] | None = None,
    actuated_joint_names: Sequence[str] | None = None,
) -> DeviceModel:
    """The model of a `therapy.devices` profile: exo + patient limbs, or the exo alone.

    ``coupling_fns`` (side → f(q_knee) in m) replaces the profile's knee-displacement curve, e.g.
    with the one a simulator or a calibrated device really follows. ``actuated_joint_names``:
    the joints the device really drives when not the profile's own set (e.g. one leg of a
    two-leg device in the hemiplegic setting); a leg it does not drive is left out.
    """
    legs = ("left", "right")
    leg_names = tuple(profile.leg_joint_names)
    joint_names = [f"{s}_{j}" for s in legs for j in leg_names]
    affected = _get(patient, "affected_side", "right") if patient is not None else "right"
    actuated = (
        list(actuated_joint_names)
        if actuated_joint_names is not None
        else list(profile.actuated_joint_names(affected if affected in legs else "right"))
    )
    chains = {}
    couplings: dict[str, list[Coupling]] = {}
    for side in legs:
        chain = profile.chain(patient, side=side)
        chains[side] = chain if with_patient else _exo_only(profile, chain, patient)
        cs = []
        for i, js in enumerate(profile.joints):
            if getattr(js, "coupling", "") == "knee_eq1":
                fn = (coupling_fns or {}).get(side, profile.knee_displacement_m)
                cs.append(Coupling(i, leg_names.index("knee_flexion"), fn))
        couplings[side] = cs
    spec = {js.name: js for js in profile.joints}
    armature, k, rest = [], [], []
    fric = []
    for name in actuated:
        js = spec[name.split("_", 1)[1]]
        act = js.actuator
        armature.append(0.0 if act is None else float(act.reflected_inertia_kgm2))
        k.append(float(getattr(js, "spring_k_nm_per_rad", 0.0) or 0.0))
        rest.append(float(getattr(js, "spring_rest_rad", 0.0) or 0.0))
        fric.append(js.friction)
    return DeviceModel(
        joint_names,
        actuated,
        chains,
        {s: leg_names for s in legs},
        armature_kgm2=np.array(armature),
        spring_k_nm_per_rad=np.array(k),
        spring_rest_rad=np.array(rest),
        friction=StribeckFriction(fric).torque_nm if friction and fric else None,
        couplings=couplings,
    )


class DecimatedModel:
    """Evaluates the (slow) gravity model every ``every_ticks`` calls, extrapolated between.

    For the interaction modes (transparent, assist, resist, mirror) and the stop controller,
    where the torque is a gravity (+ friction) compensation at the *measured* pose that cannot
    be computed ahead: G(q) changes slowly against a 1 kHz tick, so a linear extrapolation from
    the last two evaluations (every 10 ms: error ≈ ½·G̈·Δt², < 0.1 N·m in gait) replaces ten
    rigid-body recursions. Inverse dynamics and the mass matrix pass straight through.
    """

    def __init__(self, model: DeviceModel, every_ticks: int = 10, phase: int = 0) -> None:
        """``phase``: the first interval is ``every_ticks − phase`` ticks (two models of one
        loop with different phases never evaluate in the same tick)."""
        if every_ticks < 1:
            raise ValueError(f"every_ticks must be ≥ 1, got {every_ticks}")
        if not 0 <= phase < every_ticks:
            raise ValueError(f"phase must be within 0..{every_ticks - 1}, got {phase}")
        self.model = model
        self.every_ticks = every_ticks
        self.phase = phase
        self._next = every_ticks
        self._count = 0
        self._g0 = np.zeros(model.n)
        self._g1 = np.zeros(model.n)
        self._slope = np.zeros(model.n)
        self._out = np.zeros(model.n)
        self._have = 0
        self.friction = model.friction
        self.armature_kgm2 = model.armature_kgm2

    @property
    def n(self) -> int:
        return self.model.n

    def set_state(self, q_rad: FloatArray, qd_rad_s: FloatArray) -> None:
        self.model.set_state(q_rad, qd_rad_s)

    def reset(self) -> None:
        self._have = 0
        self._count = 0

    def gravity_torque(self, q_rad: FloatArray) -> FloatArray:
        if self._have == 0 or self._count >= self._next:
            self._g0[:] = self._g1
            self._g1[:] = self.model.gravity_torque(q_rad)
            if self._have:
                np.subtract(self._g1, self._g0, out=self._slope)
                self._slope /= self._count
            self._next = self.every_ticks if self._have else self.every_ticks - self.phase
            self._have = min(self._have + 1, 2)
            self._count = 0
            self._out[...] = self._g1
        else:  # G₁ + slope·count, one step at a time
            self._out += self._slope
        self._count += 1
        return self._out

    def inverse_dynamics(
        self, q_rad: FloatArray, qd_rad_s: FloatArray, qdd_rad_s2: FloatArray
    ) -> FloatArray:
        return self.model.inverse_dynamics(q_rad, qd_rad_s, qdd_rad_s2)

    def mass_matrix(self, q_rad: FloatArray) -> FloatArray:
        return self.model.mass_matrix(q_rad)

    def friction_torque(self, qd_rad_s: FloatArray) -> FloatArray:
        return self.model.friction_torque(qd_rad_s)
