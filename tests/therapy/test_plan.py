"""The one plan type: immutable, validated once, one name per parameter."""

from __future__ import annotations

import dataclasses
import math

import pytest

from therapy.modes import mode_parameters
from therapy.parameters import (
    RETIRED_SPELLINGS,
    UnknownParameterError,
    check_parameter_names,
    upgrade_spellings,
)
from therapy.plan import SessionPlan

RECORD = {
    "session_id": 7,
    "device": "treadmill-3dof",
    "mode": "active-assist",
    "trajectory": "gait",
    "duration_s": 12.0,
    "patient": {"height_m": 1.8, "mass_kg": 80.0, "affected_side": "left"},
    "parameters": {
        "guidance_pct": 40.0,
        "speed": "VerySlow",
        "scenario": "suspended",
        "seed": 3,
        "mode": "passive",  # a live mode change the records keep: not the start mode
    },
}


def test_a_plan_is_immutable_and_owns_its_dicts() -> None:
    params = {"guidance_pct": 30.0}
    plan = SessionPlan(mode="active-assist", parameters=params, scenario="suspended")
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.mode = "passive"  # type: ignore[misc]
    params["guidance_pct"] = 99.0  # the caller's dict stays the caller's
    assert plan.parameters["guidance_pct"] == 30.0
    assert SessionPlan.from_dict(plan.to_dict()) == plan


def test_a_record_becomes_the_plan_its_fields_say() -> None:
    plan = SessionPlan.from_record(RECORD)
    assert (plan.device, plan.mode, plan.speed, plan.scenario, plan.seed) == (
        "treadmill-3dof",
        "active-assist",
        "VerySlow",
        "suspended",
        3,
    )
    assert plan.parameters == {"guidance_pct": 40.0}
    assert plan.patient["affected_side"] == "left" and plan.affected_side == "left"
    assert plan.controller_for("active-assist") == "pd_gravity"
    assert plan.tick_limit > plan.duration_s / plan.dt_s


@pytest.mark.parametrize(
    ("field", "value", "names"),
    [
        ("mode", "walking", "mode"),
        ("duration_s", -1.0, "duration_s"),
        ("patient", {"height_m": 3.0}, "patient.height_m"),
        ("parameters", {"guidence_pct": 10}, "guidance_pct"),
    ],
)
def test_a_bad_field_is_refused_naming_it(field: str, value: object, names: str) -> None:
    with pytest.raises(ValueError, match=names):
        SessionPlan.from_dict({field: value})


@pytest.mark.parametrize(("retired", "kept"), [(k, v[0]) for k, v in RETIRED_SPELLINGS.items()])
def test_each_parameter_has_one_spelling(retired: str, kept: str) -> None:
    """A retired spelling is refused in a plan, in the API's names check and in a live change,
    each time with the kept name in the message."""
    with pytest.raises(UnknownParameterError, match=f"use '{kept}'"):
        check_parameter_names({retired: 1.0})
    with pytest.raises(ValueError, match=f"use '{kept}'"):
        SessionPlan.from_dict({"mode": "active-resist", "parameters": {retired: 1.0}})
    with pytest.raises(ValueError, match=f"use '{kept}'"):
        mode_parameters("active-assist", {retired: 1.0})


def test_a_recorded_retired_spelling_replays_under_its_kept_name_and_unit() -> None:
    old = {"band_rad": math.radians(7.5), "stiffness": 20.0, "guidance_pct": 50.0}
    new = upgrade_spellings(old)
    assert new == pytest.approx(
        {"band_deg": 7.5, "stiffness_nm_per_rad": 20.0, "guidance_pct": 50.0}
    )
    assert upgrade_spellings(new) == new  # idempotent
    mode_parameters("active-assist", {k: v for k, v in new.items() if k != "stiffness_nm_per_rad"})
