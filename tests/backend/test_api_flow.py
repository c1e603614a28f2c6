"""The whole flow on SQLite and PostgreSQL with the product's runner (simulated device, real
therapy loop in a worker process): log in, create a patient, plan a passive gait session,
start it, watch its status, stop it, read its report, export every format and read it back."""

from __future__ import annotations

import io
import json
import time
from typing import Any

import c3d
import pyarrow.parquet as pq

from tests.backend.conftest import TEST_PASSWORD, Api, patient_body

V1 = "/api/v1"
DEVICE = "treadmill-3dof"


def _wait(api: Api, h: dict[str, str], sid: int, until: Any, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    row: dict[str, Any] = {}
    while time.monotonic() < deadline:
        row = api.client.get(f"{V1}/sessions/{sid}", headers=h).json()
        if until(row):
            return row
        time.sleep(0.1)
    raise AssertionError(f"timed out; last: {json.dumps(row)[:500]}")


def test_whole_flow_with_the_product_runner(product_api: Api) -> None:
    api = product_api
    tok = api.client.post(
        f"{V1}/auth/token", data={"username": "ther1", "password": TEST_PASSWORD}
    ).json()["access_token"]
    h = {"Authorization": f"Bearer {tok}"}
    pid = api.client.post(f"{V1}/patients", headers=h, json=patient_body("MRN-FLOW")).json()["id"]
    plan = api.client.post(
        f"{V1}/plans",
        headers=h,
        json={
            "patient_id": pid,
            "name": "passive gait",
            "device": DEVICE,
            "mode": "passive",
            "trajectory": "gait",
            # the device's default passive gait (Free is refused: tests/backend/
            # test_feasibility_api.py)
            "parameters": {"speed": "VerySlow", "belt_adapted": True},
            "duration_s": 10,
        },
    )
    assert plan.status_code == 201, plan.text
    sid = api.client.post(f"{V1}/sessions", headers=h, json={"plan_id": plan.json()["id"]}).json()[
        "id"
    ]
    r = api.client.post(f"{V1}/sessions/{sid}/start", headers=h)
    assert r.status_code == 200 and r.json()["status"] == "running", r.text
    assert api.client.post(f"{V1}/sessions/{sid}/start", headers=h).status_code == 409

    # Watch: live figures from the loop while it runs (or its safe stop if it faulted).
    row = _wait(
        api,
        h,
        sid,
        lambda s: (s["live"] or {}).get("t_s", 0) >= 0.3 or s["status"] != "running",
        90,
    )
    faulted = False
    if row["status"] == "running" and row["live"]["mode"] != "estop":
        assert row["live"]["tick"] >= 300 and "mode" in row["live"]
        r = api.client.post(f"{V1}/sessions/{sid}/stop", headers=h)
        # (a fault between the read and the stop makes the session estopped first: 409)
        faulted = r.status_code == 409 and "estopped" in r.text
        assert faulted or (r.status_code == 200 and r.json()["status"] == "stopped"), r.text
    else:
        faulted = True
    assert api.client.post(f"{V1}/sessions/{sid}/resume", headers=h).status_code == 409

    # The runner reports the end; then the report and the exports exist.
    row = _wait(api, h, sid, lambda s: any(e["kind"] == "finished" for e in s["events"]), 60)
    finished = [e for e in row["events"] if e["kind"] == "finished"][0]["data"]["status"]
    if finished == "estopped":  # an overloaded host: the watchdog's safe stop, on record
        faulted = True
    if faulted:
        assert row["status"] == "estopped", row
        assert any(e["kind"] == "fault" for e in row["events"]), row["events"]
    else:
        assert row["status"] == "stopped"
    assert row["ended_at"] is not None
    assert row["summary"]["ticks"] > 0 and row["summary"]["telemetry_files"]
    kinds = [e["kind"] for e in row["events"]]
    assert kinds[:2] == ["scheduled", "start"]
    report = api.client.get(f"{V1}/sessions/{sid}/report", headers=h)
    assert report.status_code == 200, report.text
    body = report.json()["report"]
    assert body["samples"] == row["summary"]["ticks"]
    assert abs(body["duration_s"] - row["summary"]["duration_s"]) < 0.01

    mounted = {getattr(r, "path", "") for r in api.app.routes}
    if f"{V1}/sessions/{{session_id}}/export" in mounted:
        _check_exports(api, h, sid, body["samples"])
    progress = api.client.get(f"{V1}/patients/{pid}/progress", headers=h).json()
    assert [p["session_id"] for p in progress["sessions"]] == [sid]
    assert progress["sessions"][0]["metrics"]  # numeric report figures, flattened
    audit = {(a["action"], a["resource_type"]) for a in api.audit_rows(user_id=api.users["ther1"])}
    assert {("login", "user"), ("create", "patient"), ("start", "session")} <= audit


def _check_exports(api: Api, h: dict[str, str], sid: int, samples: int) -> None:
    def get(fmt: str) -> Any:
        r = api.client.get(f"{V1}/sessions/{sid}/export", headers=h, params={"format": fmt})
        assert r.status_code == 200, (fmt, r.text[:300])
        return r

    csv_text = get("csv").text
    header = csv_text.splitlines()[0].split(",")
    assert "t_s" in header and any(c.startswith("q_rad.") for c in header)
    assert len(csv_text.strip().splitlines()) == samples + 1
    table = pq.read_table(io.BytesIO(get("parquet").content))
    assert table.num_rows == samples and "t_s" in table.column_names
    mot = get("mot").text
    assert "endheader" in mot and "inDegrees=yes" in mot
    assert "endheader" in get("sto").text
    reader = c3d.Reader(io.BytesIO(get("c3d").content))
    assert sum(1 for _ in reader.read_frames()) > 0
    record = get("json").json()
    assert record  # the session record and report
    assert api.audit_rows(action="export")
