"""What the runner reports through the sink becomes rows: events, audit, final status, report,
crash recovery on restart. (The runner itself is exercised in test_api_flow/test_runner_*.)"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from backend.db import crud
from backend.db.session_sink import DbSessionSink
from tests.backend.conftest import Api, patient_body

V1 = "/api/v1"


def _running_session(api: Api) -> int:
    from backend.api.devices import device_names

    pid = api.post(f"{V1}/patients", "ther1", json=patient_body("MRN-SINK")).json()["id"]
    sid = api.post(
        f"{V1}/sessions",
        "ther1",
        json={"patient_id": pid, "device": device_names()[0], "mode": "passive",
              "trajectory": "gait", "duration_s": 5},
    ).json()["id"]  # fmt: skip
    with api.app.state.db.session() as db:
        crud.transition(db, session_id=sid, action="start")
    return int(sid)


def test_events_and_the_end_are_recorded(api: Api) -> None:
    sid = _running_session(api)
    sink = DbSessionSink(api.app.state.db)
    sink.on_event(sid, "fault", 1.25, {"code": "joint_limit", "value": np.float64(2.61),
                                       "limit": 2.36, "bad": math.nan})  # fmt: skip
    sink.on_event(sid, "estop_applied", 1.251, {"tick": 1251})
    report = {"samples": 5001, "summary": {"tracking_rms_deg": np.float32(1.5)},
              "per_stride": [{"i": 0}], "inf": math.inf}  # fmt: skip
    sink.on_finished(sid, "estopped", report, {"duration_s": 5.0, "ticks": 5001})
    row = api.get(f"{V1}/sessions/{sid}", "ther1").json()
    assert row["status"] == "estopped" and row["ended_at"] is not None
    assert row["summary"] == {"duration_s": 5.0, "ticks": 5001}
    fault = [e for e in row["events"] if e["kind"] == "fault"][0]
    assert fault["t_s"] == 1.25 and fault["data"]["value"] == 2.61 and fault["data"]["bad"] is None
    stored = api.get(f"{V1}/sessions/{sid}/report", "ther1").json()["report"]
    assert stored["summary"]["tracking_rms_deg"] == 1.5 and stored["inf"] is None
    audit = api.audit_rows(resource_type="session", resource_id=str(sid))
    assert {a["action"] for a in audit} >= {"fault", "estop"}
    progress = api.get(f"{V1}/patients/{row['patient_id']}/progress", "ther1").json()
    assert progress["sessions"][0]["metrics"]["summary.tracking_rms_deg"] == 1.5
    assert "per_stride" not in str(progress["sessions"][0]["metrics"])


def test_an_estop_by_the_loop_outranks_the_stop_the_api_recorded(api: Api) -> None:
    sid = _running_session(api)
    with api.app.state.db.session() as db:
        crud.transition(db, session_id=sid, action="stop")
    sink = DbSessionSink(api.app.state.db)
    sink.on_finished(sid, "estopped", None, {"ticks": 10})
    assert api.get(f"{V1}/sessions/{sid}", "ther1").json()["status"] == "estopped"
    sid2 = _running_session_second(api)
    with api.app.state.db.session() as db:
        crud.transition(db, session_id=sid2, action="estop")
    sink.on_finished(sid2, "stopped", None, {"ticks": 10})  # never downgraded
    assert api.get(f"{V1}/sessions/{sid2}", "ther1").json()["status"] == "estopped"


def _running_session_second(api: Api) -> int:
    pid = api.get(f"{V1}/patients", "ther1").json()["items"][0]["id"]
    from backend.api.devices import device_names

    sid = api.post(
        f"{V1}/sessions",
        "ther1",
        json={"patient_id": pid, "device": device_names()[0], "mode": "passive",
              "trajectory": "gait", "duration_s": 5},
    ).json()["id"]  # fmt: skip
    with api.app.state.db.session() as db:
        crud.transition(db, session_id=sid, action="start")
    return int(sid)


class _RecoveringRunner:
    """A runner that has nothing running and recovers what a dead worker left on disk."""

    def __init__(self) -> None:
        self.recovered: list[tuple[int, str]] = []

    def recover(self, session_id: int, telemetry_dir: str) -> dict[str, Any]:
        self.recovered.append((session_id, telemetry_dir))
        return {"ticks": 1234, "duration_s": 1.234, "report": {"samples": 1234}}

    def shutdown(self) -> None:
        pass

    def live_status(self, session_id: int) -> None:
        return None


def test_restart_interrupts_and_stores_what_was_recovered(make_api: Any) -> None:
    first = make_api()
    sid = _running_session(first)
    with first.app.state.db.session() as db:
        from backend.db.models import TherapySession

        row = db.get(TherapySession, sid)
        assert row is not None
        row.telemetry_dir = "/data/sessions/x"
    runner = _RecoveringRunner()
    from fastapi.testclient import TestClient

    from backend.main import create_app

    settings = first.app.state.settings.model_copy(update={"start_runner": True})
    app = create_app(settings, runner_factory=lambda s: runner)  # type: ignore[arg-type,return-value]
    with TestClient(app) as client:  # a new server process on the same database
        r = client.get(f"{V1}/sessions/{sid}", headers=first.h("ther1")).json()
    assert runner.recovered == [(sid, "/data/sessions/x")]
    assert r["status"] == "interrupted"
    assert r["summary"]["recovered"] is True and r["summary"]["ticks"] == 1234
    rep = first.get(f"{V1}/sessions/{sid}/report", "ther1").json()
    assert rep["report"] == {"samples": 1234} and rep["status"] == "interrupted"


def test_a_read_never_sees_the_finished_event_without_its_summary(api: Api) -> None:
    """The runner's end (summary + ``finished`` event, one transaction) can commit between a
    reader's two statements; ``session_with_events`` must still give both or neither."""
    from backend.db.models import TherapySession

    sid = _running_session(api)
    database = api.app.state.db
    with database.session() as db:
        crud.transition(db, session_id=sid, action="stop")
    sink = DbSessionSink(database)
    with database.read_session() as reader:
        row = reader.get(TherapySession, sid)
        assert row is not None and row.status == "stopped" and "ticks" not in (row.summary or {})
        sink.on_finished(sid, "stopped", None, {"duration_s": 1.0, "ticks": 1001})
        # the race itself: a second statement sees the event the first one's row predates
        naive = [e.kind for e in crud.list_events(reader, session_id=sid)]
        assert "finished" in naive and "ticks" not in (row.summary or {})
        fresh, events = crud.session_with_events(reader, row)
        assert "finished" in [e.kind for e in events]
        assert fresh.summary["ticks"] == 1001
    body = api.get(f"{V1}/sessions/{sid}", "ther1").json()
    assert body["summary"]["ticks"] == 1001 and body["events"][-1]["kind"] == "finished"
