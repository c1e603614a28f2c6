"""``read()`` hands out this tick's own arrays, equal to MuJoCo's data (the cheap paths of the
per-tick interface: preallocated views, the no-contact shortcut, one product for GRF/CoP)."""

from __future__ import annotations

import numpy as np
import pytest

import sim

PATIENT = {"height_m": 1.70, "mass_kg": 70.0}


def _fields(s: object) -> list[np.ndarray]:
    names = ("q_rad", "qd_rad_s", "tau_nm", "plantar_n", "grf_n", "cop_m", "tau_patient_nm")
    return [getattr(s, n) for n in names]


@pytest.mark.parametrize("scenario", ["treadmill", "suspended"])
def test_states_kept_across_ticks_keep_their_values(scenario: str) -> None:
    """A consumer may keep a state (telemetry, the emulated drives): the next read or step
    must not change it, and no two states share memory."""
    exo = sim.SimulatedExo("treadmill-3dof", PATIENT, scenario, visuals=False)
    exo.start()
    for _ in range(300):
        exo.advance()
    first = exo.read()
    kept = [a.copy() for a in _fields(first)]
    for _ in range(50):
        exo.command(np.full(len(exo.actuated_joint_names), 5.0))
        exo.advance()
    second = exo.read()
    for a, b, c in zip(_fields(first), kept, _fields(second), strict=True):
        np.testing.assert_array_equal(a, b)
        assert not np.shares_memory(a, c)
    assert np.abs(second.q_rad - first.q_rad).max() > 1e-4


def test_read_equals_mujoco_data_with_and_without_contact() -> None:
    exo = sim.SimulatedExo("full-7dof", PATIENT, "treadmill", visuals=False)
    exo.start()
    for _ in range(400):
        exo.advance()
    m, d = exo.model, exo.data
    s = exo.read()
    assert d.ncon > 0
    np.testing.assert_array_equal(s.q_rad, d.qpos[exo._qadr])
    np.testing.assert_array_equal(s.qd_rad_s, d.qvel[exo._dadr])
    np.testing.assert_array_equal(s.plantar_n.ravel(), d.sensordata[: s.plantar_n.size])
    np.testing.assert_allclose(s.grf_n, s.plantar_n.sum(axis=1), rtol=1e-12)
    for foot, side in enumerate(("left", "right")):
        xy = exo.spec.legs[side].taxel_foot_m
        f = s.plantar_n[foot]
        want = (f @ xy) / f.sum() if f.sum() > 5.0 else np.zeros(2)
        np.testing.assert_allclose(s.cop_m[foot], want, atol=1e-12)
    # device torque: motor force × gear on the actuated joints, 0 elsewhere
    tau = np.zeros(len(exo.joint_names))
    for i, name in enumerate(exo.actuated_joint_names):
        a = m.actuator(i)
        assert m.actuator_trnid[a.id, 0] == m.joint(name).id
        tau[exo.joint_names.index(name)] = d.actuator_force[a.id] * m.actuator_gear[a.id, 0]
    np.testing.assert_allclose(s.tau_nm, tau, atol=1e-9)
    # suspended: no contact, the shortcut gives zeros of the right shapes
    up = sim.SimulatedExo("full-7dof", PATIENT, "suspended", visuals=False)
    up.advance()
    s = up.read()
    assert up.data.ncon == 0
    assert s.plantar_n.shape == (2, 6) and s.grf_n.shape == (2,) and s.cop_m.shape == (2, 2)
    assert not s.plantar_n.any() and not s.grf_n.any() and not s.cop_m.any()


def test_patient_targets_follow_the_gait_table_every_tick() -> None:
    """The table row written in ``advance`` is the row ``ctrl_ref`` gives at that tick."""
    exo = sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill", visuals=False)
    assert exo._pat_tab is not None
    for _ in range(1500):
        t = exo.t_s
        exo.advance()
        np.testing.assert_array_equal(
            exo.data.ctrl[exo._pat_slice], exo.patient.ctrl_ref(t)[exo._pat_pos]
        )
