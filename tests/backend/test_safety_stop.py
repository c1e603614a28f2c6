"""A stop is a stop at once: when the device makes itself safe (here the plan's own scheduled
e-stop, which the API did not ask for), the session is ``estopped`` in the records and in its
live status while the loop still holds the legs, not when the hold ends; a therapist's e-stop
after it is accepted and recorded after the stop, in order."""

from __future__ import annotations

import time
from typing import Any

from tests.backend.conftest import TEST_PASSWORD, Api, patient_body

V1 = "/api/v1"


def _token(api: Api) -> dict[str, str]:
    tok = api.client.post(
        f"{V1}/auth/token", data={"username": "ther1", "password": TEST_PASSWORD}
    ).json()["access_token"]
    return {"Authorization": f"Bearer {tok}"}


def test_a_safety_stop_ends_the_session_in_the_records_at_once(product_api: Api) -> None:
    api = product_api
    h = _token(api)
    pid = api.client.post(f"{V1}/patients", headers=h, json=patient_body("MRN-STOP")).json()["id"]
    plan = api.client.post(
        f"{V1}/plans",
        headers=h,
        json={
            "patient_id": pid,
            "name": "legs-free gait, stopped by its plan",
            "device": "treadmill-3dof",
            "mode": "passive",
            "trajectory": "gait",
            "parameters": {"scenario": "suspended", "speed": "Slow", "estop_at_s": 0.5},
            "duration_s": 30,
        },
    )
    assert plan.status_code == 201, plan.text
    sid = api.client.post(f"{V1}/sessions", headers=h, json={"plan_id": plan.json()["id"]}).json()[
        "id"
    ]
    assert api.client.post(f"{V1}/sessions/{sid}/start", headers=h).status_code == 200
    deadline = time.monotonic() + 60.0
    row: dict[str, Any] = {}
    while time.monotonic() < deadline:
        row = api.client.get(f"{V1}/sessions/{sid}", headers=h).json()
        if row["status"] != "running":
            break
        time.sleep(0.05)
    kinds = [e["kind"] for e in row["events"]]
    assert row["status"] == "estopped", row["status"]
    # the records changed with the stop, long before the loop's 3 s hold ends
    assert "safety_stop" in kinds and "finished" not in kinds, kinds
    stop = next(e for e in row["events"] if e["kind"] == "safety_stop")
    assert stop["data"]["cause"] == "estop" and stop["data"]["code"] == "estop"
    assert abs(stop["t_s"] - 0.5) < 0.01
    # the therapist presses E-stop afterwards: accepted, recorded after the device's own stop
    r = api.client.post(f"{V1}/sessions/{sid}/estop", headers=h)
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "estopped"
    # commands that move the session are refused now
    assert api.client.post(f"{V1}/sessions/{sid}/pause", headers=h).status_code == 409
    while time.monotonic() < deadline:
        row = api.client.get(f"{V1}/sessions/{sid}", headers=h).json()
        if any(e["kind"] == "finished" for e in row["events"]):
            break
        time.sleep(0.1)
    kinds = [e["kind"] for e in row["events"]]
    assert "finished" in kinds, kinds
    api_estops = [i for i, e in enumerate(row["events"]) if e["kind"] == "estop"]
    assert api_estops and kinds.index("safety_stop") < api_estops[0]
    assert row["status"] == "estopped"
    assert row["summary"]["duration_s"] < 10.0  # the hold after the stop, not the 30 s planned


def test_the_report_times_the_devices_own_stop(product_api: Api) -> None:
    """The report of a session that stopped itself measures that stop (from the safety stop to
    rest), as it does for a therapist's e-stop."""
    api = product_api
    h = _token(api)
    pid = api.client.post(f"{V1}/patients", headers=h, json=patient_body("MRN-STOP2")).json()["id"]
    r = api.client.post(
        f"{V1}/sessions",
        headers=h,
        json={
            "patient_id": pid, "device": "treadmill-3dof", "mode": "passive",
            "trajectory": "gait", "duration_s": 30,
            "parameters": {"scenario": "suspended", "speed": "Slow", "estop_at_s": 0.8},
        },
    )  # fmt: skip
    sid = r.json()["id"]
    assert api.client.post(f"{V1}/sessions/{sid}/start", headers=h).status_code == 200
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        row = api.client.get(f"{V1}/sessions/{sid}", headers=h).json()
        if any(e["kind"] == "finished" for e in row["events"]):
            break
        time.sleep(0.1)
    report = api.client.get(f"{V1}/sessions/{sid}/report", headers=h).json()["report"]
    assert report["meta"]["report_args"]["estop_at_s"] == 0.8
    stop_s = report["estop_stop_time_s"]
    assert stop_s is not None and 0.0 < stop_s <= 1.0  # at rest within the 1 s stop time
