"""Authorization matrix: every role × every endpoint × own / other's patient.

ther1 is on patient A's care team, ther2 on patient B's. For ther1, A is "own" and B is
"other". Admins see everything; researchers read everything de-identified and write nothing.
Refusals are 403 (role) or 404 (object not visible: existence is not revealed) and leave a
"denied" audit row; allowed calls either succeed or meet the status machine (409), never 5xx.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest

from backend.db import crud
from backend.db.models import TherapySession, User
from tests.backend.conftest import Api, patient_body

V1 = "/api/v1"
READ, WRITE, ADMIN_ONLY = "read", "write", "admin"


@dataclass
class World:
    patient: dict[str, int]  # "own" / "other" → patient id
    plan: dict[str, int]
    session: dict[str, int]  # completed sessions with a report
    device: str


def _pat(mrn: str) -> dict[str, Any]:
    from backend.schemas.patients import PatientCreate

    return PatientCreate(**patient_body(mrn)).model_dump()


def _world(api: Api) -> World:
    from backend.api.devices import device_names

    device = device_names()[0]
    ids: dict[str, dict[str, int]] = {"patient": {}, "plan": {}, "session": {}}
    with api.app.state.db.session() as db:
        for key, owner in (("own", "ther1"), ("other", "ther2")):
            user = db.get(User, api.users[owner])
            assert user is not None
            p = crud.create_patient(db, user=user, data=_pat(f"MRN-{key}"))
            plan = crud.create_plan(
                db,
                user=user,
                data={"patient_id": p.id, "name": "plan", "device": device, "mode": "passive",
                      # full-7dof's walking default (its normative gait on the treadmill is
                      # refused at plan time)
                      "trajectory": "gait",
                      "parameters": {"speed": "VerySlow", "belt_adapted": True},
                      "duration_s": 10.0,
                      "progression": []},
            )  # fmt: skip
            s = crud.create_session(db, user=user, data={"plan_id": plan.id})
            crud.transition(db, session_id=s.id, action="start")
            crud.transition(db, session_id=s.id, action="complete")
            crud.save_report(db, session_id=s.id, content={"tracking_rms_deg": {"knee": 1.5}})
            ids["patient"][key], ids["plan"][key], ids["session"][key] = p.id, plan.id, s.id
    return World(**ids, device=device)


def _fresh(api: Api, kind: str, which: str, w: World) -> int:
    """A throw-away record for destructive calls (DELETE), on ``which`` patient's team."""
    owner = "ther1" if which == "own" else "ther2"
    with api.app.state.db.session() as db:
        user = db.get(User, api.users[owner])
        assert user is not None
        if kind == "patient":
            return crud.create_patient(db, user=user, data=_pat(f"MRN-del-{which}-{id(db)}")).id
        if kind == "plan":
            return crud.create_plan(
                db,
                user=user,
                data={"patient_id": w.patient[which], "name": "tmp", "device": w.device,
                      "mode": "passive", "trajectory": "gait", "parameters": {},
                      "duration_s": 5.0, "progression": []},
            ).id  # fmt: skip
        row: TherapySession = crud.create_session(db, user=user, data={"plan_id": w.plan[which]})
        return row.id


@dataclass(frozen=True)
class Endpoint:
    method: str
    path: str  # with {patient}, {plan}, {session} placeholders
    kind: str  # READ / WRITE / ADMIN_ONLY
    scoped: bool  # names a patient-owned object
    ok: tuple[int, ...]  # statuses an allowed caller may get
    body: Callable[[World, str], Any] | None = None
    fresh: str | None = None  # DELETE: make a throw-away record of this kind


def _plan_body(w: World, which: str) -> dict[str, Any]:
    return {"patient_id": w.patient[which], "name": "p", "device": w.device, "mode": "passive",
            "trajectory": "gait", "duration_s": 10}  # fmt: skip


ENDPOINTS: tuple[Endpoint, ...] = (
    Endpoint("GET", "/users/me", READ, False, (200,)),
    Endpoint("POST", "/auth/refresh", READ, False, (200,)),
    Endpoint("GET", "/users", ADMIN_ONLY, False, (200,)),
    Endpoint("POST", "/users", ADMIN_ONLY, False, (201,),
             body=lambda w, k: {"username": f"u{k}{id(w)}", "password": "long-enough-pw",
                                "role": "therapist"}),
    Endpoint("GET", "/users/{user}", ADMIN_ONLY, False, (200,)),
    Endpoint("PATCH", "/users/{user}", ADMIN_ONLY, False, (200,), body=lambda w, k: {"full_name": "T"}),
    Endpoint("GET", "/audit", ADMIN_ONLY, False, (200,)),
    Endpoint("GET", "/devices", READ, False, (200,)),
    Endpoint("GET", "/devices/{device}", READ, False, (200,)),
    Endpoint("GET", "/patients", READ, False, (200,)),
    Endpoint("POST", "/patients", WRITE, False, (201,),
             body=lambda w, k: patient_body(f"MRN-new-{k}-{id(w)}")),
    Endpoint("GET", "/patients/{patient}", READ, True, (200,)),
    Endpoint("PATCH", "/patients/{patient}", WRITE, True, (200,), body=lambda w, k: {"notes": "n"}),
    Endpoint("DELETE", "/patients/{patient}", WRITE, True, (204,), fresh="patient"),
    Endpoint("GET", "/patients/{patient}/progress", READ, True, (200,)),
    Endpoint("GET", "/plans", READ, False, (200,)),
    Endpoint("POST", "/plans", WRITE, True, (201,), body=_plan_body),
    Endpoint("GET", "/plans/{plan}", READ, True, (200,)),
    Endpoint("PATCH", "/plans/{plan}", WRITE, True, (200,), body=lambda w, k: {"name": "renamed"}),
    Endpoint("DELETE", "/plans/{plan}", WRITE, True, (204,), fresh="plan"),
    Endpoint("GET", "/sessions", READ, False, (200,)),
    Endpoint("POST", "/sessions", WRITE, True, (201,), body=lambda w, k: {"plan_id": w.plan[k]}),
    Endpoint("GET", "/sessions/{session}", READ, True, (200,)),
    Endpoint("DELETE", "/sessions/{session}", WRITE, True, (204,), fresh="session"),
    Endpoint("POST", "/sessions/{session}/start", WRITE, True, (409,)),
    Endpoint("POST", "/sessions/{session}/pause", WRITE, True, (409,)),
    Endpoint("POST", "/sessions/{session}/resume", WRITE, True, (409,)),
    Endpoint("POST", "/sessions/{session}/stop", WRITE, True, (409,)),
    Endpoint("POST", "/sessions/{session}/estop", WRITE, True, (409,)),
    Endpoint("PATCH", "/sessions/{session}/parameters", WRITE, True, (409,),
             body=lambda w, k: {"parameters": {"guidance_pct": 50}}),
    Endpoint("GET", "/sessions/{session}/events", READ, True, (200,)),
    Endpoint("GET", "/sessions/{session}/report", READ, True, (200,)),
)  # fmt: skip
#: Added by other parts; in the matrix when their router is mounted.
OPTIONAL_ENDPOINTS: tuple[Endpoint, ...] = (
    Endpoint("GET", "/sessions/{session}/export?format=json", READ, True, (200, 409)),
)
#: Paths the matrix must cover (the records part's routers).
OWN_PREFIXES = ("/users", "/audit", "/devices", "/patients", "/plans", "/sessions")


def _expected(role: str | None, ep: Endpoint, which: str) -> tuple[int, ...]:
    if role is None:
        return (401,)
    if ep.kind == ADMIN_ONLY and role != "admin":
        return (403,)
    if ep.kind == WRITE and role == "researcher":
        return (403,)
    if ep.scoped and role == "therapist" and which == "other":
        return (404,)
    return ep.ok


def _mounted(api: Api) -> set[str]:
    return {getattr(r, "path", "") for r in api.app.routes}


def test_matrix_covers_every_records_endpoint(api: Api) -> None:
    covered = {V1 + ep.path.split("?")[0] for ep in ENDPOINTS + OPTIONAL_ENDPOINTS}
    covered = {
        p.replace("{patient}", "{patient_id}").replace("{plan}", "{plan_id}")
        .replace("{session}", "{session_id}").replace("{user}", "{user_id}")
        .replace("{device}", "{name}")
        for p in covered
    }  # fmt: skip
    mine = {
        p for p in _mounted(api)
        if p.startswith(V1) and p[len(V1):].startswith(OWN_PREFIXES)
        and not p.endswith(("/stream", "/viewer")) and "/viewer/" not in p
    }  # fmt: skip
    assert mine - covered == set()


@pytest.mark.parametrize("principal", ["admin", "ther1", "res", None])
def test_authorization_matrix(api: Api, principal: str | None) -> None:
    w = _world(api)
    mounted = _mounted(api)
    role = {"admin": "admin", "ther1": "therapist", "res": "researcher", None: None}[principal]
    endpoints = list(ENDPOINTS) + [
        ep for ep in OPTIONAL_ENDPOINTS
        if V1 + ep.path.split("?")[0].replace("{session}", "{session_id}") in mounted
    ]  # fmt: skip
    failures = []
    for ep in endpoints:
        for which in ("own", "other") if ep.scoped else ("own",):
            ids = {
                "patient": w.patient[which],
                "plan": w.plan[which],
                "session": w.session[which],
                "user": api.users["ther2"],
                "device": w.device,
            }
            if ep.fresh is not None:
                ids[ep.fresh] = _fresh(api, ep.fresh, which, w)
            path = V1 + ep.path.format(**ids)
            headers = api.h(principal) if principal else {}
            body = ep.body(w, which) if ep.body else None
            n_denied = len(api.audit_rows(outcome="denied"))
            r = api.client.request(ep.method, path, headers=headers, json=body)
            want = _expected(role, ep, which)
            if r.status_code not in want:
                failures.append(f"{principal} {ep.method} {path} ({which}): {r.status_code} "
                                f"not in {want}: {r.text[:200]}")  # fmt: skip
                continue
            assert r.status_code < 500
            if r.status_code >= 400:
                assert isinstance(r.json()["detail"], str | list) and r.json()["detail"]
            if r.status_code in (403, 404):
                denied = api.audit_rows(outcome="denied")
                assert len(denied) == n_denied + 1, f"no denied audit row for {ep.method} {path}"
                assert denied[-1]["user_id"] == api.users[principal]
    assert not failures, "\n".join(failures)

    if principal is None:
        return
    # Reads and changes left audit rows naming the user.
    rows = api.audit_rows(user_id=api.users[principal], outcome="success")
    actions = {r["action"] for r in rows}
    assert {"read", "list"} <= actions
    if role != "researcher":
        assert {"create", "update", "delete"} <= actions


def test_lists_are_scoped_and_researchers_see_no_identity(api: Api) -> None:
    w = _world(api)
    own = api.get(f"{V1}/patients", "ther1").json()
    assert [p["id"] for p in own["items"]] == [w.patient["own"]]
    sessions = api.get(f"{V1}/sessions", "ther1").json()["items"]
    assert {s["patient_id"] for s in sessions} == {w.patient["own"]}
    plans = api.get(f"{V1}/plans", "ther1").json()["items"]
    assert {p["patient_id"] for p in plans} == {w.patient["own"]}
    assert api.get(f"{V1}/patients", "admin").json()["total"] == 2
    research = api.get(f"{V1}/patients", "res").json()
    assert research["total"] == 2
    identifying = {"mrn", "first_name", "last_name", "birth_date", "notes"}
    for row in research["items"]:
        assert identifying.isdisjoint(row) and row["deidentified"] is True
        assert 0 <= row["age_years"] <= 90
    one = api.get(f"{V1}/patients/{w.patient['other']}", "res").json()
    assert identifying.isdisjoint(one)
    # A researcher cannot find a patient by name, nor order by it.
    assert api.get(f"{V1}/patients", "res", params={"q": "Lovelace"}).json()["total"] == 0
    assert api.get(f"{V1}/patients", "res", params={"sort": "last_name"}).status_code == 422
    # ther1 leaves the care team of A: A disappears for ther1.
    r = api.patch(
        f"{V1}/patients/{w.patient['own']}", "ther1", json={"care_team_ids": [api.users["ther2"]]}
    )
    assert r.status_code == 200
    assert api.get(f"{V1}/patients/{w.patient['own']}", "ther1").status_code == 404
    # Care teams hold therapists only.
    r = api.patch(
        f"{V1}/patients/{w.patient['other']}", "admin", json={"care_team_ids": [api.users["res"]]}
    )
    assert r.status_code == 422 and "care_team_ids" in r.text


def test_estop_is_audited_and_admin_cannot_lock_themselves_out(api: Api) -> None:
    w = _world(api)
    r = api.post(f"{V1}/sessions/{w.session['own']}/estop", "ther1")
    assert r.status_code == 409  # completed: nothing to stop, but the attempt is on record
    rows = api.audit_rows(action="estop")
    assert rows and rows[-1]["outcome"] == "refused" and rows[-1]["user_id"] == api.users["ther1"]
    me = api.users["admin"]
    assert api.patch(f"{V1}/users/{me}", "admin", json={"role": "therapist"}).status_code == 422
    assert api.get(f"{V1}/users/me", "admin").json()["role"] == "admin"
