"""The runner behind the API, on SQLite and PostgreSQL: e-stop over HTTP reaches the loop within
one tick; a finished session exports every format, read back, de-identified for researchers,
one audit row per export."""

from __future__ import annotations

import csv
import io
import time
from pathlib import Path
from typing import Any

import c3d
import numpy as np
import pyarrow.parquet as pq
import pytest

from backend.services import telemetry_store as store
from tests.backend.conftest import Api, patient_body
from tests.backend.test_exports import parse_opensim_storage

V1 = "/api/v1"
TEST_LOOP = "tests.backend.test_runner_support:make_loop"
IDENTITY = ("MRN-RUN-1", "Ada", "Lovelace", "1961-05-04")


@pytest.fixture
def run_api(make_api: Any, monkeypatch: pytest.MonkeyPatch) -> Api:
    monkeypatch.setenv("EXO_RUNNER_LOOP", TEST_LOOP)
    api: Api = make_api(start_runner=True)
    return api


def _session(api: Api, duration_s: float, **parameters: Any) -> int:
    from backend.api.devices import device_names

    pid = api.post(f"{V1}/patients", "ther1", json=patient_body(mrn="MRN-RUN-1")).json()["id"]
    r = api.post(
        f"{V1}/sessions",
        "ther1",
        json={
            "patient_id": pid,
            "device": device_names()[0],
            "mode": "passive",
            "trajectory": "gait",
            "duration_s": duration_s,
            "parameters": parameters,
        },
    )
    assert r.status_code == 201, r.text
    sid: int = r.json()["id"]
    assert api.post(f"{V1}/sessions/{sid}/start", "ther1").status_code == 200
    return sid


def _wait_live(api: Api, sid: int, t_s: float, timeout_s: float = 20.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        live = api.get(f"{V1}/sessions/{sid}", "ther1").json().get("live")
        if live and live["t_s"] >= t_s:
            return dict(live)
        time.sleep(0.05)
    raise AssertionError("the session did not run")


def test_estop_over_the_api_reaches_the_loop_within_one_tick(run_api: Api) -> None:
    api = run_api
    sid = _session(api, duration_s=30.0)
    live = _wait_live(api, sid, 0.3)
    assert live["mode"] == "passive" and live["tracking_error_max_deg"] >= 0
    before = time.monotonic()
    r = api.post(f"{V1}/sessions/{sid}/estop", "ther1")
    after = time.monotonic()
    assert r.status_code == 200 and r.json()["status"] == "estopped"
    assert api.app.state.runner.wait(sid, 15)
    row = api.get(f"{V1}/sessions/{sid}", "ther1").json()
    assert row["status"] == "estopped"
    kinds = [e["kind"] for e in row["events"]]
    assert "estop" in kinds and "estop_applied" in kinds
    directory = Path(api.app.state.settings.data_dir) / "sessions" / str(sid)
    cols = store.read_columns(directory)
    meta = store.read_meta(directory)
    starts = meta["t0_monotonic_s"] + cols["tick"] * meta["dt_s"] + cols["lateness_s"]
    k_e = int(np.flatnonzero(cols["mode"] == "estop")[0])
    applied = next(e for e in row["events"] if e["kind"] == "estop_applied")
    assert applied["data"]["tick"] == k_e
    # the route handed the command to the runner inside the request
    sent = next(c for c in api.app.state.runner.command_log(sid) if c["kind"] == "estop")
    assert before <= sent["stamped_s"] == applied["data"]["command_sent_monotonic_s"] <= after
    # Within one tick: not before the tick during which it was sent, and no later than the
    # first tick that began once it was in the worker's pipe.
    assert k_e >= int(np.searchsorted(starts, sent["stamped_s"], side="right")) - 1
    assert k_e <= int(np.searchsorted(starts, sent["written_s"], side="right")), k_e
    audit = api.audit_rows(action="estop", resource_id=str(sid))
    assert audit, "e-stops are audited"


def test_a_finished_session_exports_every_format(run_api: Api) -> None:
    api = run_api
    sid = _session(api, duration_s=1.5, amplitude_scale=0.4)
    assert api.app.state.runner.wait(sid, 20)
    row = api.get(f"{V1}/sessions/{sid}", "ther1").json()
    assert row["status"] == "completed"
    report = api.get(f"{V1}/sessions/{sid}/report", "ther1")
    assert report.status_code == 200, report.text
    files: dict[tuple[str, str], bytes] = {}
    for user in ("ther1", "res"):
        for fmt in ("csv", "parquet", "mot", "sto", "c3d", "json"):
            r = api.get(f"{V1}/sessions/{sid}/export", user, params={"format": fmt})
            assert r.status_code == 200, (user, fmt, r.text)
            assert f"session-{sid}.{fmt}" in r.headers["content-disposition"]
            files[(user, fmt)] = r.content
    # read back
    _, labels, data = parse_opensim_storage(files[("ther1", "mot")].decode())
    knee = data[:, labels.index("knee_angle_r")]
    assert data.shape[0] == 1500 and 15 < np.max(np.abs(knee)) < 25  # 0.4 rad ≈ 23°
    parse_opensim_storage(files[("ther1", "sto")].decode())
    reader = c3d.Reader(io.BytesIO(files[("ther1", "c3d")]))
    assert sum(1 for _ in reader.read_frames()) == 150
    table = pq.read_table(io.BytesIO(files[("ther1", "parquet")]))
    assert table.num_rows == 1500 and "q_rad.right_knee_flexion" in table.column_names
    rows = list(csv.reader(io.StringIO(files[("ther1", "csv")].decode())))
    assert len(rows) == 1501
    assert b"MRN-RUN-1" in files[("ther1", "json")]
    for fmt in ("csv", "parquet", "mot", "sto", "c3d", "json"):
        for needle in IDENTITY:
            assert needle.encode() not in files[("res", fmt)], (fmt, needle)
    audit = api.audit_rows(action="export", resource_id=str(sid))
    assert len(audit) == 12
    assert {(a["detail"]["format"], a["detail"]["deidentified"]) for a in audit} == {
        (f, d) for f in ("csv", "parquet", "mot", "sto", "c3d", "json") for d in (False, True)
    }
    # not on ther2's care team: 404, and no file
    assert (
        api.get(f"{V1}/sessions/{sid}/export", "ther2", params={"format": "csv"}).status_code == 404
    )
    bad = api.get(f"{V1}/sessions/{sid}/export", "ther1", params={"format": "xlsx"})
    assert bad.status_code == 422


def test_concurrent_sessions_through_the_api_keep_their_own_records(run_api: Api) -> None:
    from backend.api.devices import device_names

    api = run_api
    amplitudes = [0.3, 0.45, 0.6]  # amplitude_scale: the product's feasibility check reads it
    sids = []
    for i, amp in enumerate(amplitudes):
        pid = api.post(f"{V1}/patients", "ther1", json=patient_body(mrn=f"MRN-K{i}")).json()["id"]
        sid = api.post(
            f"{V1}/sessions",
            "ther1",
            json={
                "patient_id": pid,
                "device": device_names()[0],
                "mode": "passive",
                "trajectory": "gait",
                "duration_s": 2.0 if i != 1 else 30.0,
                "parameters": {"amplitude_scale": amp},
            },
        ).json()["id"]
        sids.append(sid)
    for sid in sids:  # all three run at once, each in its own worker
        assert api.post(f"{V1}/sessions/{sid}/start", "ther1").status_code == 200
    _wait_live(api, sids[1], 0.5)
    assert api.post(f"{V1}/sessions/{sids[1]}/estop", "ther1").status_code == 200
    for sid in sids:
        assert api.app.state.runner.wait(sid, 30)
    rows = [api.get(f"{V1}/sessions/{sid}", "ther1").json() for sid in sids]
    assert [r["status"] for r in rows] == ["completed", "estopped", "completed"]
    for sid, amp, row in zip(sids, amplitudes, rows, strict=True):
        kinds = [e["kind"] for e in row["events"]]
        assert ("estop_applied" in kinds) == (sid == sids[1])
        cols = store.read_columns(Path(api.app.state.settings.data_dir) / "sessions" / str(sid))
        assert np.max(np.abs(cols["q_ref_rad.left_knee_flexion"])) == pytest.approx(amp, abs=0.01)
        assert row["summary"]["ticks"] == cols["t_s"].size
        report = api.get(f"{V1}/sessions/{sid}/report", "ther1").json()["report"]
        assert report["samples"] == cols["t_s"].size
