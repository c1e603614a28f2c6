"""Records API on SQLite and PostgreSQL: login, patients, plans, sessions, validation."""

from __future__ import annotations

from typing import Any

import pytest

from tests.backend.conftest import TEST_PASSWORD, Api, patient_body

V1 = "/api/v1"


def _login(api: Api, username: str, password: str) -> Any:
    return api.client.post(f"{V1}/auth/token", data={"username": username, "password": password})


def test_health_names_the_database(api: Api, db_url: str) -> None:
    r = api.client.get(f"{V1}/health")
    assert r.status_code == 200
    assert r.json()["database"] == ("sqlite" if db_url.startswith("sqlite") else "postgresql")


def test_login_issues_a_token_that_works_and_failures_are_audited(api: Api) -> None:
    r = _login(api, "ther1", TEST_PASSWORD)
    assert r.status_code == 200, r.text
    token = r.json()["access_token"]
    assert r.json()["expires_in"] == 15 * 60
    me = api.client.get(f"{V1}/users/me", headers={"Authorization": f"Bearer {token}"})
    assert me.json()["username"] == "ther1"
    fresh = api.client.post(f"{V1}/auth/refresh", headers={"Authorization": f"Bearer {token}"})
    assert fresh.status_code == 200 and fresh.json()["expires_in"] == 15 * 60
    again = api.client.get(
        f"{V1}/users/me", headers={"Authorization": f"Bearer {fresh.json()['access_token']}"}
    )
    assert again.json()["username"] == "ther1"
    assert api.client.post(f"{V1}/auth/refresh").status_code == 401
    bad = _login(api, "ther1", "wrong-password")
    assert bad.status_code == 401 and "incorrect" in bad.json()["detail"]
    nobody = _login(api, "nobody", "wrong-password")
    assert nobody.status_code == 401
    logins = api.audit_rows(action="login")
    assert [(r["username"], r["outcome"]) for r in logins] == [
        ("ther1", "success"),
        ("ther1", "failure"),
        ("nobody", "failure"),
    ]


def test_login_rate_limit_refuses_with_429_and_retry_after(make_api: Any) -> None:
    api = make_api(login_rate_limit_per_minute=3)
    codes = [_login(api, "ther2", f"wrong-{i}-password").status_code for i in range(3)]
    assert codes == [401, 401, 401]
    r = _login(api, "ther2", TEST_PASSWORD)  # even the right password waits
    assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1
    assert api.audit_rows(outcome="rate_limited")


def test_bad_and_expired_tokens_are_401(api: Api) -> None:
    from backend.security import create_access_token
    from tests.backend.conftest import TEST_SECRET

    for header in ("Bearer nonsense", "Bearer " + "a" * 5000, "Basic abc"):
        r = api.client.get(f"{V1}/patients", headers={"Authorization": header})
        assert r.status_code == 401, header
    expired, _ = create_access_token(user_id=1, role="admin", secret=TEST_SECRET, expire_minutes=0)
    r = api.client.get(f"{V1}/patients", headers={"Authorization": f"Bearer {expired}"})
    assert r.status_code == 401 and "expired" in r.json()["detail"]
    forged, _ = create_access_token(
        user_id=1, role="admin", secret="another-secret-" + "y" * 40, expire_minutes=5
    )
    r = api.client.get(f"{V1}/patients", headers={"Authorization": f"Bearer {forged}"})
    assert r.status_code == 401


def test_patient_crud_search_sort_paginate(api: Api) -> None:
    names = ["Zed", "Adams", "Moore", "Baker", "Young"]
    for i, last in enumerate(names):
        r = api.post(f"{V1}/patients", "ther1", json=patient_body(f"MRN-{i}", last_name=last))
        assert r.status_code == 201, r.text
        assert r.json()["care_team_ids"] == [api.users["ther1"]]
    r = api.get(f"{V1}/patients", "ther1", params={"sort": "last_name", "limit": 2})
    page = r.json()
    assert page["total"] == 5 and [p["last_name"] for p in page["items"]] == ["Adams", "Baker"]
    r = api.get(f"{V1}/patients", "ther1", params={"sort": "-last_name", "offset": 1, "limit": 2})
    assert [p["last_name"] for p in r.json()["items"]] == ["Young", "Moore"]
    r = api.get(f"{V1}/patients", "ther1", params={"q": "oor"})
    assert [p["last_name"] for p in r.json()["items"]] == ["Moore"]
    r = api.get(f"{V1}/patients", "ther1", params={"q": "mrn-3"})
    assert [p["mrn"] for p in r.json()["items"]] == ["MRN-3"]
    dup = api.post(f"{V1}/patients", "ther1", json=patient_body("MRN-0"))
    assert dup.status_code == 409 and "MRN" in dup.json()["detail"]
    pid = page["items"][0]["id"]
    r = api.patch(f"{V1}/patients/{pid}", "ther1", json={"notes": "walks with a cane"})
    assert r.status_code == 200 and r.json()["notes"] == "walks with a cane"
    assert r.json()["version"] == 2 and r.headers["ETag"] == '"2"'
    stale = api.patch(
        f"{V1}/patients/{pid}", "ther1", json={"notes": "x"}, headers={"If-Match": '"1"'}
    )
    assert stale.status_code == 412
    assert api.get(f"{V1}/patients/{pid}", "ther1").json()["notes"] == "walks with a cane"
    assert api.delete(f"{V1}/patients/{pid}", "ther1").status_code == 204
    assert api.get(f"{V1}/patients/{pid}", "ther1").status_code == 404


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("first_name", "Ad\x00a"),
        ("first_name", "x" * 101),
        ("first_name", "\ud800"),
        ("notes", "n" * 10_001),
        ("height_m", 1e400),
        ("height_m", 9.0),
        ("mass_kg", -1),
        ("mrn", "MRN 1; DROP TABLE patients"),
        ("birth_date", "2999-01-01"),
        ("rom_limits_rad", {"knee_flexion": [1.0, 0.5]}),
        ("rom_limits_rad", {"elbow": [0.0, 1.0]}),
        ("care_team_ids", [2**40]),
        ("unknown_field", 1),
    ],
)
def test_bad_patient_fields_are_422_naming_the_field(api: Api, field: str, value: Any) -> None:
    body = patient_body()
    body[field] = value
    if value == "\ud800" or value == 1e400:
        import json

        raw = json.dumps(body).replace("Infinity", "1e400")  # lone surrogate stays escaped
        r = api.post(
            f"{V1}/patients", "ther1", content=raw, headers={"Content-Type": "application/json"}
        )
    else:
        r = api.post(f"{V1}/patients", "ther1", json=body)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert isinstance(detail, list) and detail[0]["msg"]
    assert any(field in map(str, d["loc"]) for d in detail) or field in detail[0]["msg"]


def test_query_and_path_overflow_and_nul_are_422(api: Api) -> None:
    for path, params in [
        (f"{V1}/patients/{2**63}", {}),
        (f"{V1}/patients/0", {}),
        (f"{V1}/patients", {"limit": 10**30}),
        (f"{V1}/patients", {"offset": -1}),
        (f"{V1}/patients", {"q": "a\x00b"}),
        (f"{V1}/patients", {"sort": "password_hash"}),
        (f"{V1}/sessions", {"status": "exploded"}),
    ]:
        r = api.get(path, "admin", params=params)
        assert r.status_code == 422, (path, params, r.text)
    r = api.post(
        f"{V1}/patients",
        "ther1",
        content=b"{" + b"a" * 2_000_000,
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code == 413
    r = api.post(
        f"{V1}/patients",
        "ther1",
        content=b"\xff\xfe{",
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code == 400 and r.json()["detail"]  # unparseable body


def test_plan_progression_changes_parameters_session_by_session(api: Api) -> None:
    pid = api.post(f"{V1}/patients", "ther1", json=patient_body()).json()["id"]
    from backend.api.devices import device_names

    device = device_names()[0]
    plan = api.post(
        f"{V1}/plans",
        "ther1",
        json={
            "patient_id": pid,
            "name": "gait wk1",
            "device": device,
            "mode": "active-assist",
            "trajectory": "gait",
            "parameters": {"guidance_pct": 100, "speed": "Slow"},
            "duration_s": 60,
            "progression": [
                {"parameter": "guidance_pct", "step_per_session": -30, "min": 40, "max": 100}
            ],
        },
    )
    assert plan.status_code == 201, plan.text
    plan_id = plan.json()["id"]
    guidance = []
    for _ in range(4):
        s = api.post(f"{V1}/sessions", "ther1", json={"plan_id": plan_id})
        assert s.status_code == 201, s.text
        assert s.json()["status"] == "scheduled" and s.json()["patient_id"] == pid
        guidance.append(s.json()["parameters"]["guidance_pct"])
    assert guidance == [100, 70, 40, 40]  # clamped at min
    bad2 = api.post(
        f"{V1}/plans",
        "ther1",
        json={
            "patient_id": pid,
            "name": "x",
            "device": device,
            "mode": "passive",
            "trajectory": "gait",
            "parameters": {"speed": "Free", "scenario": "suspended"},
            "duration_s": 10,
            "progression": [{"parameter": "speed", "step_per_session": 1}],
        },
    )
    assert bad2.status_code == 422 and "progression" in bad2.text
    unknown_device = api.post(
        f"{V1}/sessions",
        "ther1",
        json={
            "patient_id": pid,
            "device": "no-such-exo",
            "mode": "passive",
            "trajectory": "gait",
            "duration_s": 10,
        },
    )
    assert unknown_device.status_code == 422 and "device" in unknown_device.text
    too_much = api.post(
        f"{V1}/sessions",
        "ther1",
        json={"plan_id": plan_id, "parameters": {"guidance_pct": 180}},
    )
    assert too_much.status_code == 422 and "guidance_pct" in too_much.text


def test_status_machine_refuses_illegal_transitions_with_409(api: Api) -> None:
    from backend.db import crud

    pid = api.post(f"{V1}/patients", "ther1", json=patient_body()).json()["id"]
    from backend.api.devices import device_names

    s = api.post(
        f"{V1}/sessions",
        "ther1",
        json={
            "patient_id": pid,
            "device": device_names()[0],
            "mode": "passive",
            "trajectory": "gait",
            "duration_s": 5,
        },
    ).json()
    for action in ("pause", "resume", "stop", "estop"):
        r = api.post(f"{V1}/sessions/{s['id']}/{action}", "ther1")
        assert r.status_code == 409, (action, r.text)
        assert "scheduled" in r.json()["detail"]
    # The machine itself, transition by transition (the DB enforces it atomically).
    with api.app.state.db.session() as db:
        assert crud.transition(db, session_id=s["id"], action="start") == "running"
        assert crud.transition(db, session_id=s["id"], action="pause") == "paused"
        with pytest.raises(crud.ConflictError):
            crud.transition(db, session_id=s["id"], action="pause")
        assert crud.transition(db, session_id=s["id"], action="resume") == "running"
        assert crud.transition(db, session_id=s["id"], action="estop") == "estopped"
        for action in ("start", "pause", "resume", "stop", "estop", "complete"):
            with pytest.raises(crud.ConflictError):
                crud.transition(db, session_id=s["id"], action=action)
    r = api.get(f"{V1}/sessions/{s['id']}", "ther1").json()
    assert r["status"] == "estopped" and r["ended_at"] is not None
    assert api.delete(f"{V1}/sessions/{s['id']}", "ther1").status_code == 409
    report = api.get(f"{V1}/sessions/{s['id']}/report", "ther1")
    assert report.status_code == 409


def test_restart_marks_left_running_sessions_interrupted(make_api: Any) -> None:
    from backend.db import crud

    api = make_api()
    pid = api.post(f"{V1}/patients", "ther1", json=patient_body()).json()["id"]
    from backend.api.devices import device_names

    sid = api.post(
        f"{V1}/sessions",
        "ther1",
        json={
            "patient_id": pid,
            "device": device_names()[0],
            "mode": "passive",
            "trajectory": "gait",
            "duration_s": 5,
        },
    ).json()["id"]
    with api.app.state.db.session() as db:
        crud.transition(db, session_id=sid, action="start")
    again = make_api()  # a new server process on the same database
    row = again.get(f"{V1}/sessions/{sid}", "ther1").json()
    assert row["status"] == "interrupted"
    assert [e["kind"] for e in row["events"]][-1] == "interrupted"
