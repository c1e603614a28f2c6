"""The fast read path of ``GET /patients``: cached principal, read-only session, group-committed
audit rows. Faster must not mean weaker: a deactivated or demoted user is refused or downgraded
at once, every acknowledged read has its committed audit row, a failed audit write is a 503."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest
from sqlalchemy import event, func, select, text, update
from sqlalchemy.exc import OperationalError

from backend.db.audit_writer import AuditWriter, audit_values
from backend.db.engine import Database
from backend.db.models import AuditLog, User
from tests.backend.conftest import Api, ApiFactory, patient_body

V1 = "/api/v1"


def _patients(api: Api, n: int, owner: str = "ther1") -> list[int]:
    ids = []
    for i in range(n):
        r = api.post(
            f"{V1}/patients", owner, json=patient_body(f"MRN-H{i:03d}", last_name=f"L{i:03d}")
        )
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    return ids


def _list_audit_count(api: Api, username: str) -> int:
    with api.app.state.db.session() as db:
        stmt = (
            select(func.count())
            .select_from(AuditLog)
            .where(AuditLog.username == username, AuditLog.action == "list")
        )
        return int(db.scalar(stmt) or 0)


@pytest.fixture
def restore_ther1(api: Api) -> Any:
    """The test users outlive a test (only the data tables are emptied): undo changes."""
    yield
    with api.app.state.db.session() as db:
        user = db.get(User, api.users["ther1"])
        assert user is not None
        user.is_active, user.role = True, "therapist"


def test_list_rows_equal_the_single_record_reads(api: Api) -> None:
    """The row path (no ORM objects, care teams aggregated in SQL) serialises exactly like the
    ORM path of GET /patients/{id}, and the total is right across pages."""
    ids = _patients(api, 7)
    # a second care-team member on one patient: the aggregated ids come back sorted
    r = api.patch(
        f"{V1}/patients/{ids[3]}", "ther1",
        json={"care_team_ids": [api.users["ther2"], api.users["ther1"]]},
    )  # fmt: skip
    assert r.status_code == 200, r.text
    page = api.get(f"{V1}/patients?limit=50", "ther1").json()
    assert page["total"] == 7 and [p["id"] for p in page["items"]] == ids
    for item in page["items"]:
        assert item == api.get(f"{V1}/patients/{item['id']}", "ther1").json()
    assert page["items"][3]["care_team_ids"] == sorted([api.users["ther1"], api.users["ther2"]])
    two = api.get(f"{V1}/patients?limit=2&offset=2", "ther1").json()
    assert two["total"] == 7 and [p["id"] for p in two["items"]] == ids[2:4]
    exact = api.get(f"{V1}/patients?limit=7", "ther1").json()  # a full page, nothing beyond
    assert exact["total"] == 7 and len(exact["items"]) == 7
    # ther2 sees only the one shared patient; the researcher gets de-identified rows
    other = api.get(f"{V1}/patients", "ther2").json()
    assert [p["id"] for p in other["items"]] == [ids[3]] and other["total"] == 1
    res = api.get(f"{V1}/patients", "res").json()
    assert res["total"] == 7 and all("mrn" not in p and p["deidentified"] for p in res["items"])


def test_a_deactivated_user_is_refused_at_the_next_read(api: Api, restore_ther1: Any) -> None:
    _patients(api, 1)
    assert api.get(f"{V1}/patients", "ther1").status_code == 200  # principal now cached
    assert api.app.state.principals.hits + api.app.state.principals.misses > 0
    r = api.patch(f"{V1}/users/{api.users['ther1']}", "admin", json={"is_active": False})
    assert r.status_code == 200, r.text
    r = api.get(f"{V1}/patients", "ther1")
    assert r.status_code == 401, "a cached principal outlived the deactivation"


def test_a_role_change_applies_at_the_next_read(api: Api, restore_ther1: Any) -> None:
    _patients(api, 2)
    assert "mrn" in api.get(f"{V1}/patients", "ther1").json()["items"][0]
    r = api.patch(f"{V1}/users/{api.users['ther1']}", "admin", json={"role": "researcher"})
    assert r.status_code == 200, r.text
    items = api.get(f"{V1}/patients", "ther1").json()["items"]
    assert items and all(p.get("deidentified") and "mrn" not in p for p in items)


def test_a_change_made_by_another_process_applies_within_the_cache_ttl(
    make_api: ApiFactory,
) -> None:
    api = make_api(principal_cache_s=0.3)
    try:
        _deactivate_elsewhere(api)
    finally:
        with api.app.state.db.session() as db:
            db.execute(update(User).where(User.id == api.users["ther1"]).values(is_active=True))


def _deactivate_elsewhere(api: Api) -> None:
    _patients(api, 1)
    assert api.get(f"{V1}/patients", "ther1").status_code == 200
    # as `exo users` would: another engine, raw SQL (no ORM event in this process's session)
    other = Database(api.db_url)
    with other.engine.begin() as conn:
        conn.execute(update(User).where(User.id == api.users["ther1"]).values(is_active=False))
    other.dispose()
    time.sleep(0.4)
    assert api.get(f"{V1}/patients", "ther1").status_code == 401


def test_the_cache_never_outlives_the_token_and_empties_on_a_user_change() -> None:
    from backend.api.principal import USERS_EPOCH, Principal, PrincipalCache

    cache = PrincipalCache(ttl_s=60.0)
    p = Principal(id=1, username="u", role="therapist")
    now = time.monotonic()
    cache.put("short", p, time.time() + 0.5, USERS_EPOCH.value)  # token expires in 0.5 s
    cache.put("long", p, time.time() + 900, USERS_EPOCH.value)
    assert cache.get("short", now) == p and cache.get("long", now) == p
    assert cache.get("short", now + 0.6) is None, "kept past the token's expiry"
    assert cache.get("long", now + 0.6) == p
    assert cache.get("long", now + 61) is None, "kept past the TTL"
    cache.put("stale", p, time.time() + 900, USERS_EPOCH.value - 1)  # read before a change
    assert cache.get("stale", now) is None
    USERS_EPOCH.bump()  # any users row changed in this process
    assert cache.get("long", now) is None
    cache.put("gone", Principal(1, "u", "therapist", is_active=False), time.time() + 900, 0)
    assert cache.get("gone", now) is None


def test_every_acknowledged_read_has_its_committed_audit_row(api: Api) -> None:
    """Concurrent reads: each 200 is sent only after its audit row is committed, so right
    after the last response there are exactly as many rows as reads; and they were
    group-committed (fewer transactions than rows is allowed, more is not)."""
    _patients(api, 3)
    writer = api.app.state.db.audit_writer
    before_rows, before_batches = writer.rows, writer.batches
    n = 40
    with ThreadPoolExecutor(8) as pool:
        codes = list(pool.map(lambda _: api.get(f"{V1}/patients", "ther2").status_code, range(n)))
    assert codes == [200] * n
    assert _list_audit_count(api, "ther2") == n
    assert writer.rows - before_rows == n and writer.batches - before_batches <= n
    row = api.audit_rows(username="ther2", action="list")[-1]
    assert row["resource_type"] == "patient" and row["outcome"] == "success"
    assert row["detail"] == {"count": 0}  # ther2 is on no care team


def test_a_failed_audit_write_is_a_503_not_an_unaudited_read(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    _patients(api, 1)
    import backend.db.audit_writer as aw

    def broken(*_a: Any, **_k: Any) -> Any:
        raise OperationalError("INSERT", {}, Exception("disk full"))

    monkeypatch.setattr(aw, "insert", broken)  # the threads' commit (SQLite, sync callers)
    monkeypatch.setattr(aw, "pg_insert_sql", broken)  # PostgreSQL, rows from the event loop
    r = api.get(f"{V1}/patients", "ther1")
    assert r.status_code == 503 and r.headers.get("Retry-After") == "1"
    assert "MRN-H000" not in r.text
    monkeypatch.undo()
    assert api.get(f"{V1}/patients", "ther1").status_code == 200


def test_group_commit_puts_waiting_rows_in_one_transaction(api: Api) -> None:
    """While a commit is under way, rows that arrive wait for the leader's next batch."""
    database: Database = api.app.state.db
    writer = AuditWriter(database)
    release = threading.Event()
    entered = threading.Event()
    first = [True]

    def hold(_conn: Any) -> None:
        if first[0]:
            first[0] = False
            entered.set()
            release.wait(10)

    event.listen(database.engine, "commit", hold)
    try:
        row = audit_values(action="list", user_id=None, username="gc", role="admin")
        leader = threading.Thread(target=writer.write, args=(dict(row),))
        leader.start()
        assert entered.wait(10)
        followers = [threading.Thread(target=writer.write, args=(dict(row),)) for _ in range(6)]
        for t in followers:
            t.start()
        deadline = time.monotonic() + 10
        while len(writer._queue) < 6 and time.monotonic() < deadline:
            time.sleep(0.01)
        release.set()
        for t in [leader, *followers]:
            t.join(10)
    finally:
        event.remove(database.engine, "commit", hold)
    assert writer.rows == 7 and writer.batches == 2
    with database.session() as db:
        n = db.scalar(select(func.count()).select_from(AuditLog).where(AuditLog.username == "gc"))
    assert n == 7


def test_read_sessions_cannot_write(api: Api) -> None:
    database: Database = api.app.state.db
    if database.is_postgresql:
        with database.read_session() as db:  # rolled back: never committed
            db.execute(text("UPDATE users SET full_name = 'x' WHERE username = 'ther1'"))
        with database.session() as db:
            name = db.scalar(select(User.full_name).where(User.username == "ther1"))
        assert name == "ther1"
    else:
        with pytest.raises(OperationalError), database.read_session() as db:
            db.execute(text("UPDATE users SET full_name = 'x' WHERE username = 'ther1'"))


def test_a_write_is_acknowledged_only_after_its_commit(api: Api) -> None:
    """The request's transaction commits before the response is sent: a commit that fails is
    an error to the client, never a 201 for a record that does not exist."""
    database: Database = api.app.state.db
    fail = [True]

    def refuse(_conn: Any) -> None:
        if fail[0]:
            fail[0] = False
            raise OperationalError("COMMIT", {}, Exception("disk I/O error"))

    event.listen(database.engine, "commit", refuse)
    try:
        r = api.post(f"{V1}/patients", "ther1", json=patient_body("MRN-LOST"))
    finally:
        event.remove(database.engine, "commit", refuse)
    assert r.status_code >= 500, f"acknowledged ({r.status_code}) though the commit failed"
    page = api.get(f"{V1}/patients?q=MRN-LOST", "ther1").json()
    assert page["total"] == 0
