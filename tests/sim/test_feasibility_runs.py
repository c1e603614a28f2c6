"""Plan-time feasibility (therapy.feasibility) against the simulator: a plan it accepts runs
without a fault, and its verdict agrees with a short headless run."""

from __future__ import annotations

import numpy as np
import pytest

from therapy.devices import load_device
from therapy.feasibility import assess_plan

pytest.importorskip("mujoco")


def test_accepted_default_completes_in_simulation_without_a_fault() -> None:
    from backend.services.headless import run_plan

    plan = {
        "device": "treadmill-3dof",
        "mode": "passive",
        "trajectory": "gait",
        "speed": "VerySlow",
        "duration_s": 10.0,
        "scenario": "treadmill",
        "parameters": {"belt_adapted": True},
    }
    cols, _report, result = run_plan(plan)
    summary = result.summary()
    assert summary["status"] == "completed", summary
    assert not summary.get("faults"), summary["faults"]
    assert np.all(cols["fault"] == 0)
    for side in ("left", "right"):
        j = f"{side}_ankle_dorsiflexion"
        # the damped ankle stays below the supervisor's 2.34 rad/s stop
        assert np.max(np.abs(cols[f"qd_rad_s.{j}"])) < 1.87 * 1.25


def test_sole_friction_is_the_simulators() -> None:
    from sim._mjcf import BELT_FRICTION
    from therapy.feasibility import SOLE_FRICTION

    assert BELT_FRICTION[0] == SOLE_FRICTION


#: (device, scenario, speed, belt-adapted): a representative set of what the check covers —
#: each verdict kind (loaded stance, ankle moment, speed, accepted) on each scenario kind
VERDICT_CASES = [
    ("full-7dof", "treadmill", "Free", False),  # loaded stance
    ("full-7dof", "treadmill", "VerySlow", True),  # accepted: the device's default
    ("full-7dof", "treadmill", "Slow", True),  # knee speed: refused, yet it tracks (below)
    ("full-7dof", "suspended", "Free", False),  # accepted: the legs free
    ("treadmill-3dof", "treadmill", "VerySlow", True),  # accepted: its default
    ("hemiplegic-2dof", "treadmill", "Free", False),  # loaded stance, one driven leg
    ("loadcarry-2dof", "overground", "VerySlow", False),  # loaded stance, no belt
    ("hiprot-4dof", "suspended", "Fast", False),  # accepted
]
#: Refused by the check, yet tracking in the short run (the check's known conservatism).
CONSERVATIVE_REFUSALS = {("full-7dof", "treadmill", "Slow", True)}


@pytest.mark.parametrize(("device", "scenario", "speed", "belt"), VERDICT_CASES)
def test_verdict_agrees_with_a_short_headless_run(
    device: str, scenario: str, speed: str, belt: bool
) -> None:
    """Accepted ⇔ the plan tracks in simulation: completes without a fault and every driven
    sagittal joint within 5° rms and 15° max (tests/sim/test_belt.py's bar). 8 s runs: the
    full blends the check samples (shorter sessions squeeze them)."""
    from backend.services.headless import normalise_plan, run_plan

    plan = {
        "device": device, "scenario": scenario, "mode": "passive", "trajectory": "gait",
        "speed": speed, "duration_s": 8.0, "patient": {"height_m": 1.75, "mass_kg": 74.0},
        "seed": 0, "parameters": {"trajectory_options": {"belt_adapted": belt}},
    }  # fmt: skip
    spec = normalise_plan(plan)
    verdict = assess_plan(spec, load_device(device))
    _cols, report, _res = run_plan(spec, check_feasibility=False)
    sagittal = [
        j
        for n, j in report["joints"].items()
        if n.endswith(("hip_flexion", "knee_flexion", "ankle_dorsiflexion"))
        and j["tracking_rms_deg"] is not None  # an undriven leg has no reference
    ]
    assert sagittal
    rms = max(j["tracking_rms_deg"] for j in sagittal)
    worst = max(j["tracking_max_deg"] for j in sagittal)
    tracks = (
        report["run"]["status"] == "completed"
        and not report["faults"]["events"]
        and rms < 5.0
        and worst < 15.0
    )
    if (device, scenario, speed, belt) in CONSERVATIVE_REFUSALS:
        # refused on the step-response speed bound, yet it tracks since the speed governor
        # acts within the fault's ticks (therapy.safety GOVERNOR_RATE_FACTOR): the estimate is
        # conservative here (docs/LIMITATIONS.md); either side changing is a finding
        assert not verdict.feasible and tracks, (verdict.message, f"{rms:.1f}° rms")
        return
    assert verdict.feasible == tracks, (
        verdict.message, report["run"]["status"], f"{rms:.1f}° rms, {worst:.1f}° max"
    )  # fmt: skip
