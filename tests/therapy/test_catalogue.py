"""The sessions a device offers a patient, and refusals a therapist can act on.

Every offered choice passes the start's own feasibility check; every withheld one is refused
by it, and its reason offers an alternative that itself runs (checked here by applying it)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from therapy.catalogue import (
    SCENARIO_TRAJECTORIES,
    Choice,
    PlanRefusedError,
    advise,
    plan_for,
    require_runnable,
    session_choices,
)
from therapy.devices import list_devices, load_device
from therapy.feasibility import assess_plan

PATIENT = {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "left"}


def _apply(spec, suggestion):  # type: ignore[no-untyped-def]
    """The plan with an advice's suggestion applied, as a client would send it."""
    prm = dict(spec.parameters)
    changes = dict(suggestion)
    fields = {}
    for k in ("speed", "scenario", "mode"):
        if k in changes:
            fields[k] = changes.pop(k)
    if changes.pop("belt_adapted", False):
        prm["trajectory_options"] = {**(prm.get("trajectory_options") or {}), "belt_adapted": True}
    sim = dict(spec.sim)
    if "body_weight_support_pct" in changes:
        sim["body_weight_support_pct"] = changes.pop("body_weight_support_pct")
    assert not changes, changes
    return replace(spec, parameters=prm, sim=sim, **fields)


@pytest.mark.parametrize(
    ("device", "modes"),
    [("treadmill-3dof", ("passive", "active-assist")), ("loadcarry-2dof", ("passive", "active"))],
)
def test_offered_choices_run_and_withheld_ones_say_what_would(
    device: str, modes: tuple[str, ...]
) -> None:
    profile = load_device(device)
    offered, withheld = session_choices(profile, PATIENT, modes=modes)
    assert offered and withheld
    for c in offered:
        assert c.trajectory in SCENARIO_TRAJECTORIES[c.scenario]
        assert assess_plan(plan_for(profile, PATIENT, c), profile).feasible, c
    for w in withheld:
        assert w.reason.startswith("This session cannot run on "), w
        assert " Instead, " in w.reason, w  # every refusal offers an alternative
        assert w.details.startswith("plan not feasible on "), w  # the engineering detail
        belt = w.scenario == "treadmill" and bool(profile.features.get("default_belt_adapted"))
        choice = Choice(w.scenario, w.trajectory, w.mode, w.speed, belt_adapted=belt)
        spec = plan_for(profile, PATIENT, choice)
        advice = advise(spec, profile)
        assert advice is not None and advice.message == w.reason
        assert assess_plan(_apply(spec, advice.suggestion), profile).feasible, (w, advice)


def test_a_patient_without_an_affected_side_is_not_offered_mirror_or_hemiplegic() -> None:
    profile = load_device("full-7dof")
    patient = PATIENT | {"affected_side": "none"}
    offered, withheld = session_choices(profile, patient, modes=("mirror", "active"))
    assert offered and all(c.mode != "mirror" and c.scenario != "hemiplegic" for c in offered)
    sided = [w for w in withheld if w.mode == "mirror" or w.scenario == "hemiplegic"]
    assert sided and all("needs a patient with an affected side" in w.reason for w in sided)
    # with an affected side both are offered
    offered, _ = session_choices(profile, PATIENT, modes=("mirror",))
    assert {c.scenario for c in offered} >= {"hemiplegic", "treadmill", "suspended"}


def test_every_device_offers_walking_on_some_setting() -> None:
    """Each source device walks somewhere in the product (with the legs free at least)."""
    for device in list_devices():
        profile = load_device(device)
        offered, _ = session_choices(profile, PATIENT, modes=("passive",))
        assert any(c.trajectory == "gait" for c in offered), device


def test_a_refused_start_carries_its_advice() -> None:
    profile = load_device("treadmill-3dof")
    spec = plan_for(profile, PATIENT, Choice("treadmill", "gait", "passive", "Free"))
    with pytest.raises(PlanRefusedError) as err:
        require_runnable(spec, profile)
    advice = err.value.advice
    assert str(err.value) == advice.message
    assert "Very slow" in advice.message and advice.suggestion["speed"] == "VerySlow"
    assert "loaded stance: needs" in advice.details
