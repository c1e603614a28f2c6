"""Plan-time feasibility (therapy.feasibility): a plan known to fault is refused before a
session is built, naming the joint, what it needs and what is allowed, and what would work;
a plan it accepts runs in simulation without a fault."""

from __future__ import annotations

import numpy as np
import pytest

from therapy.devices import list_devices, load_device
from therapy.feasibility import (
    InfeasiblePlanError,
    assess_plan,
    fastest_feasible_speed,
    overshoot_factor,
)
from therapy.loop import build_kernel
from therapy.plan import SessionPlan

BELT = {"trajectory_options": {"belt_adapted": True}}


def test_overshoot_factor() -> None:
    assert overshoot_factor(1.0) == 1.0
    assert overshoot_factor(0.224) == pytest.approx(1.486, abs=2e-3)  # 002's kp 500, kd 10
    assert overshoot_factor(0.7) == pytest.approx(1.046, abs=2e-3)


def test_free_passive_gait_on_treadmill_3dof_is_refused_with_the_reason() -> None:
    spec = SessionPlan(device="treadmill-3dof", speed="Free", duration_s=20)
    with pytest.raises(InfeasiblePlanError) as err:
        build_kernel(spec, load_device("treadmill-3dof"), warm=False)
    msg = str(err.value)
    assert isinstance(err.value, ValueError)
    assert "ankle_dorsiflexion" in msg and "needs" in msg and "allowed 30.00 N·m" in msg
    # the normative ankle's speed demand and what would work instead
    assert "asks 5.39 rad/s" in msg
    assert (
        'Fastest feasible speed class: VerySlow with trajectory_options {"belt_adapted": true}'
        in msg
    )


def test_belt_adapted_free_is_refused_on_the_knee_speed() -> None:
    spec = SessionPlan(device="treadmill-3dof", speed="Free", duration_s=20, parameters=dict(BELT))
    res = assess_plan(spec, load_device("treadmill-3dof"), suggest=True)
    assert not res.feasible
    knee = [p for p in res.problems if p.kind == "speed" and p.joint.endswith("knee_flexion")]
    assert knee, res.message
    p = knee[0]
    # allowed: the drive's 5.4 rad/s × the supervisor's 1.25 / the 1.49 overshoot of zeta 0.22
    assert p.allowed == pytest.approx(5.4 * 1.25 / overshoot_factor(10 / (2 * np.sqrt(500))))
    assert p.required > p.allowed
    assert "rad/s" in res.message and res.fastest_feasible == "VerySlow"


def test_flat_belt_adapted_parameter() -> None:
    spec = SessionPlan(device="treadmill-3dof", parameters={"belt_adapted": True})
    assert spec.parameters == {"trajectory_options": {"belt_adapted": True}}
    with pytest.raises(ValueError, match="belt_adapted"):
        SessionPlan(parameters={"belt_adapted": "yes"})


@pytest.mark.parametrize("device", list_devices())
def test_device_default_gait_is_the_fastest_feasible_up_to_free(device: str) -> None:
    """The form's default passive gait per device: Free where feasible, else the fastest
    feasible slower class (the normative gait first, then belt-adapted)."""
    profile = load_device(device)
    speed = str(profile.features.get("default_gait_speed", "Free"))
    belt = bool(profile.features.get("default_belt_adapted", False))
    spec = SessionPlan(
        device=device, speed=speed, duration_s=20, parameters=dict(BELT) if belt else {}
    )
    best = fastest_feasible_speed(SessionPlan(device=device, speed="Free", duration_s=20), profile)
    if best is None:  # nothing feasible (hiprot-4dof): the default is refused with the reason
        assert not assess_plan(spec, profile).feasible
    else:
        assert (speed, belt) == best
        assert assess_plan(spec, profile).feasible


def test_refusal_on_the_loaded_treadmill_offers_the_legs_free_when_no_speed_class_fits() -> None:
    hiprot = load_device("hiprot-4dof")
    spec = SessionPlan(device="hiprot-4dof", speed="VerySlow", duration_s=20)
    with pytest.raises(InfeasiblePlanError) as err:
        build_kernel(spec, hiprot, warm=False)
    msg = str(err.value)
    assert "ankle moment" in msg and "No speed class is feasible" in msg, msg
    assert "or run it with the legs free: scenario suspended" in msg, msg
    # and it is true: the same plan with the legs free is accepted
    free = SessionPlan(device="hiprot-4dof", speed="VerySlow", duration_s=20, scenario="suspended")
    assert assess_plan(free, hiprot).feasible
    # a refusal that has a feasible speed class does not offer it
    tm3 = SessionPlan(device="treadmill-3dof", speed="Free", duration_s=20)
    res = assess_plan(tm3, load_device("treadmill-3dof"), suggest=True)
    assert res.fastest_feasible == "VerySlow" and "scenario suspended" not in res.message


def test_normative_gait_on_the_loaded_treadmill_is_refused_on_full_7dof() -> None:
    """The dashboard's old default for full-7dof (passive normative gait, treadmill, Free):
    it completes, but the loaded stance foot is dragged and the hip drive sits at its peak
    (37° rms). Refused on the hip's loaded-stance moment, offering the belt-adapted gait."""
    profile = load_device("full-7dof")
    spec = SessionPlan(device="full-7dof", speed="Free", duration_s=20)
    with pytest.raises(InfeasiblePlanError) as err:
        build_kernel(spec, profile, warm=False)
    msg = str(err.value)
    assert "hip_flexion loaded stance" in msg and "allowed 150.00 N·m" in msg, msg
    assert (
        'Fastest feasible speed class: VerySlow with trajectory_options {"belt_adapted": true}'
        in msg
    )
    # the estimate: sole friction × carried weight × leg length
    res = err.value.result
    p = next(p for p in res.problems if p.kind == "loaded_stance")
    seg = profile.segment_lengths_m(spec.patient)
    leg_m = seg["thigh"] + seg["shank"] + seg["ankle_height"]
    carried_n = float(spec.patient["mass_kg"]) * 0.7 * 9.81
    assert p.required == pytest.approx(carried_n * leg_m)
    # the same plan with the legs free is not held to it
    assert assess_plan(SessionPlan(device="full-7dof", speed="Free", scenario="suspended",
                                   duration_s=20), profile).feasible  # fmt: skip
