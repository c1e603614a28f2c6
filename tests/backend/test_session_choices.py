"""GET /patients/{id}/session-choices: what the new-session form offers, per device and body."""

from __future__ import annotations

from tests.backend.conftest import Api, patient_body

V1 = "/api/v1"


def test_the_form_is_offered_what_runs_and_told_why_the_rest_does_not(api: Api) -> None:
    pid = api.post(f"{V1}/patients", "ther1", json=patient_body("MRN-CH1")).json()["id"]
    r = api.get(f"{V1}/patients/{pid}/session-choices?device=treadmill-3dof", "ther1")
    assert r.status_code == 200, r.text
    body = r.json()
    offered = {(c["scenario"], c["trajectory"], c["mode"], c["speed"]) for c in body["offered"]}
    # the device's default passive gait on the treadmill is offered, with its walking pattern
    default = next(
        c for c in body["offered"]
        if (c["scenario"], c["mode"], c["speed"]) == ("treadmill", "passive", "VerySlow")
    )  # fmt: skip
    assert default["belt_adapted"] is True
    # passive gait at self-selected speed is not: the reason offers the speed that runs
    assert ("treadmill", "gait", "passive", "Free") not in offered
    why = next(
        w for w in body["withheld"]
        if (w["scenario"], w["mode"], w["speed"]) == ("treadmill", "passive", "Free")
    )  # fmt: skip
    assert "Instead, choose walking speed Very slow" in why["reason"], why
    assert "rad/s" in why["details"], why
    assert body["speed_labels"]["VerySlow"] == "Very slow"
    # a plan the form offers starts; one it withholds is refused with the same words
    plan = {"patient_id": pid, "device": "treadmill-3dof", "mode": "passive", "trajectory": "gait",
            "duration_s": 60}  # fmt: skip
    ok = api.post(
        f"{V1}/sessions",
        "ther1",
        json=plan | {"parameters": {"speed": "VerySlow", "belt_adapted": True}},
    )
    assert ok.status_code == 201, ok.text
    no = api.post(
        f"{V1}/sessions",
        "ther1",
        json=plan | {"parameters": {"speed": "Free", "belt_adapted": True}},
    )
    assert no.status_code == 422 and no.json()["detail"][0]["msg"] == why["reason"], no.text


def test_unknown_device_and_other_patients_are_refused(api: Api) -> None:
    pid = api.post(f"{V1}/patients", "ther1", json=patient_body("MRN-CH2")).json()["id"]
    r = api.get(f"{V1}/patients/{pid}/session-choices?device=moonwalker", "ther1")
    assert r.status_code == 422 and "moonwalker" in r.text, r.text
    r = api.get(f"{V1}/patients/{pid}/session-choices", "ther1")
    assert r.status_code == 422, r.text
    r = api.get(f"{V1}/patients/999999/session-choices?device=treadmill-3dof", "ther1")
    assert r.status_code == 404, r.text
