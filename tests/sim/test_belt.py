"""The treadmill belt synchronised to the gait (Lokomat-style) and ramped up with the blend-in."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

import sim
from therapy.device import TAXEL_NAMES

PATIENT = {"height_m": 1.70, "mass_kg": 70.0}


def _lowest_taxel_x_m(exo: sim.SimulatedExo, side: str) -> float:
    """x (world) of a foot's lowest taxel: its contact point on the belt."""
    m, d = exo.model, exo.data
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{side}_{k}") for k in TAXEL_NAMES]
    z = [d.geom_xpos[g, 2] - m.geom_size[g, 0] for g in ids]
    return float(d.geom_xpos[ids[int(np.argmin(z))], 0])


@pytest.mark.parametrize(("device", "speed"), [("treadmill-3dof", "Free"), ("full-7dof", "Slow")])
def test_synchronised_belt_matches_the_step_length(device: str, speed: str) -> None:
    """Second method: with the pelvis held, the stance foot travels back one step length in
    half a stride, so the belt speed is 2·step/T; step = distance between the contact points
    at right heel strike (phase 0 of the normative gait). The stance foot's speed is not
    uniform (fastest in mid-stance) and the two methods average over different windows (first
    half vs the 60 % stance), hence 30 % (it catches a factor 2, a sign, a wrong period)."""
    exo = sim.SimulatedExo(device, PATIENT, "treadmill", gait_speed=speed)
    ref = exo.gait_reference()
    n = len(exo.joint_names)
    q, qd, qdd = np.zeros(n), np.zeros(n), np.zeros(n)
    ref.sample_into(0.0, q, qd, qdd)
    exo.set_state(q)
    step_m = _lowest_taxel_x_m(exo, "right") - _lowest_taxel_x_m(exo, "left")
    assert ref.period_s is not None
    estimate = 2.0 * step_m / ref.period_s
    assert exo.spec.belt_speed_m_s == pytest.approx(estimate, rel=0.30)
    # a slower cadence gives a slower belt; an explicit speed or no known pace is kept
    slow = sim.SimulatedExo(device, PATIENT, "treadmill", gait_speed="VerySlow")
    assert slow.spec.belt_speed_m_s < exo.spec.belt_speed_m_s
    fixed = sim.SimulatedExo(
        device, PATIENT, "treadmill", gait_speed=speed, treadmill_speed_m_s=0.5
    )
    assert fixed.spec.belt_speed_m_s == 0.5
    assert sim.SimulatedExo(device, PATIENT, "treadmill").spec.belt_speed_m_s == 0.6


def test_synchronised_belt_ramps_up_from_rest() -> None:
    exo = sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill", gait_period_s=1.3)
    v = exo.spec.belt_speed_m_s
    belt = exo.model.joint("belt_x").dofadr[0]
    exo.start()
    seen: dict[int, float] = {}
    for i in range(2600):
        exo.advance()
        if i in (0, 999, 2599):
            seen[i] = -float(exo.data.qvel[belt])
    assert seen[0] == pytest.approx(0.0, abs=1e-6)  # starts at rest
    assert seen[999] == pytest.approx(0.5 * v, rel=0.01)  # quintic midpoint at 1 s of 2 s
    assert seen[2599] == pytest.approx(v, rel=1e-3)
    with pytest.raises(ValueError, match="gait_blend_in_s"):
        sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill", gait_blend_in_s=-1.0)


@pytest.mark.xfail(
    strict=True,
    reason="the normative stance foot (pelvis held) does not move at one speed (contact "
    "point 0.9-1.3 m/s), so it slips on any constant-speed belt and the sliding friction "
    "(mu 1) saturates the hip/knee drives: treadmill-3dof stops on a knee joint-speed fault at "
    "1.0 s, full-7dof completes 20 s at 40 deg hip rms; with mu 0.3 the same PD tracks at "
    "2-8 deg rms, with 95 % BWS at 2 deg. Needs a belt-adapted stance trajectory",
)
def test_passive_gait_on_the_treadmill_tracks() -> None:
    """The issue's command, short: passive gait at the synchronised belt completes and tracks
    the hip and knee within 5° rms (the suspended case tracks < 1°; the contact with the belt
    and the body weight are what the controller must now carry)."""
    from backend.cli.simulate import run_plan

    plan = {
        "device": "treadmill-3dof",
        "scenario": "treadmill",
        "mode": "passive",
        "trajectory": "gait",
        "speed": "Free",
        "duration_s": 6.0,
        "patient": {"height_m": 1.70, "mass_kg": 70.0},
        "friction": True,
        "seed": 0,
    }
    _cols, report, _res = run_plan(plan)
    assert report["run"]["status"] == "completed", json.dumps(report["faults"])[:300]
    for name, joint in report["joints"].items():
        if name.endswith(("hip_flexion", "knee_flexion")):
            assert joint["tracking_rms_deg"] < 5.0, name


def test_walker_with_a_known_pace_starts_from_standing() -> None:
    """With a gait pace the walker's intent blends in from the initial pose with the belt (a
    patient does not start mid-stride at full speed); without one it starts at once."""
    exo = sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill", gait_speed="Free")
    p, ref = exo.patient, exo.gait_reference()
    n = len(exo.joint_names)
    q, qd, qdd = np.zeros(n), np.zeros(n), np.zeros(n)
    q0, qd0 = (a.copy() for a in p.reference(0.0))
    assert np.allclose(q0, exo.initial_q()) and np.allclose(qd0, 0.0)
    mid, _ = p.reference(1.0)
    ref.sample_into(1.0, q, qd, qdd)
    assert np.allclose(mid, 0.5 * (exo.initial_q() + q), atol=1e-3)  # quintic midpoint
    late, _ = p.reference(2.5)
    ref.sample_into(2.5, q, qd, qdd)
    assert np.allclose(late, q, atol=2e-3)  # the tabulated intent itself (±dt/2 in phase)
    plain = sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill").patient
    ref.sample_into(0.0, q, qd, qdd)
    assert np.allclose(plain.reference(0.0)[0], q, atol=2e-3)
