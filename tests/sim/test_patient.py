"""The simulated patient: strength, intent (lag, variability, recorded), spasticity, fatigue."""

from __future__ import annotations

import numpy as np
import pytest

import sim
from sim import HoldPose, SimulatedPatient
from tests.sim._walk import pd_gains

NAMES = ("left_hip_flexion", "left_knee_flexion", "right_hip_flexion", "right_knee_flexion")


def _patient(**kw: object) -> SimulatedPatient:
    args: dict = {
        "intent": HoldPose(np.zeros(4)),
        "strength": np.ones(4),
        "spasticity": np.zeros(4),
        "rng": np.random.default_rng(0),
    }
    args.update(kw)
    return SimulatedPatient(NAMES, 70.0, **args)


def test_strength_scales_the_voluntary_torque() -> None:
    q, qd = np.full(4, 0.05), np.zeros(4)
    full = _patient().torque_nm(0.0, q, qd).copy()
    half = _patient(strength=np.full(4, 0.5)).torque_nm(0.0, q, qd)
    none = _patient(strength=np.zeros(4)).torque_nm(0.0, q, qd)
    np.testing.assert_allclose(half, 0.5 * full)
    assert np.all(none == 0.0) and np.all(full < 0.0)  # pulls back toward the intent
    big = _patient().torque_nm(0.0, np.full(4, 3.0), qd)
    np.testing.assert_allclose(np.abs(big), _patient().max_torque_nm)  # saturates


def test_spasticity_resists_fast_stretch_only() -> None:
    p = _patient(intent=None, spasticity=np.ones(4))
    slow = p.torque_nm(0.0, np.zeros(4), np.full(4, 0.2)).copy()
    fast = p.torque_nm(0.0, np.zeros(4), np.array([2.0, -2.0, 2.0, -2.0]))
    assert np.all(slow == 0.0)  # below the stretch-reflex threshold
    assert np.all(fast * np.array([2.0, -2.0, 2.0, -2.0]) < 0.0)  # opposes the motion


def test_fatigue_lowers_strength_with_effort() -> None:
    p = _patient(fatigue_per_min=5.0)
    q, qd = np.full(4, 1.0), np.zeros(4)  # hard pull: full voluntary torque
    first = np.abs(p.torque_nm(0.0, q, qd)).copy()
    for i in range(6_000):  # six seconds at full effort: rate 5/min × 0.1 min = 0.5
        p.torque_nm(i * 1e-3, q, qd)
    later = np.abs(p.torque_nm(6.0, q, qd))
    # effort counts the torque produced, so a sustained maximal pull decays as exp(−rate·t)
    np.testing.assert_allclose(later / first, np.exp(-0.5), rtol=0.02)


@pytest.mark.parametrize("strength_pct", [100.0, 40.0, 0.0])
def test_mujoco_servos_equal_the_patient_model(strength_pct: float) -> None:
    """The simulator runs the patient's PD as MuJoCo servos: their torque equals the numpy
    reference ``SimulatedPatient.torque_nm`` at the same state (saturation included)."""
    exo = sim.SimulatedExo(
        "full-7dof", scenario="treadmill", strength_pct=strength_pct, spasticity=0.5, seed=4
    )
    rng = np.random.default_rng(1)
    for _sample in range(5):
        for _ in range(97):
            exo.advance()
        q, qd = exo.data.qpos[exo._qadr].copy(), exo.data.qvel[exo._dadr].copy()
        qd += rng.normal(0.0, 1.0, qd.shape)  # fast enough for the spastic catch
        exo.data.qvel[exo._dadr] = qd
        t = exo.t_s
        exo.advance()  # the servo torque of this step is computed from (t, q, qd)
        got = exo.read().tau_patient_nm
        ref = exo.patient.torque_nm(t, q, qd)
        np.testing.assert_allclose(got, ref, atol=1e-9)


def test_intent_lag_and_seeded_variability() -> None:
    exo = sim.SimulatedExo("treadmill-3dof", scenario="treadmill")
    ref = exo.gait_reference()
    lagged = SimulatedPatient(
        exo.joint_names,
        70.0,
        intent=ref,
        strength=np.ones(6),
        spasticity=np.zeros(6),
        rng=np.random.default_rng(0),
        phase_lag_s=0.1,
    )
    q_now = np.zeros(6)
    qd, qdd = np.zeros(6), np.zeros(6)
    ref.sample_into(0.4, q_now, qd, qdd)
    np.testing.assert_allclose(lagged.reference(0.5)[0], q_now, atol=2e-3)  # table: ±dt/2
    runs = []
    for seed in (3, 3, 4):
        p = SimulatedPatient(
            exo.joint_names,
            70.0,
            intent=ref,
            strength=np.ones(6),
            spasticity=np.zeros(6),
            rng=np.random.default_rng(seed),
            variability_rad=0.05,
        )
        runs.append(np.array([p.reference(i * 1e-3)[0].copy() for i in range(3000)]))
    np.testing.assert_array_equal(runs[0], runs[1])
    dev = runs[0] - runs[2]
    assert 0.01 < dev.std() < 0.15


def _hemiplegic_walk(mirror: bool, bws_pct: float = 50.0) -> dict[str, float]:
    """Hemiplegic gait on the treadmill; with ``mirror`` the device drives the affected leg
    with the healthy leg's *measured* angles half a stride earlier (paper 003's mirror).
    Half the body weight is supported: the 003 device's knee (60 N·m peak) cannot carry a
    70 kg stance alone."""
    exo = sim.SimulatedExo(
        "hemiplegic-2dof", scenario="hemiplegic", body_weight_support_pct=bws_pct
    )
    affected = exo.spec.affected_side
    healthy = "right" if affected == "left" else "left"
    assert all(n.startswith(affected) for n in exo.actuated_joint_names)
    ref = exo.gait_reference()
    n = len(exo.joint_names)
    q, qd, qdd = np.zeros(n), np.zeros(n), np.zeros(n)
    src = [exo.joint_names.index(a.replace(affected, healthy, 1)) for a in exo.actuated_joint_names]
    dst = [exo.joint_names.index(a) for a in exo.actuated_joint_names]
    kp, kd = pd_gains(exo)
    half = int(round(0.5 * ref.period_s / exo.dt_s))
    hist_q, hist_qd = np.zeros((half, len(src))), np.zeros((half, len(src)))
    err_h, err_a, err_m = [], [], []
    exo.start()
    for i in range(4000):
        s = exo.read()
        ref.sample_into(s.t_s, q, qd, qdd)
        k = i % half
        mq, mqd = hist_q[k].copy(), hist_qd[k].copy()  # the healthy leg, half a stride ago
        hist_q[k], hist_qd[k] = s.q_rad[src], s.qd_rad_s[src]
        tau = (
            kp * (mq - s.q_rad[dst]) + kd * (mqd - s.qd_rad_s[dst])
            if mirror and i >= half
            else 0.0 * kp
        )
        exo.command(tau)
        exo.advance()
        assert all(s.tau_nm[j] == 0.0 for j in src)  # nothing drives the healthy leg
        if i >= 1500:
            err_h.append(s.q_rad[src] - q[src])
            err_a.append(s.q_rad[dst] - q[dst])
            err_m.append(s.q_rad[dst] - mq)
    assert exo.warnings() == {}
    rms = {
        k: float(np.sqrt(np.mean(np.square(v))))
        for k, v in (("healthy", err_h), ("affected", err_a), ("mirror", err_m))
    }
    return rms


def test_hemiplegic_healthy_leg_is_the_mirror_source() -> None:
    alone = _hemiplegic_walk(mirror=False)
    mirrored = _hemiplegic_walk(mirror=True)
    # measured (rms): healthy 16.8° alone → 7.1° mirrored; affected 23.5° → 14.2°; the
    # affected leg follows the mirror to ≈ 16° (its 80/60 N·m drives saturate in stance)
    assert mirrored["healthy"] < np.radians(10.0)  # a usable mirror source once helped
    assert mirrored["healthy"] < 0.7 * alone["healthy"]
    assert mirrored["affected"] < 0.75 * alone["affected"]  # the mirror drive walks the leg
    assert mirrored["mirror"] < np.radians(25.0)


def test_recorded_intent_drives_the_leg() -> None:
    """A recorded knee trajectory as the patient's intent (suspended leg, full strength)."""
    exo0 = sim.SimulatedExo("treadmill-3dof", scenario="suspended")
    t = np.linspace(0.0, 2.0, 201)
    q = np.zeros((t.size, len(exo0.joint_names)))
    knee = exo0.joint_names.index("right_knee_flexion")
    q[:, knee] = 0.6 * (1.0 - np.cos(np.pi * t))  # 0 → 1.2 rad → 0
    exo = sim.SimulatedExo("treadmill-3dof", scenario="suspended", intent=sim.RecordedIntent(t, q))
    seen = []
    for _ in range(2000):
        exo.advance()
        seen.append(exo.read().q_rad[knee])
    assert max(seen) == pytest.approx(1.2, abs=0.15)
    assert abs(seen[-1]) < 0.15
    with pytest.raises(ValueError, match="increase"):
        sim.RecordedIntent(t[::-1], q)


@pytest.mark.parametrize("bad", [{"strength_pct": 120}, {"spasticity": -1}, {"intent": "dance"}])
def test_bad_patient_options(bad: dict) -> None:
    with pytest.raises(ValueError):
        sim.SimulatedExo("treadmill-3dof", scenario="suspended", **bad)
