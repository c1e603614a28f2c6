"""K concurrent writers against a real uvicorn server, on SQLite and PostgreSQL:
no 5xx and no lost update (optimistic concurrency with If-Match; atomic transitions)."""

from __future__ import annotations

import threading
from collections import Counter
from typing import Any

import httpx

from backend.db import crud
from backend.main import create_app
from tests.backend.conftest import SettingsFactory, patient_body, token_for, user_ids
from tests.backend.live_server import live_server

K_WRITERS = 8
EDITS_PER_WRITER = 4
V1 = "/api/v1"


def _run(n: int, target: Any) -> list[Any]:
    results: list[Any] = [None] * n
    errors: list[BaseException] = []
    barrier = threading.Barrier(n)

    def work(i: int) -> None:
        try:
            barrier.wait()
            results[i] = target(i)
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    return results


def test_concurrent_writers_lose_no_update_and_get_no_5xx(make_settings: SettingsFactory) -> None:
    app = create_app(make_settings())
    users = user_ids(app)
    auth = {"Authorization": f"Bearer {token_for(users['ther1'])}"}
    statuses: Counter[int] = Counter()
    lock = threading.Lock()

    def count(r: httpx.Response) -> httpx.Response:
        with lock:
            statuses[r.status_code] += 1
        return r

    with live_server(app) as base, httpx.Client(base_url=base, headers=auth, timeout=60) as c:
        pid = count(c.post(f"{V1}/patients", json=patient_body("MRN-C"))).json()["id"]

        def editor(i: int) -> int:
            retries = 0
            with httpx.Client(base_url=base, headers=auth, timeout=60) as client:
                for j in range(EDITS_PER_WRITER):
                    while True:
                        cur = count(client.get(f"{V1}/patients/{pid}"))
                        notes = cur.json()["notes"]
                        r = count(
                            client.patch(
                                f"{V1}/patients/{pid}",
                                json={"notes": f"{notes}[w{i}e{j}]"},
                                headers={"If-Match": cur.headers["ETag"]},
                            )
                        )
                        if r.status_code == 200:
                            break
                        assert r.status_code == 412, r.text
                        retries += 1
            return retries

        retries = _run(K_WRITERS, editor)

        def creator(i: int) -> int:
            with httpx.Client(base_url=base, headers=auth, timeout=60) as client:
                mine = count(client.post(f"{V1}/patients", json=patient_body(f"MRN-K{i}")))
                same = count(client.post(f"{V1}/patients", json=patient_body("MRN-SAME")))
                assert mine.status_code == 201, mine.text
                return int(same.status_code)

        same_codes = _run(K_WRITERS, creator)
        final = c.get(f"{V1}/patients/{pid}").json()
        total = c.get(f"{V1}/patients").json()["total"]

    tags = [f"[w{i}e{j}]" for i in range(K_WRITERS) for j in range(EDITS_PER_WRITER)]
    assert all(final["notes"].count(t) == 1 for t in tags), final["notes"]  # 0 lost updates
    assert final["version"] == 1 + len(tags)
    assert sorted(same_codes) == [201] + [409] * (K_WRITERS - 1)  # unique MRN under a race
    assert total == 1 + K_WRITERS + 1
    assert not [s for s in statuses if s >= 500], statuses
    assert sum(retries) == statuses[412]  # every conflict was seen and retried


def test_racing_transitions_have_exactly_one_winner(make_settings: SettingsFactory) -> None:
    from sqlalchemy import select

    from backend.db.models import User
    from backend.schemas.patients import PatientCreate

    app = create_app(make_settings())
    db_ = app.state.db
    with db_.session() as db:
        user = db.scalar(select(User).where(User.username == "ther1"))
        assert user is not None
        p = crud.create_patient(db, user=user, data=PatientCreate(**patient_body()).model_dump())
        s = crud.create_session(
            db,
            user=user,
            data={"patient_id": p.id, "device": "x", "mode": "passive", "trajectory": "gait",
                  "duration_s": 5.0},
        )  # fmt: skip
        crud.transition(db, session_id=s.id, action="start")
        sid = s.id

    def try_finish(i: int) -> str:
        action = ("stop", "estop", "pause", "complete")[i % 4]
        try:
            with db_.session() as db:
                crud.transition(db, session_id=sid, action=action)
            return action
        except crud.ConflictError:
            return "refused"

    outcomes = _run(K_WRITERS, try_finish)
    winners = [o for o in outcomes if o != "refused"]
    # Either one terminal action won, or pause won first and one terminal action after it.
    with db_.session() as db:
        from backend.db.models import TherapySession

        final = db.get(TherapySession, sid)
        assert final is not None
        status = final.status
    terminal = [w for w in winners if w != "pause"]
    assert len(terminal) == 1, outcomes
    assert status == {"stop": "stopped", "estop": "estopped", "complete": "completed"}[terminal[0]]
    assert final.version == 2 + len(winners)
    db_.dispose()
