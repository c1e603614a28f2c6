"""The modes' claims on the MuJoCo patient (``sim.SimulatedExo``), not a rigid test plant:
the simulated patient walks (``intent="gait"``) in the suspended frame, the session engine
runs the plan as ``exo simulate`` does (``backend.services.headless.run_plan``), and
``therapy.metrics.session_report`` gives the figures."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import pytest

sim = pytest.importorskip("sim")
simulate = pytest.importorskip("backend.services.headless")

#: The walker's gait (sim ``gait_reference``): thigh angle to the vertical (hip − 12° pelvic
#: tilt) and +8° dorsiflexion; the plan's trajectory gets the same offsets, so the device's
#: reference and the patient's intent are the same curve (both blend in over 2 s from standing).
WALKER_OFFSETS_DEG = {"hip_flexion": -12.0, "ankle_dorsiflexion": 8.0}
DURATION_S = 5.0


@functools.cache
def _run(
    device: str,
    mode: str,
    strength_pct: float | None,
    params: tuple[tuple[str, Any], ...],
    *,
    speed: str = "Free",
    affected: str = "none",
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    patient = {"height_m": 1.70, "mass_kg": 70.0, "affected_side": affected}
    opts: dict[str, Any] = {"intent": "gait", "gait_speed": speed}
    if strength_pct is not None:
        opts["strength_pct"] = strength_pct
    exo = sim.SimulatedExo(device, patient, "suspended", seed=0, **opts)
    plan = {
        "device": device,
        "scenario": "suspended",
        "mode": mode,
        "trajectory": "gait",
        "speed": speed,
        "duration_s": DURATION_S,
        "patient": patient,
        "friction": True,
        "seed": 0,
        "parameters": dict(params, gait_offsets_deg=WALKER_OFFSETS_DEG),
    }
    cols, report, _ = simulate.run_plan(plan, device=exo)
    assert report["run"]["status"] == "completed", report["run"].get("faults")
    return cols, report


def _sagittal(report: dict[str, Any]) -> list[dict[str, Any]]:
    return [v for k, v in report["joints"].items() if k.endswith(("hip_flexion", "knee_flexion"))]


def test_active_assist_gives_the_weaker_patient_more_assistance() -> None:
    """loadcarry-2dof (hip and knee drives, no ankle: the walker's push-off outruns a 3-DOF
    device's ankle speed limit at Free cadence); strength on both legs (affected_side none)."""
    _, weak = _run("loadcarry-2dof", "active-assist", 20.0, ())
    _, strong = _run("loadcarry-2dof", "active-assist", 80.0, ())
    a_weak = np.mean([j["assistance_fraction"] for j in _sagittal(weak)])
    a_strong = np.mean([j["assistance_fraction"] for j in _sagittal(strong)])
    # measured 0.51 vs 0.28: the 20 % patient falls out of the band, the device pulls
    assert a_weak > a_strong + 0.1, (a_weak, a_strong)
    # with the exo bound to the limb the interaction torque is the patient's: a real figure,
    # larger for the stronger patient
    i_weak = np.mean([j["interaction_torque_rms_nm"] for j in _sagittal(weak)])
    i_strong = np.mean([j["interaction_torque_rms_nm"] for j in _sagittal(strong)])
    assert 0.0 < i_weak < i_strong


def test_active_resist_patient_work_rises_with_resistance() -> None:
    _, free = _run("loadcarry-2dof", "active-resist", 60.0, (("resistance", 0.0),))
    _, resisted = _run("loadcarry-2dof", "active-resist", 60.0, (("resistance", 10.0),))
    w_free = sum(j["patient_work_positive_j"] for j in _sagittal(free))
    w_res = sum(j["patient_work_positive_j"] for j in _sagittal(resisted))
    # measured ≈ 370 J → 760 J over 5 s: the muscles push the same gait through a damper
    assert w_res > 1.5 * w_free, (w_free, w_res)
    # the damper takes energy out: the device's net work drops with resistance
    d_free = sum(j["device_work_j"] for j in _sagittal(free))
    d_res = sum(j["device_work_j"] for j in _sagittal(resisted))
    assert d_res < d_free


def test_mirror_affected_leg_follows_the_phase_shifted_healthy_leg_within_2_deg() -> None:
    """hemiplegic-2dof: only the affected (left) leg is driven; the healthy right leg is moved
    by the simulated patient (100 % strength; the affected leg 10 %). Very slow cadence (1.6 s),
    a stroke patient's pace (the fastest mirror is offered at on this device: from Slow the
    mirrored knee outruns the 4 rad/s knee drive). Checked on the measured angles themselves:
    q_left(t) against q_right(t − T/2), both after the 2 s blend-in."""
    cols, report = _run("hemiplegic-2dof", "mirror", None, (), speed="VerySlow", affected="left")
    t = cols["t_s"]
    dt = float(np.median(np.diff(t)))
    half = int(round(1.6 / 2.0 / dt))
    # both samples compared past the 2 s blend-in: the healthy leg's is half a cycle earlier
    after = np.flatnonzero(t >= 2.0 + 1.6 / 2.0)
    for joint in ("hip_flexion", "knee_flexion"):
        affected = cols[f"q_rad.left_{joint}"][after]
        healthy_shifted = cols[f"q_rad.right_{joint}"][after - half]
        err = np.degrees(np.abs(affected - healthy_shifted))
        assert np.degrees(np.ptp(healthy_shifted)) > 30.0  # the healthy leg really walks
        assert err.max() < 2.0, (joint, float(err.max()))
