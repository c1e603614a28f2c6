"""The belt-adapted treadmill gait (therapy.treadmill_gait): its stance foot moves at the belt
speed on the simulator's own model, it is periodic and C² with analytic derivatives, within the
patient's range, and a treadmill plan can select it."""

from __future__ import annotations

import math
from typing import Any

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
    from therapy.loop import build_kernel
    from therapy.plan import SessionPlan

    assert not uses_treadmill_gait("gait", "treadmill", None)
    assert uses_treadmill_gait("gait", "treadmill", {"belt_adapted": True})
    assert not uses_treadmill_gait("gait", "suspended", {"belt_adapted": True})
    assert not uses_treadmill_gait("exercise", "treadmill", {"belt_adapted": True})
    prof = load_device("treadmill-3dof")
    n = len(prof.actuated_joint_names("right"))
    for adapted, kind in ((True, TreadmillGait), (False, PeriodicGait)):
        spec = SessionPlan.from_dict(
            {
                "device": "treadmill-3dof",
                "scenario": "treadmill",
                "trajectory": "gait",
                "duration_s": 10.0,
                "parameters": {"trajectory_options": {"belt_adapted": adapted}},
            }
        )
        k = build_kernel(spec, prof, check_feasibility=False)  # Free: refused (selection only)
        traj = k._trajectory_factory(np.zeros(n), np.zeros(n))
        assert isinstance(traj.inner, kind)


def _session(device: str, duration_s: float = 10.0, speed: str = "VerySlow") -> tuple[Any, Any]:
    """The belt-adapted session trajectory as the loop plans it, and the session's device."""
    from backend.services.device_factory import make_session_device
    from backend.services.headless import normalise_plan
    from therapy.loop import build_kernel

    spec = normalise_plan(
        {
            "device": device,
            "scenario": "treadmill",
            "mode": "passive",
            "trajectory": "gait",
            "speed": speed,
            "duration_s": duration_s,
            "patient": PATIENT,
            "parameters": {"trajectory_options": {"belt_adapted": True}},
        }
    )
    exo = make_session_device(spec)
    kernel = build_kernel(
        spec,
        load_device(device),
        joint_names=exo.joint_names,
        actuated_joint_names=exo.actuated_joint_names,
    )
    n = len(exo.actuated_joint_names)
    return kernel._trajectory_factory(np.zeros(n), np.zeros(n)), exo


@pytest.mark.parametrize("device", ["treadmill-3dof", "full-7dof"])
def test_the_stance_foot_moves_with_the_belt_through_start_and_stop(device: str) -> None:
    """BeltStart: the start pose is reached with the belt at rest (the mid-stance foot stays
    within 1 cm), then the stance foot's contact point moves back at the session device's own
    belt speed all through the ramps (the clock's rate is the belt's quintic), and the plan
    ends at standing when the belt is at rest again, the clock stopped in a start-like pose."""
    from therapy.treadmill_gait import HEEL_CONTACT_FRAC, TOE_CONTACT_FRAC, BeltStart

    traj, exo = _session(device)
    assert isinstance(traj, BeltStart) and traj.stop_s is not None
    g, T = traj.gait, float(traj.period_s or 1.0)
    names = traj.joint_names
    t = np.arange(0.0, traj.duration_s + 0.5, 0.002)
    q, _, _ = traj.sample_many(t)
    belt = np.array([exo.belt_speed_m_s(float(x)) for x in t])
    tau, rate, _ = traj.clock(t)
    geo = g.geometry
    span = (TOE_CONTACT_FRAC - HEEL_CONTACT_FRAC) * geo.foot_m
    checked = 0
    for side, lag in (("right", 0.0), ("left", 0.5)):
        hip = q[:, names.index(f"{side}_hip_flexion")]
        knee = q[:, names.index(f"{side}_knee_flexion")]
        ank = f"{side}_ankle_dorsiflexion"
        pitch = hip - knee + (q[:, names.index(ank)] if ank in names else 0.0)
        hx, hz = geo.contact_xz_v(hip, knee, pitch, np.full(t.size, HEEL_CONTACT_FRAC))
        tx, tz = geo.contact_xz_v(hip, knee, pitch, np.full(t.size, TOE_CONTACT_FRAC))
        x = np.where(hz <= tz, hx, tx - span)
        v = -np.gradient(x, t)
        ph = np.mod(tau / T - lag, 1.0)
        stance = (ph > 0.04) & (ph < BLEND_OUT[0] - 0.02) & (rate > 0.05)
        assert stance.sum() > 500
        err = v[stance] - belt[stance]
        assert abs(np.median(err)) < 0.02 * belt.max()
        assert np.percentile(np.abs(err), 95) < 0.1 * belt.max(), side
        if side == "right":  # mid-stance at the start: held while the pose blends in
            pose = t <= traj.pose_s
            assert np.all(belt[pose] == 0.0)
            assert np.ptp(x[pose]) < 0.01
        checked += 1
    assert checked == 2
    # at rest and standing at the end, belt stopped; the clock stopped half cycles on
    end = t >= traj.duration_s
    assert np.all(belt[end] == 0.0) and np.allclose(q[end], traj.q_rest)
    half = 0.5 * T
    stopped = float(tau[-1] - traj.tau0_s) / half
    assert stopped == pytest.approx(round(stopped), abs=1e-9) and round(stopped) >= 4
    assert float(rate[-1]) == pytest.approx(0.0, abs=1e-12)


def test_the_session_trajectory_is_c2_and_consistent() -> None:
    """Across the pose blends, the ramps and the periodic part: q̇ and q̈ are the derivatives
    of q (C², no jump at any boundary), block sampling equals single samples, the steady part
    is the periodic gait (the kernel's cycle table) and a restarted plan is the same plan."""
    traj, _exo = _session("treadmill-3dof")
    t = np.arange(0.0, traj.duration_s + 0.2, 5e-4)
    q, qd, qdd = traj.sample_many(t)
    dt = t[1] - t[0]
    assert np.abs(np.gradient(q, dt, axis=0)[2:-2] - qd[2:-2]).max() < 2e-3 * np.abs(qd).max()
    assert np.abs(np.gradient(qd, dt, axis=0)[2:-2] - qdd[2:-2]).max() < 1e-2 * np.abs(qdd).max()
    bq, bd, bdd = (np.empty_like(q) for _ in range(3))
    traj.sample_block(t, bq, bd, bdd)
    assert np.allclose(bq, q, atol=1e-12) and np.allclose(bd, qd, atol=1e-9)
    steady = (t >= traj.blend_in_s) & (t < (traj.stop_s or 0.0))
    assert steady.sum() > 1000 and traj.steady_between(float(t[steady][0]), float(t[steady][-1]))
    iq, _, _ = traj.inner.sample_many(t[steady])
    assert np.allclose(iq, q[steady], atol=1e-12)
    assert not traj.steady_between(traj.blend_in_s, float(traj.stop_s or 0.0) + 0.01)
    again = traj.restarted_from(np.zeros(len(traj.joint_names)))
    aq, _, _ = again.sample_many(t[::50])
    assert np.allclose(aq, q[::50], atol=1e-12)


def test_a_stop_request_blends_out_from_where_the_plan_is() -> None:
    """A stop during the start or during the walk: continuous, at rest by the new end."""
    for t_stop in (1.5, 5.0):
        traj, _exo = _session("treadmill-3dof")
        before, _, _ = traj.sample(t_stop)
        traj.request_end(t_stop)
        after, _, _ = traj.sample(t_stop)
        assert np.allclose(before, after, atol=1e-9)
        q, qd, _ = traj.sample(traj.duration_s + 1e-3)
        assert np.allclose(q, traj.q_rest) and np.allclose(qd, 0.0)
        t = np.arange(t_stop, traj.duration_s, 1e-3)
        qs, _, _ = traj.sample_many(t)
        assert np.abs(np.diff(qs, axis=0)).max() < 0.01  # no jump


def test_the_session_device_gets_the_same_belt_timing() -> None:
    from backend.services.device_factory import session_device_args
    from backend.services.headless import normalise_plan
    from therapy.treadmill_gait import belt_schedule, belt_timing

    plan = {
        "device": "full-7dof",
        "scenario": "treadmill",
        "mode": "passive",
        "trajectory": "gait",
        "speed": "Slow",
        "duration_s": 12.0,
        "patient": PATIENT,
        "parameters": {"trajectory_options": {"belt_adapted": True}},
    }
    spec = normalise_plan(plan)
    _patient, opts = session_device_args(spec)
    pose, ramp, stop = belt_timing(spec.sim, 12.0, 1.3)
    assert opts["belt_start_s"] == pose and opts["belt_stop_at_s"] == stop
    assert stop == belt_schedule(12.0, 1.3) and stop + ramp + pose <= 12.0
    assert opts["treadmill_speed_m_s"] == pytest.approx(
        stance_speed_m_s("full-7dof", PATIENT, speed="Slow")
    )
    assert belt_schedule(5.0, 1.3) is None  # too short: the belt runs until stopped
    plain_spec = spec.with_changes(
        parameters={**spec.parameters, "trajectory_options": {"belt_adapted": False}}
    )
    _patient, plain = session_device_args(plain_spec)
    assert "belt_start_s" not in plain and "treadmill_speed_m_s" not in plain


def test_a_gait_handed_over_from_another_process_is_the_one_this_process_would_make(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The server hands a session's loop process the gaits it made checking the plan
    (`gait_cache_entries`, pickled across the pipe): taken in, the same inputs give that gait
    without making it again, sample for sample what a fresh build gives."""
    import pickle

    from therapy import treadmill_gait as tg

    monkeypatch.setattr(tg, "_GAIT_CACHE", {})
    made, _ = _gait("treadmill-3dof", "Slow")
    handed = pickle.loads(pickle.dumps(tg.gait_cache_entries()))
    assert handed
    t = np.linspace(0.0, 3.0, 301)
    q_made = np.array([made.sample(x)[0] for x in t])
    monkeypatch.setattr(tg, "_GAIT_CACHE", {})
    tg.add_gait_cache_entries(handed)

    def no_build(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("made again")

    monkeypatch.setattr(tg.TreadmillGait, "_make", no_build)
    taken, _ = _gait("treadmill-3dof", "Slow")
    q_taken = np.array([taken.sample(x)[0] for x in t])
    assert np.array_equal(q_taken, q_made)
    assert taken.belt_speed_m_s == made.belt_speed_m_s
    tg.add_gait_cache_entries([("not a gait", object())])  # anything else is left out
    assert "not a gait" not in tg._GAIT_CACHE
