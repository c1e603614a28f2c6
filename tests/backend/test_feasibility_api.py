"""Plan-time feasibility through the API, and the dashboard's default passive gait on the
simulated treadmill-3dof: a plan known to e-stop is refused with a 422 naming the joint and
what would work; the form's default (the device's default gait) starts and runs without a
fault."""

from __future__ import annotations

import time
from typing import Any

from tests.backend.conftest import TEST_PASSWORD, Api, patient_body

V1 = "/api/v1"
DEVICE = "treadmill-3dof"


def _login(api: Api) -> dict[str, str]:
    tok = api.client.post(
        f"{V1}/auth/token", data={"username": "ther1", "password": TEST_PASSWORD}
    ).json()["access_token"]
    return {"Authorization": f"Bearer {tok}"}


def test_infeasible_plan_and_session_are_refused_with_the_reason(api: Api) -> None:
    h = _login(api)
    pid = api.client.post(f"{V1}/patients", headers=h, json=patient_body("MRN-FZ1")).json()["id"]
    plan = {
        "patient_id": pid, "device": DEVICE, "mode": "passive", "trajectory": "gait",
        "parameters": {"speed": "Free"}, "duration_s": 60,
    }  # fmt: skip
    for path, body in (("plans", plan | {"name": "too fast"}), ("sessions", plan)):
        r = api.client.post(f"{V1}/{path}", headers=h, json=body)
        assert r.status_code == 422, r.text
        item = r.json()["detail"][0]
        # plain words and what to choose instead (checked to run) ...
        assert item["type"] == "plan_refused", item
        assert item["msg"].startswith("This session cannot run on the treadmill: "), item
        assert "hip drives cannot move the legs while the feet carry" in item["msg"], item
        assert "Instead, choose walking speed Very slow" in item["msg"], item
        assert item["suggestion"] == {"speed": "VerySlow", "belt_adapted": True}, item
        # ... and the engineering detail: the worst problem first (the hip dragging the loaded
        # foot), then the ankle's
        details = item["details"]
        assert "hip_flexion loaded stance: needs" in details and "N·m, allowed" in details
        assert "ankle_dorsiflexion ankle moment: needs" in details, details
        # the suggestion runs: the same plan with it is accepted
        if path == "plans":
            fixed = body | {"parameters": body["parameters"] | item["suggestion"]}
            ok = api.client.post(f"{V1}/plans", headers=h, json=fixed | {"name": "suggested"})
            assert ok.status_code == 201, ok.text
    # the belt-adapted gait at Free: refused on the knee's speed (plain words; rad/s in detail)
    body = plan | {"parameters": {"speed": "Free", "belt_adapted": True}}
    r = api.client.post(f"{V1}/sessions", headers=h, json=body)
    assert r.status_code == 422, r.text
    item = r.json()["detail"][0]
    assert "knee drive cannot move fast enough for self-selected walking" in item["msg"], item
    assert "knee_flexion speed" in item["details"] and "rad/s" in item["details"], item
    # a feasible plan is accepted; editing it into an infeasible one is refused
    ok = plan | {"name": "ok", "parameters": {"speed": "VerySlow", "belt_adapted": True}}
    r = api.client.post(f"{V1}/plans", headers=h, json=ok)
    assert r.status_code == 201, r.text
    r = api.client.patch(
        f"{V1}/plans/{r.json()['id']}", headers=h, json={"parameters": {"speed": "Free"}}
    )
    assert r.status_code == 422, r.text


#: Fault codes that are the host's timing (the watchdog on a stalled VM), not the plan's physics.
TIMING_FAULTS = frozenset({"missed_ticks"})


def _run_default_session(api: Api, h: dict[str, str], mrn: str) -> tuple[dict[str, Any], list]:
    pid = api.client.post(f"{V1}/patients", headers=h, json=patient_body(mrn)).json()["id"]
    # what frontend_static/js/app.js's new-session form sends by default for this device:
    # mode passive, trajectory gait, 120 s, the device's default gait
    dev = api.client.get(f"{V1}/devices/{DEVICE}", headers=h).json()
    assert dev["default_gait_speed"] == "VerySlow" and dev["default_belt_adapted"] is True
    parameters: dict[str, Any] = {"speed": dev["default_gait_speed"]}
    if dev["default_belt_adapted"]:
        parameters["belt_adapted"] = True
    r = api.client.post(
        f"{V1}/sessions",
        headers=h,
        json={
            "patient_id": pid, "device": DEVICE, "mode": "passive", "trajectory": "gait",
            "duration_s": 120, "parameters": parameters,
        },
    )  # fmt: skip
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    r = api.client.post(f"{V1}/sessions/{sid}/start", headers=h)
    assert r.status_code == 200 and r.json()["status"] == "running", r.text
    # 4 s of the session: start pose, belt ramp and the first strides (a normative gait on
    # loaded feet e-stops at t = 1 s)
    deadline = time.monotonic() + 120
    row: dict[str, Any] = {}
    while time.monotonic() < deadline:
        row = api.client.get(f"{V1}/sessions/{sid}", headers=h).json()
        if row["status"] != "running" or (row["live"] or {}).get("t_s", 0) >= 4.0:
            break
        time.sleep(0.2)
    faults = [e for e in row["events"] if e["kind"] in ("fault", "device_fault")]
    api.client.post(f"{V1}/sessions/{sid}/stop", headers=h)
    return row, faults


def test_dashboard_default_session_runs_without_a_fault(product_api: Api) -> None:
    api = product_api
    h = _login(api)
    row, faults = _run_default_session(api, h, "MRN-FZ2")
    codes = {(f["data"] or {}).get("code") for f in faults}
    if faults and codes <= TIMING_FAULTS:
        # The watchdog stopped it because this host stalled (recorded, as it must be); the
        # physics is deterministic, so a second run tells a stall from a plan that faults.
        row, faults = _run_default_session(api, h, "MRN-FZ2b")
    assert row["status"] == "running", (row, faults)
    assert row["live"]["t_s"] >= 4.0, row["live"]
    assert row["live"]["mode"] not in ("estop", "stopping"), (row["live"], faults)
    assert not faults, faults


def test_scenario_is_validated_and_the_legs_free_are_offered(api: Api) -> None:
    import sim
    from backend.services.sessions import SIM_SCENARIOS

    assert SIM_SCENARIOS == sim.SCENARIOS  # the API's copy (no MuJoCo import) agrees
    h = _login(api)
    pid = api.client.post(f"{V1}/patients", headers=h, json=patient_body("MRN-FZ3")).json()["id"]
    body = {
        "patient_id": pid, "device": "hiprot-4dof", "mode": "passive", "trajectory": "gait",
        "duration_s": 20, "parameters": {"speed": "VerySlow"},
    }  # fmt: skip
    r = api.client.post(
        f"{V1}/sessions", headers=h, json=body | {"parameters": {"scenario": "moon"}}
    )
    assert r.status_code == 422, r.text
    msg = r.json()["detail"][0]["msg"]
    assert "scenario must be one of suspended, treadmill" in msg and "'moon'" in msg, msg
    # the loaded treadmill (the default scenario): no speed class fits (the normative gait's
    # loaded stance and ankle push-off, the belt-adapted gait's knee speed)
    r = api.client.post(f"{V1}/sessions", headers=h, json=body)
    assert r.status_code == 422, r.text
    item = r.json()["detail"][0]
    assert "Instead, check the device with the legs free (setting Suspended)" in item["msg"]
    assert item["suggestion"] == {"scenario": "suspended"}, item
    # the same plan with the legs free is accepted, as a session and as a plan
    free = body | {"parameters": {"speed": "VerySlow", "scenario": "suspended"}}
    r = api.client.post(f"{V1}/sessions", headers=h, json=free)
    assert r.status_code == 201, r.text
    assert r.json()["parameters"]["scenario"] == "suspended", r.json()
    r = api.client.post(f"{V1}/plans", headers=h, json=free | {"name": "legs free"})
    assert r.status_code == 201, r.text
