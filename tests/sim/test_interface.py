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
    # the shortcut is taken where no contact is the rule; the product gives the same zeros
    assert up._airborne and not exo._airborne
    up._airborne = False
    s2 = up.read()
    for a, b in zip(_fields(s), _fields(s2), strict=True):
        assert a.shape == b.shape
        np.testing.assert_array_equal(a, b)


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


def _state_rows(exo: sim.SimulatedExo, ticks: int, seed: int) -> list[tuple]:
    """Every read of ``ticks`` ticks under random torques (some beyond the peaks), with
    its faults; the same seed gives the same commands."""
    rng = np.random.default_rng(seed)
    peak = exo.peak_torque_nm
    rows = []
    exo.start()
    for k in range(ticks):
        s = exo.read()
        rows.append((s.t_s, s.harness_n, s.faults, *(a.copy() for a in _fields(s))))
        u = rng.uniform(-1.3, 1.3, peak.size) * peak  # ~1/4 of the joints beyond their peak
        if k % 5 == 0:
            u = u[::-1].copy()[::-1]  # a strided view of a copy: not the contiguous fast case
        exo.command(u if k % 7 else u.tolist())
        exo.advance()
    return rows


def _assert_same_rows(a: list[tuple], b: list[tuple]) -> None:
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        assert ra[:3] == rb[:3]
        for x, y in zip(ra[3:], rb[3:], strict=True):
            assert x.shape == y.shape and x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize(
    ("device", "scenario"),
    [("treadmill-3dof", "treadmill"), ("full-7dof", "treadmill"), ("full-7dof", "suspended")],
)
def test_the_plain_read_path_gives_the_general_paths_states_bit_for_bit(
    device: str, scenario: str
) -> None:
    """Without noise or quantisation ``read`` copies preallocated views, and where the
    patient drives every joint its torques are a copy of its servos' forces; forcing the
    general paths (gather by index arrays, one product for both torques) on a twin with the
    same seed gives identical states and faults over 600 ticks, and so identical physics."""
    plain = sim.SimulatedExo(device, PATIENT, scenario, seed=5, visuals=False)
    general = sim.SimulatedExo(device, PATIENT, scenario, seed=5, visuals=False)
    assert plain._plain
    assert plain._pat_every_joint == (device == "treadmill-3dof")
    general._plain = general._pat_every_joint = False
    rows_plain, rows_general = _state_rows(plain, 600, 1), _state_rows(general, 600, 1)
    _assert_same_rows(rows_plain, rows_general)
    assert any(r[2] for r in rows_plain)  # torque_limit faults happened
    np.testing.assert_array_equal(plain.data.qpos, general.data.qpos)


def test_no_two_fields_of_one_state_share_memory() -> None:
    exo = sim.SimulatedExo("full-7dof", PATIENT, "treadmill", visuals=False)
    exo.start()
    for _ in range(300):
        exo.advance()
    arrays = _fields(exo.read())
    assert exo.data.ncon > 0
    for i, a in enumerate(arrays):
        for b in arrays[i + 1 :]:
            assert not np.shares_memory(a, b)


def test_command_writes_torque_over_gear_exactly_and_checks_it() -> None:
    """The motor-side ctrl is τ · (1/gear) bit for bit (one exact product), from arrays,
    strided views and lists; a non-finite torque is refused before anything is written."""
    exo = sim.SimulatedExo("full-7dof", PATIENT, "suspended", visuals=False)
    exo.start()
    n = len(exo.actuated_joint_names)
    inv_gear = 1.0 / exo._gear
    rng = np.random.default_rng(2)
    for scale in (1e-300, 1e-3, 1.0, 50.0, 1e6):
        wide = rng.normal(0.0, scale, (n, 3))
        for tau in (wide[:, 0].copy(), wide[:, 1], wide[:, 2].tolist(), -np.zeros(n)):
            exo.command(tau)
            np.testing.assert_array_equal(
                exo.data.ctrl[:n], np.asarray(tau, dtype=float) * inv_gear
            )
    exo.command(np.full(n, 1e308))  # finite, though its sum overflows: checked element-wise
    np.testing.assert_array_equal(exo.data.ctrl[:n], 1e308 * inv_gear)
    before = exo.data.ctrl[:n].copy()
    for bad in (np.nan, np.inf, -np.inf):
        tau = np.ones(n)
        tau[n // 2] = bad
        with pytest.raises(ValueError, match="finite"):
            exo.command(tau)
    np.testing.assert_array_equal(exo.data.ctrl[:n], before)


def test_saturation_is_checked_joint_by_joint_and_reported_on_each_onset() -> None:
    """A torque above the smallest peak but within its own joint's is no fault; each joint's
    fault comes when it starts saturating (value and limit as floats), not while it stays
    there, and again after it came back within its peak."""
    exo = sim.SimulatedExo("full-7dof", PATIENT, "suspended", visuals=False)
    exo.start()
    peak = exo.peak_torque_nm
    names = exo.actuated_joint_names
    big, small = int(np.argmax(peak)), int(np.argmin(peak))
    assert peak[big] > peak[small]

    def faults_after(tau: np.ndarray) -> list[tuple[str, float, float]]:
        exo.command(tau)
        exo.advance()
        return [(f.joint, f.value, f.limit) for f in exo.read().faults]  # type: ignore[misc]

    tau = np.zeros(peak.size)
    tau[big] = 0.5 * (peak[big] + peak[small])  # above the smallest peak, within its own
    assert faults_after(tau) == []
    tau[big] = -1.5 * peak[big]
    got = faults_after(tau)
    assert got == [(names[big], -1.5 * peak[big], peak[big])]
    assert all(type(x) is float for _, *vals in got for x in vals)
    tau[small] = 2.0 * peak[small]
    assert faults_after(tau) == [(names[small], 2.0 * peak[small], peak[small])]  # only new
    assert faults_after(tau) == []  # held: no repeat
    tau[big] = 0.0
    assert faults_after(tau) == []  # one joint back within its peak
    tau[big] = peak[big] * 1.01
    assert faults_after(tau) == [(names[big], peak[big] * 1.01, peak[big])]  # a new onset
    assert faults_after(np.zeros(peak.size)) == []
    assert not exo._sat_any


@pytest.mark.parametrize("event", ["pause", "estop", "planned stop"])
def test_a_timed_belt_gets_its_scheduled_speed_every_tick(event: str) -> None:
    """The belt's speed is cached over its schedule's constant part; a twin that evaluates
    the schedule every tick walks identically through the start ramp, the plateau and, from
    inside the plateau, a pause and resume (`set_belt_rate`), an e-stop (`stop_belt`) or the
    planned stop."""
    kw = {
        "gait_speed": "Free",
        "gait_blend_in_s": 0.3,
        "belt_start_s": 0.1,
        "belt_stop_at_s": 0.9 if event == "planned stop" else 3.0,
        "seed": 4,
    }
    cached = sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill", visuals=False, **kw)
    every = sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill", visuals=False, **kw)
    assert cached._belt_timed
    steady = 0
    for k in range(1500):
        for exo in (cached, every):
            if event == "pause" and k == 900:
                exo.set_belt_rate(0.0, 0.2)
            if event == "pause" and k == 1200:
                exo.set_belt_rate(1.0, 0.2)
            if event == "estop" and k == 900:
                exo.stop_belt(0.2)
        steady += cached.t_s < cached._belt_steady_until
        every._belt_unsteady()
        cached.advance()
        every.advance()
        np.testing.assert_array_equal(cached.data.qpos, every.data.qpos)
        np.testing.assert_array_equal(cached.data.qvel, every.data.qvel)
    assert 450 < steady < 550  # the plateau from 0.4 s to the event at 0.9 s
    v_end = cached.belt_speed_m_s(cached.t_s)
    assert v_end == 0.0 if event != "pause" else v_end > 0.5 * cached.spec.belt_speed_m_s
