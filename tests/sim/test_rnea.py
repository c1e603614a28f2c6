"""Prescribed swing-leg motion: MuJoCo's joint torques equal therapy's RNEA on the same patient."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

import sim
from therapy.devices import list_devices, load_device

PATIENT = {"height_m": 1.70, "mass_kg": 70.0}


@pytest.mark.parametrize("device", list_devices())
def test_mj_inverse_equals_therapy_rnea(device: str) -> None:
    profile = load_device(device)
    # rigid-body comparison: friction and springs off (they are not in RNEA); the rotor
    # inertia (armature) is, in MuJoCo, part of M — RNEA + J·N²·qdd is the motor's view
    exo = sim.SimulatedExo(device, PATIENT, "suspended", friction=False, spring=False)
    m, d = exo.model, exo.data
    qadr = np.array([m.joint(j).qposadr[0] for j in exo.joint_names])
    dadr = np.array([m.joint(j).dofadr[0] for j in exo.joint_names])
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT  # no coupling/limit forces
    n = profile.n
    t = np.linspace(0.0, 1.0, 25)
    rng = np.random.default_rng(7)
    for side in ("left", "right"):
        chain = profile.chain(PATIENT, side=side)
        idx = [exo.joint_names.index(f"{side}_{j}") for j in profile.leg_joint_names]
        lo = np.array([exo.spec.joints[exo.joint_names[i]].range[0] for i in idx])
        hi = np.array([exo.spec.joints[exo.joint_names[i]].range[1] for i in idx])
        # a smooth swing: each joint oscillates inside its range
        amp, w, ph = 0.4 * (hi - lo), rng.uniform(3.0, 8.0, n), rng.uniform(0, 2 * math.pi, n)
        mid = 0.5 * (hi + lo)
        q = mid + amp * np.sin(np.outer(t, w) + ph)
        qd = amp * w * np.cos(np.outer(t, w) + ph)
        qdd = -amp * w**2 * np.sin(np.outer(t, w) + ph)
        tau_rnea = chain.inverse_dynamics(q, qd, qdd)
        armature = m.dof_armature[dadr[idx]]
        for k in range(len(t)):
            mujoco.mj_resetData(m, d)
            d.qpos[qadr[idx]] = q[k]
            d.qvel[dadr[idx]] = qd[k]
            d.qacc[dadr[idx]] = qdd[k]
            mujoco.mj_inverse(m, d)
            tau_mj = d.qfrc_inverse[dadr[idx]]
            np.testing.assert_allclose(tau_mj, tau_rnea[k] + armature * qdd[k], atol=1e-6, rtol=0)
    rotors = [j.actuator.rotor_inertia_kgm2 for j in profile.joints if j.actuator is not None]
    assert np.any(m.dof_armature > 0) == any(r > 0 for r in rotors)


def test_actuator_torque_reproduces_prescribed_motion() -> None:
    """Forward check: commanding RNEA + armature torque through the motors (and the patient
    silent) gives the prescribed acceleration — the actuator path (gear, ctrl) is exact."""
    device = "treadmill-3dof"
    profile = load_device(device)
    exo = sim.SimulatedExo(
        device, PATIENT, "suspended", friction=False, spring=False, intent="none"
    )
    m, d = exo.model, exo.data
    qadr = np.array([m.joint(j).qposadr[0] for j in exo.joint_names])
    dadr = np.array([m.joint(j).dofadr[0] for j in exo.joint_names])
    chain = profile.chain(PATIENT, side="right")
    idx = [exo.joint_names.index(f"right_{j}") for j in profile.leg_joint_names]
    q = np.array([0.4, 0.7, -0.1])
    qd = np.array([1.0, -2.0, 0.5])
    qdd = np.array([3.0, -5.0, 8.0])
    d.qpos[qadr[idx]] = q
    d.qvel[dadr[idx]] = qd
    mujoco.mj_forward(m, d)
    tau = chain.inverse_dynamics(q, qd, qdd) + m.dof_armature[dadr[idx]] * qdd
    cmd = np.zeros(len(exo.actuated_joint_names))
    for j, name in zip(idx, profile.leg_joint_names, strict=True):
        cmd[exo.actuated_joint_names.index(f"right_{name}")] = tau[idx.index(j)]
    exo.command(cmd)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qacc[dadr[idx]], qdd, atol=1e-6)
    np.testing.assert_allclose(d.qfrc_actuator[dadr[idx]], tau, atol=1e-9)
