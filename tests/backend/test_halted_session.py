"""A session whose loop stopped for safety (here its plan's own e-stop, as a fault would) is
``estopped`` from that moment, paused or not, and takes no more pause, resume or parameter
change: 409 with the reason, and nothing is recorded as applied; the worker refuses them too
when the API's check is bypassed."""

from __future__ import annotations

import pytest

from backend.services import SessionHalted
from tests.backend.conftest import Api, patient_body
from tests.backend.test_api_flow import _wait

V1 = "/api/v1"


def test_a_safety_stopped_session_cannot_be_resumed_or_changed(product_api: Api) -> None:
    api = product_api
    h = api.h("ther1")
    pid = api.client.post(f"{V1}/patients", headers=h, json=patient_body("MRN-HALT")).json()["id"]
    r = api.client.post(
        f"{V1}/sessions",
        headers=h,
        json={
            "patient_id": pid, "device": "treadmill-3dof", "mode": "passive",
            "trajectory": "gait", "duration_s": 30,
            "parameters": {"scenario": "suspended", "speed": "Slow", "estop_at_s": 1.0},
        },
    )  # fmt: skip
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    assert api.client.post(f"{V1}/sessions/{sid}/start", headers=h).status_code == 200
    _wait(api, h, sid, lambda s: (s["live"] or {}).get("t_s", 0) >= 0.2, 60)
    r = api.client.post(f"{V1}/sessions/{sid}/pause", headers=h)
    assert r.status_code == 200, r.text
    # the plan's e-stop at 1 s of device time comes while paused: the records say so at once
    row = _wait(api, h, sid, lambda s: s["status"] != "paused", 60)
    assert row["status"] == "estopped", row
    assert [e["data"]["cause"] for e in row["events"] if e["kind"] == "safety_stop"] == ["estop"]
    r = api.client.post(f"{V1}/sessions/{sid}/resume", headers=h)
    assert r.status_code == 409, r.text
    assert "estopped" in r.json()["detail"], r.text
    r = api.client.patch(
        f"{V1}/sessions/{sid}/parameters",
        headers=h,
        json={"parameters": {"mode": "active-assist", "guidance_pct": 80.0}},
    )
    assert r.status_code == 409, r.text
    # the worker refuses as well (a command that raced the API's check)
    runner = api.app.state.runner
    with pytest.raises(SessionHalted, match="stopped for safety"):
        runner.set_parameters(sid, {"guidance_pct": 80.0})
    with pytest.raises(SessionHalted, match="cannot resume"):
        runner.resume(sid)
    row = api.client.get(f"{V1}/sessions/{sid}", headers=h).json()
    assert row["status"] == "estopped"
    kinds = [e["kind"] for e in row["events"]]
    assert "resume" not in kinds and "parameter_change" not in kinds and "mode_change" not in kinds
    assert row["parameters"].get("mode", "passive") == "passive"
    # the runner ends it after its hold, e-stopped
    row = _wait(api, h, sid, lambda s: any(e["kind"] == "finished" for e in s["events"]), 60)
    assert row["status"] == "estopped", row["status"]
