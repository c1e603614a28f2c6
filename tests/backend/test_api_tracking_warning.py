"""Tracking warnings and sliding-joint units through the API with the product runner, on
SQLite and PostgreSQL: the session's event list, its report, the patient's progress."""

from __future__ import annotations

import time
from typing import Any

from tests.backend.conftest import Api, patient_body

V1 = "/api/v1"


def _finished(api: Api, sid: int, timeout_s: float = 90.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    row: dict[str, Any] = {}
    while time.monotonic() < deadline:
        row = api.get(f"{V1}/sessions/{sid}", "ther1").json()
        if any(e["kind"] == "finished" for e in row.get("events", [])):
            return row
        time.sleep(0.2)
    raise AssertionError(f"session {sid} did not finish: {row}")


def _run(api: Api, pid: int, **session: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    r = api.post(f"{V1}/sessions", "ther1", json={"patient_id": pid, **session})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    r = api.post(f"{V1}/sessions/{sid}/start", "ther1")
    assert r.status_code == 200, r.text
    row = _finished(api, sid)
    rep = api.get(f"{V1}/sessions/{sid}/report", "ther1")
    assert rep.status_code == 200, rep.text
    return row, rep.json()["report"]


def test_warnings_in_the_event_list_and_report_mm_for_a_sliding_joint(product_api: Api) -> None:
    api = product_api
    pid = api.post(f"{V1}/patients", "ther1", json=patient_body("MRN-TW")).json()["id"]
    # a value out of range is a 422 naming the parameter, not a 500
    bad = api.post(
        f"{V1}/sessions",
        "ther1",
        json={"patient_id": pid, "device": "treadmill-3dof", "mode": "passive",
              "trajectory": "gait", "duration_s": 2, "parameters": {"tracking_warning_deg": -3}},
    )  # fmt: skip
    assert bad.status_code == 422 and "tracking_warning_deg" in bad.text, bad.text
    # full-7dof's walking default with a tight threshold (its ankle lags a few degrees at the
    # start): warnings in the event list as in the report; the knee displacement in mm
    row, report = _run(
        api,
        pid,
        device="full-7dof",
        mode="passive",
        trajectory="gait",
        duration_s=1.5,
        parameters={"speed": "VerySlow", "belt_adapted": True, "tracking_warning_deg": 3,
                    "tracking_warning_hold_s": 0.1},
    )  # fmt: skip
    # (a host stall may e-stop it early — the watchdog — and leave no warning: still consistent)
    assert row["status"] in ("completed", "estopped"), row["status"]
    warnings = [e for e in row["events"] if e["kind"] == "tracking_warning"]
    if row["status"] == "completed":
        assert warnings, [e["kind"] for e in row["events"]]
    for e in warnings:
        assert e["t_s"] == e["data"]["t_s"] and e["data"]["error_max_deg"] > 3.0
        assert e["data"]["threshold_deg"] == 3.0 and e["data"]["duration_s"] > 0.1
        assert "displacement" not in e["data"]["joint"]  # metres are not judged in degrees
    listed = sorted((e["data"] for e in warnings), key=lambda d: (d["t_s"], d["joint"]))
    assert report["tracking_warnings"] == listed
    assert report["summary"]["tracking_warnings"] == len(warnings)
    disp, knee = report["joints"]["left_knee_displacement"], report["joints"]["left_knee_flexion"]
    assert disp["rom_mm"] is not None and "rom_deg" not in disp and "q_max_deg" not in disp
    assert "rom_deg" in knee and "rom_mm" not in knee
    progress = api.get(f"{V1}/patients/{pid}/progress", "ther1").json()
    last = progress["sessions"][-1]["metrics"]
    assert "joints.left_knee_displacement.rom_mm" in last
    assert "joints.left_knee_displacement.rom_deg" not in last
    assert last["summary.tracking_warnings"] == len(warnings)
