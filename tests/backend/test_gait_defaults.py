"""A guided gait on the treadmill that names no speed gets the device profile's treadmill
defaults (what the dashboard's form fills in); explicit values are kept as given."""

from __future__ import annotations

from tests.backend.conftest import Api, patient_body

V1 = "/api/v1"
DEVICE = "treadmill-3dof"  # default_gait_speed VerySlow, default_belt_adapted true


def test_a_gait_without_a_speed_gets_the_devices_treadmill_defaults(api: Api) -> None:
    pid = api.post(f"{V1}/patients", "ther1", json=patient_body("MRN-GD")).json()["id"]
    body = {"patient_id": pid, "device": DEVICE, "mode": "passive", "trajectory": "gait",
            "duration_s": 30}  # fmt: skip
    dev = api.get(f"{V1}/devices/{DEVICE}", "ther1").json()
    for path, extra in (("sessions", {}), ("plans", {"name": "wk1"})):
        r = api.post(f"{V1}/{path}", "ther1", json=body | extra)
        assert r.status_code == 201, r.text
        prm = r.json()["parameters"]
        assert prm["speed"] == dev["default_gait_speed"] == "VerySlow", prm
        assert prm["belt_adapted"] is True, prm
    # what is named is kept: the generic speed on the loaded treadmill is refused, with why
    r = api.post(f"{V1}/sessions", "ther1", json=body | {"parameters": {"speed": "Free"}})
    assert r.status_code == 422, r.text
    assert "Instead, choose walking speed Very slow" in r.json()["detail"][0]["msg"], r.text
    # another setting or an exercise: no treadmill defaults
    r = api.post(f"{V1}/sessions", "ther1", json=body | {"parameters": {"scenario": "suspended"}})
    assert r.status_code == 201, r.text
    assert "speed" not in r.json()["parameters"], r.json()["parameters"]
