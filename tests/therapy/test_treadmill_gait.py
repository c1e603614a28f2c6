"""The belt-adapted treadmill gait (therapy.treadmill_gait): its stance foot moves at the belt
speed on the simulator's own model, it is periodic and C² with analytic derivatives, within the
patient's range, and a treadmill plan can select it."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

import sim
from therapy.device import TAXEL_NAMES
from therapy.devices import load_device
from therapy.trajectories import PeriodicGait
from therapy.treadmill_gait import (
    BLEND_OUT,
    MID_STANCE_PHASE,
    LegGeometry,
    TreadmillGait,
    stance_speed_m_s,
    treadmill_trajectory,
    uses_treadmill_gait,
)

PATIENT = {"height_m": 1.70, "mass_kg": 70.0}


def _gait(device: str, speed: str = "Free") -> tuple[TreadmillGait, sim.SimulatedExo]:
    prof = load_device(device)
    exo = sim.SimulatedExo(device, PATIENT, "treadmill")
    rom = {f"{s}_{k}": v for s in ("left", "right") for k, v in prof.rom_rad(PATIENT).items()}
    vmax = {
        f"{s}_{j.name}": j.actuator.max_speed_rad_s
        for s in ("left", "right")
        for j in prof.joints
        if j.actuated and j.actuator is not None
    }
    gait = TreadmillGait(
        exo.joint_names,
        LegGeometry.of(prof, PATIENT),
        speed=speed,
        rom_rad=rom,
        max_speed_rad_s=vmax,
    )
    return gait, exo


@pytest.mark.parametrize("device", ["treadmill-3dof", "full-7dof"])
def test_stance_contact_moves_at_the_belt_speed_in_the_simulator(device: str) -> None:
    """Forward kinematics of the MuJoCo model (not the planar model the gait was solved
    with): over the belt-matched stance the lowest taxel (heel, then toes) moves back at the
    gait's belt speed, and stays at belt height once the pelvis's planned rise is allowed for."""
    gait, exo = _gait(device)
    m, d = exo.model, exo.data
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"right_{k}") for k in TAXEL_NAMES]
    pelvis = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
    T = float(gait.period_s or 1.0)
    names = exo.joint_names
    phase = np.linspace(0.04, BLEND_OUT[0] - 0.02, 240)
    x, z = np.empty(phase.size), np.empty(phase.size)
    span = (0.68 + 0.14) * gait.geometry.foot_m  # hallux − heel (sim's taxel layout)
    heel, toe = ids[TAXEL_NAMES.index("heel")], ids[TAXEL_NAMES.index("hallux")]
    for i, p in enumerate(phase):
        q, _, _ = gait.sample(p * T)
        for side in ("left", "right"):  # a coupled knee displacement follows its knee
            if f"{side}_knee_displacement" in names:
                knee = q[names.index(f"{side}_knee_flexion")]
                q[names.index(f"{side}_knee_displacement")] = exo.profile.knee_displacement_m(knee)
        exo.set_state(q)
        # the belt point under the foot: the heel's until mid-stance, then the toes' (less
        # the sole's span); height: the lower of the two
        on_toes = p >= MID_STANCE_PHASE
        x[i] = (
            d.geom_xpos[toe if on_toes else heel, 0] - d.xpos[pelvis, 0] - (span if on_toes else 0)
        )
        z[i] = min(d.geom_xpos[g, 2] - m.geom_size[g, 0] for g in (heel, toe)) - d.xpos[pelvis, 2]
    v = -np.gradient(x, phase * T)
    belt = gait.belt_speed_m_s
    assert belt > 0.1
    assert np.median(v) == pytest.approx(belt, rel=0.02)
    assert np.percentile(v, 5) > 0.9 * belt and np.percentile(v, 95) < 1.1 * belt
    planned = gait._pelvis_height()(phase)
    assert np.abs(z + planned).max() < 0.006  # on the belt (z = 0) within 6 mm


@pytest.mark.parametrize("device", ["treadmill-3dof", "full-7dof"])
def test_periodic_c2_and_within_range(device: str) -> None:
    gait, exo = _gait(device)
    T = float(gait.period_s or 1.0)
    t = np.linspace(0.0, T, 2001)
    q, qd, qdd = gait.sample_many(t)
    q2, qd2, qdd2 = gait.sample_many(t + 3 * T)
    assert np.allclose(q, q2, atol=1e-9) and np.allclose(qd, qd2, atol=1e-7)
    dt = t[1] - t[0]
    assert np.allclose(np.gradient(q, dt, axis=0)[2:-2], qd[2:-2], atol=2e-3 * np.abs(qd).max())
    assert np.allclose(np.gradient(qd, dt, axis=0)[2:-2], qdd[2:-2], atol=5e-3 * np.abs(qdd).max())
    block = np.empty((t.size, len(gait.joint_names)))
    gait.sample_block(t, block, np.empty_like(block), np.empty_like(block))
    assert np.allclose(block, q, atol=1e-12)
    prof = load_device(device)
    for j, name in enumerate(gait.joint_names):
        if name not in exo.actuated_joint_names:
            continue  # passive (coupled) joints are the simulator's
        lo, hi = prof.rom_rad(PATIENT)[name.split("_", 1)[1]]
        # the Fourier fit of the range-clipped samples may overshoot by a fraction of a degree
        assert q[:, j].min() >= lo - math.radians(0.5), name
        assert q[:, j].max() <= hi + math.radians(0.5), name


def test_belt_speed_is_one_number_for_the_loop_and_the_session() -> None:
    prof = load_device("treadmill-3dof")
    v = stance_speed_m_s(prof, PATIENT, speed="Free")
    names = prof.actuated_joint_names("right")
    rom = {f"{s}_{k}": r for s in ("left", "right") for k, r in prof.rom_rad(PATIENT).items()}
    traj = treadmill_trajectory(
        prof, PATIENT, names, np.zeros(len(names)), duration_s=10.0, rom_rad=rom
    )
    assert isinstance(traj.inner, TreadmillGait)
    assert traj.inner.belt_speed_m_s == pytest.approx(v)
    assert stance_speed_m_s(prof, PATIENT, speed="Slow") != pytest.approx(v)
    with pytest.raises(ValueError, match="belt_speed_m_s"):
        TreadmillGait(names, LegGeometry.of(prof, PATIENT), belt_speed_m_s=-1.0)


def test_a_treadmill_plan_selects_it_only_when_asked() -> None:
    from therapy.loop import SessionSpec, build_kernel

    assert not uses_treadmill_gait("gait", "treadmill", None)
    assert uses_treadmill_gait("gait", "treadmill", {"belt_adapted": True})
    assert not uses_treadmill_gait("gait", "suspended", {"belt_adapted": True})
    assert not uses_treadmill_gait("exercise", "treadmill", {"belt_adapted": True})
    prof = load_device("treadmill-3dof")
    n = len(prof.actuated_joint_names("right"))
    for adapted, kind in ((True, TreadmillGait), (False, PeriodicGait)):
        spec = SessionSpec.from_dict(
            {
                "device": "treadmill-3dof",
                "scenario": "treadmill",
                "trajectory": "gait",
                "duration_s": 10.0,
                "parameters": {"trajectory_options": {"belt_adapted": adapted}},
            }
        )
        k = build_kernel(spec, prof)
        traj = k._trajectory_factory(np.zeros(n), np.zeros(n))
        assert isinstance(traj.inner, kind)
