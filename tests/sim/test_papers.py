"""The papers' magnitudes: 004's walking hip torque (with/without back load), 003's knee spring."""

from __future__ import annotations

import numpy as np
import pytest

import sim
from tests.sim._walk import pd_gains, track

SETTLE = 2000


def _hip_torque(back_load_kg: float) -> np.ndarray:
    # paper 004: 175 cm / 60 kg wearer, 1 s gait cycle, passive wearer (the exo does the work);
    # the treadmill frame keeps the trunk upright, the harness carries nothing (0 % support)
    exo = sim.SimulatedExo(
        "loadcarry-2dof",
        {"height_m": 1.75, "mass_kg": 60.0},
        "treadmill",
        body_weight_support_pct=0.0,
        treadmill_speed_m_s=0.8,
        gait_period_s=1.0,
        strength_pct=0.0,
        back_load_kg=back_load_kg,
    )
    run = track(exo, 6.0)
    hips = [exo.joint_names.index(f"{s}_hip_flexion") for s in ("left", "right")]
    # the joint's whole torque: device + (here silent) patient
    tau = run.tau_device_nm[SETTLE:, hips] + run.tau_patient_nm[SETTLE:, hips]
    assert exo.warnings() == {}
    # the walker's full weight (and the load's) goes through the feet
    weight_n = exo.spec.total_mass_kg * 9.81
    assert run.grf_n[SETTLE:].sum(axis=1).mean() == pytest.approx(weight_n, rel=0.05)
    return tau


@pytest.fixture(scope="module")
def hip_004() -> dict[float, np.ndarray]:
    return {load: _hip_torque(load) for load in (0.0, sim.PAPER_004_BACK_LOAD_KG)}


def test_004_walking_hip_torque_magnitude(hip_004: dict[float, np.ndarray]) -> None:
    """Paper 004 (Adams): hip −130…+60 N·m unloaded. Ours (measured): about −150…+115 N·m —
    the same order; our flexion peak is the PD pulling the rigid-ankle leg into swing."""
    tau = hip_004[0.0]
    assert -220.0 < tau.min() < -80.0
    assert 30.0 < tau.max() < 160.0


#: Paper 004's 20 kg back load, "clearly larger" hip torque: the extension peak grows by at
#: least this fraction and this much (N·m), the RMS by at least ``LOAD_RMS_GAIN``. Measured
#: here (loadcarry-2dof, 1.75 m / 60 kg, 1 s cycle, frame-held pelvis): −151 → −183 N·m
#: (+21 %, +32 N·m), RMS 71.7 → 77.3 N·m (+7.8 %); paper 004: −130…+60 → ±280 N·m.
LOAD_PEAK_GAIN = 0.15
LOAD_PEAK_GAIN_NM = 25.0
LOAD_RMS_GAIN = 0.05


def test_004_back_load_makes_the_hip_work_harder(hip_004: dict[float, np.ndarray]) -> None:
    """Paper 004: ±280 N·m with 20 kg (−130…+60 without). Ours: clearly larger — the hip
    extension peak by > 15 % and > 25 N·m, the RMS by > 5 % — but far from ±280: the load's
    196 N go through the stance leg (its weight × the foot's lever about the hip), while its
    pitching moment (196 N × 0.12 m behind the hip ≈ 24 N·m, plus its inertia) goes into the
    frame that holds the pelvis upright. Letting the trunk pitch about the hips makes the
    passive wearer fall (the rigid-ankle 2-DOF leg cannot hold an inverted trunk up by
    joint-space PD), so the frame stays."""
    free, loaded = hip_004[0.0], hip_004[sim.PAPER_004_BACK_LOAD_KG]
    # more extension torque (negative): by a fraction and by an amount
    assert loaded.min() < (1.0 + LOAD_PEAK_GAIN) * free.min()
    assert loaded.min() < free.min() - LOAD_PEAK_GAIN_NM
    rms = [float(np.sqrt(np.mean(t**2))) for t in (free, loaded)]
    assert rms[1] > (1.0 + LOAD_RMS_GAIN) * rms[0]
    # and the flexion side does not shrink (the load adds work, it does not shift it)
    assert loaded.max() > 0.95 * free.max()


def _sit_to_stand_knee_extension_peak(spring: bool) -> float:
    # paper 003's STS: 75 kg person; the device rises them from the chair (minimum-jerk, 2.5 s)
    exo = sim.SimulatedExo(
        "full-7dof",
        {"height_m": 1.70, "mass_kg": 75.0},
        "sit-to-stand",
        strength_pct=0.0,
        spring=spring,
    )
    assert exo.model.joint("left_knee_flexion").stiffness[0] == (
        pytest.approx(sim.PAPER_003_KNEE_SPRING_NM_PER_RAD) if spring else 0.0
    )
    kp, kd = pd_gains(exo)
    act = [exo.joint_names.index(a) for a in exo.actuated_joint_names]
    knees = [exo.actuated_joint_names.index(f"{s}_knee_flexion") for s in ("left", "right")]
    q0 = exo.initial_q()
    rise_s = 2.5
    peak = 0.0
    exo.start()
    for i in range(4000):
        x = min(i * exo.dt_s / rise_s, 1.0)
        s = 10 * x**3 - 15 * x**4 + 6 * x**5
        sd = (30 * x**2 - 60 * x**3 + 30 * x**4) / rise_s if x < 1.0 else 0.0
        state = exo.read()
        qr, qdr = q0 * (1.0 - s), -q0 * sd
        exo.command(kp * (qr[act] - state.q_rad[act]) + kd * (qdr[act] - state.qd_rad_s[act]))
        exo.advance()
        motor = exo.read().tau_nm[act][knees]
        peak = max(peak, float((-motor).max()))  # extension (lifting) torque is negative
    end = exo.read()
    # stood up: knees and hips straight, pelvis risen by about the thigh length
    assert np.all(np.abs(end.q_rad[act][knees]) < np.radians(8.0))
    assert exo.data.qpos[1] > 0.3  # pelvis_tz
    assert exo.warnings() == {}
    return peak


def test_003_knee_spring_lowers_the_motor_peak_in_sit_to_stand() -> None:
    """Paper 003: the K = 22 N·m/rad double torsion spring cuts the knee motor's torque by 33 %
    in sit-to-stand. Ours (measured): ≈ 38 → 23 N·m, −39 % (the upright frame lets the hips
    share the lift, so the knee needs less and the spring's share is larger)."""
    without = _sit_to_stand_knee_extension_peak(spring=False)
    with_spring = _sit_to_stand_knee_extension_peak(spring=True)
    drop = 1.0 - with_spring / without
    assert 0.15 < drop < 0.8
