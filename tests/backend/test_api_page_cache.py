"""The cached ``GET /patients`` pages (``backend.api.page_cache``): served only while the
database's patients data version is the one they were built from, on SQLite and PostgreSQL.

Every kind of write is seen by the very next read: create, update, delete, care-team changes
through the API, raw SQL from another connection (as another process or ``exo`` would), a
cascade from deleting a user, and a write through a second app instance on the same
database. The fast path answers exactly what the full FastAPI route answers, and every read,
hit or miss, has its committed audit row."""

from __future__ import annotations

import asyncio
import threading
from datetime import date
from typing import Any

import pytest
from sqlalchemy import delete, func, insert, select, text, update

import backend.api.routes.patients as patients_routes
from backend.api.page_cache import (
    PageCache,
    PostgresVersion,
    page_and_version,
    version_source,
    view_scope,
)
from backend.db.data_version import read_version
from backend.db.engine import Database
from backend.db.models import AuditLog, Patient, User, care_team
from backend.security import create_access_token, hash_password
from tests.backend.conftest import TEST_SECRET, Api, ApiFactory, patient_body

V1 = "/api/v1"


def _create(api: Api, mrn: str, as_: str = "ther1", **kw: Any) -> dict[str, Any]:
    r = api.post(f"{V1}/patients", as_, json=patient_body(mrn, **kw))
    assert r.status_code == 201, r.text
    body: dict[str, Any] = r.json()
    return body


def _list(api: Api, as_: str, query: str = "") -> dict[str, Any]:
    r = api.get(f"{V1}/patients{query}", as_)
    assert r.status_code == 200, r.text
    page: dict[str, Any] = r.json()
    return page


def _hits(api: Api) -> int:
    return patients_routes.patient_pages(api.app.state).hits


def _version(api: Api) -> int:
    with api.app.state.db.read_session() as db:
        value = read_version(db)
    assert value is not None
    return value


def test_a_repeated_read_is_a_cache_hit_with_its_own_audit_row(api: Api) -> None:
    _create(api, "PC-1")
    first = _list(api, "ther1")  # the principal is cached by the full route's first answer
    before = _hits(api)
    again = [_list(api, "ther1") for _ in range(3)]
    assert _hits(api) >= before + 2, "the fast path never hit the cache"
    assert all(page == first for page in again)
    with api.app.state.db.session() as db:
        rows = db.scalars(
            select(AuditLog).where(AuditLog.username == "ther1", AuditLog.action == "list")
        ).all()
    assert len(rows) == 4 and all(r.detail == {"count": 1} for r in rows)


def test_every_kind_of_api_write_is_seen_by_the_next_read(api: Api) -> None:
    a = _create(api, "PC-A", last_name="Alpha")
    _list(api, "ther1")
    warm = _list(api, "ther1")  # cached now
    assert [p["mrn"] for p in warm["items"]] == ["PC-A"]

    b = _create(api, "PC-B", last_name="Beta")  # create
    assert [p["mrn"] for p in _list(api, "ther1")["items"]] == ["PC-A", "PC-B"]

    r = api.patch(f"{V1}/patients/{a['id']}", "ther1", json={"last_name": "Zulu"})  # update
    assert r.status_code == 200, r.text
    page = _list(api, "ther1")
    assert [p["last_name"] for p in page["items"]] == ["Beta", "Zulu"]
    assert page["items"][1]["version"] == r.json()["version"]

    _list(api, "ther2")
    assert _list(api, "ther2")["total"] == 0  # cached empty page for ther2
    team = [api.users["ther1"], api.users["ther2"]]
    r = api.patch(f"{V1}/patients/{b['id']}", "ther1", json={"care_team_ids": team})
    assert r.status_code == 200, r.text  # care-team change
    other = _list(api, "ther2")
    assert [p["id"] for p in other["items"]] == [b["id"]]
    assert other["items"][0]["care_team_ids"] == sorted(team)
    assert _list(api, "ther1")["items"][0]["care_team_ids"] == sorted(team)

    r = api.patch(  # ther1 leaves b's care team: b leaves ther1's list
        f"{V1}/patients/{b['id']}", "ther2", json={"care_team_ids": [api.users["ther2"]]}
    )
    assert r.status_code == 200, r.text
    assert [p["id"] for p in _list(api, "ther1")["items"]] == [a["id"]]

    assert api.delete(f"{V1}/patients/{b['id']}", "ther2").status_code == 204  # delete
    assert _list(api, "ther2")["total"] == 0
    admin = _list(api, "admin")
    assert [p["id"] for p in admin["items"]] == [a["id"]]
    research = _list(api, "res")
    assert [p["id"] for p in research["items"]] == [a["id"]] and "mrn" not in research["items"][0]


def test_writes_from_another_connection_and_cascades_are_seen_at_once(api: Api) -> None:
    """As another process (``exo`` CLI, a second server) would write: raw SQL on another
    engine, no ORM event in this process; and a user deletion that cascades to care_team."""
    p = _create(api, "PC-RAW", last_name="Raw")
    _list(api, "ther1")
    _list(api, "ther1")
    other = Database(api.db_url)
    try:
        with other.engine.begin() as conn:
            conn.execute(update(Patient).where(Patient.id == p["id"]).values(notes="from outside"))
        assert _list(api, "ther1")["items"][0]["notes"] == "from outside"

        with other.engine.begin() as conn:  # a therapist added to the team, then deleted
            uid = conn.execute(
                insert(User)
                .values(username="pc-temp", password_hash=hash_password("x" * 12),
                        role="therapist", full_name="", is_active=True, version=1)
                .returning(User.id)
            ).scalar_one()  # fmt: skip
            conn.execute(insert(care_team).values(patient_id=p["id"], user_id=uid))
        assert uid in _list(api, "ther1")["items"][0]["care_team_ids"]
        with other.engine.begin() as conn:
            conn.execute(delete(User).where(User.id == uid))  # ON DELETE CASCADE on care_team
        assert _list(api, "ther1")["items"][0]["care_team_ids"] == [api.users["ther1"]]

        with other.engine.begin() as conn:
            conn.execute(delete(care_team).where(care_team.c.patient_id == p["id"]))
            conn.execute(delete(Patient).where(Patient.id == p["id"]))
        assert _list(api, "ther1")["total"] == 0
    finally:
        with other.engine.begin() as conn:
            conn.execute(delete(User).where(User.username == "pc-temp"))
        other.dispose()


def test_two_app_instances_on_one_database_see_each_others_writes(
    make_api: ApiFactory,
) -> None:
    one, two = make_api(), make_api()
    p = _create(one, "PC-TWO", last_name="Two")
    for api in (one, two):  # both have the page cached
        _list(api, "ther1")
        assert _list(api, "ther1")["total"] == 1
    r = two.patch(f"{V1}/patients/{p['id']}", "ther1", json={"diagnosis": "edited on two"})
    assert r.status_code == 200, r.text
    assert _list(one, "ther1")["items"][0]["diagnosis"] == "edited on two"
    _create(one, "PC-TWO-B", last_name="Zed")
    assert [x["mrn"] for x in _list(two, "ther1")["items"]] == ["PC-TWO", "PC-TWO-B"]
    assert two.delete(f"{V1}/patients/{p['id']}", "ther1").status_code == 204
    assert [x["mrn"] for x in _list(one, "ther1")["items"]] == ["PC-TWO-B"]


def test_the_version_moves_with_patient_and_care_team_writes_only(api: Api) -> None:
    v0 = _version(api)
    p = _create(api, "PC-V")
    v1 = _version(api)
    assert v1 > v0
    for _ in range(3):  # reads write audit rows: not a patients change
        _list(api, "ther1")
    assert _version(api) == v1
    with api.app.state.db.session() as db:
        db.execute(insert(care_team).values(patient_id=p["id"], user_id=api.users["ther2"]))
    v2 = _version(api)
    assert v2 > v1
    with api.app.state.db.session() as db:
        db.execute(update(Patient).where(Patient.id == -1).values(notes="none"))  # 0 rows
    assert _version(api) == v2
    if api.app.state.db.is_postgresql:  # TRUNCATE fires no row trigger: a statement one
        with api.app.state.db.session() as db:
            db.execute(text("TRUNCATE care_team"))
        assert _version(api) > v2


def test_a_page_built_across_a_write_is_not_cached(api: Api) -> None:
    """The seqlock: a write that commits while a page is being built makes the version read
    after the build differ, so that page (maybe of the old data) is not stored."""
    database: Database = api.app.state.db
    p = _create(api, "PC-RACE")
    source = version_source(database)
    assert source is not None

    def build_then_write() -> tuple[bytes, int]:
        out = (b"old page", 1)
        with database.session() as db:
            db.execute(update(Patient).where(Patient.id == p["id"]).values(notes="raced"))
        return out

    body, count, version = page_and_version(build_then_write, source)
    assert (body, count, version) == (b"old page", 1, None)
    body, count, version = page_and_version(lambda: (b"page", 1), source)
    assert version == _version(api)


def test_the_fast_path_answers_exactly_as_the_full_route(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    for i in range(5):
        _create(api, f"PC-EQ{i}", last_name=f"Eq{4 - i}", sex=("female", "male")[i % 2])
    queries = [
        "", "?limit=2", "?limit=2&offset=2", "?q=eq", "?q=", "?sex=male", "?sort=-mrn",
        "?affected_side=left", "?limit=200&offset=0", "?other=1&limit=3",
        # not plain: the full route validates them (422s, or lax parsing)
        "?limit=0", "?limit=201", "?limit=05", "?limit=+5", "?limit=x", "?offset=-1",
        "?sex=", "?sort=bad", "?limit=2&limit=3", "?q=" + "x" * 101, "?q=%00",
    ]  # fmt: skip
    users = ("ther1", "admin", "res")
    for as_ in users:
        _list(api, as_)  # principals cached: the fast path can answer from here on
    fast = {(u, q): api.get(f"{V1}/patients{q}", u) for u in users for q in queries}
    fast["res", "?sort=mrn"] = api.get(f"{V1}/patients?sort=mrn", "res")  # researchers: 422
    expired = create_access_token(
        user_id=api.users["ther1"], role="", secret=TEST_SECRET, expire_minutes=-1
    )[0]
    refused = {
        name: api.client.get(f"{V1}/patients", headers={"Authorization": value})
        for name, value in {
            "garbage": "Bearer not-a-token", "expired": f"Bearer {expired}",
            "basic": "Basic " + api.tokens["ther1"], "empty": "Bearer ",
        }.items()
    }  # fmt: skip
    hits = _hits(api)

    async def never(_scope: Any, _send: Any) -> bool:
        return False

    monkeypatch.setattr(patients_routes, "serve_list_fast", never)
    for (u, q), r in fast.items():
        full = api.get(f"{V1}/patients{q}", u)
        assert (r.status_code, r.content) == (full.status_code, full.content), (u, q)
        assert r.headers["content-type"] == full.headers["content-type"]
    for name, r in refused.items():
        full = api.client.get(f"{V1}/patients", headers=r.request.headers)
        assert r.status_code == 401, name
        assert (r.content, r.headers.get("www-authenticate")) == (
            full.content,
            full.headers.get("www-authenticate"),
        ), name
    assert fast["ther1", "?limit=0"].status_code == 422
    assert fast["res", "?sort=mrn"].status_code == 422
    assert _hits(api) == hits
    assert hits > 0


def test_missing_or_bad_tokens_are_refused_as_before(api: Api) -> None:
    _create(api, "PC-AUTH")
    _list(api, "ther1")
    assert api.client.get(f"{V1}/patients").status_code == 401
    bad = {"Authorization": "Bearer not-a-token"}
    assert api.client.get(f"{V1}/patients", headers=bad).status_code == 401
    basic = {"Authorization": "Basic " + api.tokens["ther1"]}
    assert api.client.get(f"{V1}/patients", headers=basic).status_code == 401


def test_a_failed_audit_write_on_a_cache_hit_is_a_503(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sqlalchemy.exc import OperationalError

    import backend.db.audit_writer as aw

    _create(api, "PC-503")
    _list(api, "ther1")
    _list(api, "ther1")  # cached
    hits = _hits(api)

    def broken(*_a: Any, **_k: Any) -> Any:
        raise OperationalError("INSERT", {}, Exception("disk full"))

    monkeypatch.setattr(aw, "insert", broken)  # the threads' commit (SQLite, sync callers)
    monkeypatch.setattr(aw, "pg_insert_sql", broken)  # PostgreSQL, rows from the event loop
    r = api.get(f"{V1}/patients", "ther1")
    assert r.status_code == 503 and r.headers.get("Retry-After") == "1"
    assert "PC-503" not in r.text and _hits(api) == hits + 1
    monkeypatch.undo()
    assert api.get(f"{V1}/patients", "ther1").status_code == 200


def test_concurrent_hits_each_have_their_audit_row(api: Api) -> None:
    from concurrent.futures import ThreadPoolExecutor

    _create(api, "PC-CC")
    _list(api, "ther1")
    with ThreadPoolExecutor(8) as pool:
        codes = list(pool.map(lambda _: api.get(f"{V1}/patients", "ther1").status_code, range(40)))
    assert codes == [200] * 40
    with api.app.state.db.session() as db:
        n = db.scalar(
            select(func.count())
            .select_from(AuditLog)
            .where(AuditLog.username == "ther1", AuditLog.action == "list")
        )
    assert n == 41


def test_the_openapi_still_documents_the_list(api: Api) -> None:
    op = api.client.get("/openapi.json").json()["paths"][f"{V1}/patients"]["get"]
    names = {p["name"] for p in op["parameters"]}
    assert names == {"q", "sex", "affected_side", "sort", "limit", "offset"}
    assert {"200", "401", "422", "503"} <= set(op["responses"])


def test_cache_keys_views_and_versions() -> None:
    cache = PageCache(max_entries=2)
    cache.put("a", 5, b"A5", 1)
    assert cache.get("a", 5) == (b"A5", 1) and cache.get("a", 6) is None
    cache.put("a", 4, b"A4", 1)  # older data than cached: ignored
    assert cache.get("a", 5) == (b"A5", 1)
    cache.put("b", 6, b"B6", 2)  # newer: everything older goes
    assert cache.get("a", 5) is None and cache.get("b", 6) == (b"B6", 2)
    cache.put("c", 6, b"C6", 0)
    cache.put("d", 6, b"D6", 0)  # bounded: the oldest entry leaves
    assert cache.get("b", 6) is None and cache.get("d", 6) == (b"D6", 0)
    # a therapist's view is theirs alone; researchers' ages change with the day
    assert view_scope("therapist", 1) != view_scope("therapist", 2)
    assert view_scope("admin", 1) == view_scope("admin", 2)
    assert view_scope("researcher", 1, date(2026, 1, 1)) != view_scope(
        "researcher", 1, date(2026, 1, 2)
    )


def test_postgres_version_reads_never_reuse_one_sent_before_the_request() -> None:
    """Coalescing: requests arriving while a read is in flight wait for the next read."""

    class Fake(PostgresVersion):
        def __init__(self) -> None:
            self._state = None
            self._lock = threading.Lock()
            self.reads = 0
            self.value = 1
            self.gate: asyncio.Event | None = None

        async def _query(self, st: Any) -> int | None:
            seen = self.value  # the snapshot is taken when the read is sent
            self.reads += 1
            assert self.gate is not None
            await self.gate.wait()
            return seen

    async def scenario() -> None:
        fake = Fake()
        fake.gate = asyncio.Event()
        first = asyncio.ensure_future(fake.current())
        await asyncio.sleep(0)
        await asyncio.sleep(0)
        assert fake.reads == 1
        fake.value = 2  # a write commits while the first read is in flight
        late = [asyncio.ensure_future(fake.current()) for _ in range(5)]
        await asyncio.sleep(0)
        fake.gate.set()
        assert await first == 1
        assert [await f for f in late] == [2] * 5
        assert fake.reads == 2  # the five late requests shared one read

    asyncio.run(scenario())


def test_sqlite_version_reads_are_shared_within_a_loop_turn_only(tmp_path: Any) -> None:
    import sqlite3

    from backend.api.page_cache import SqliteVersion

    path = str(tmp_path / "v.db")
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("CREATE TABLE data_versions (name TEXT PRIMARY KEY, version INTEGER)")
    conn.execute("INSERT INTO data_versions VALUES ('patients', 7)")
    source = SqliteVersion(path)

    async def scenario() -> None:
        together = await asyncio.gather(*(source.current() for _ in range(5)))
        assert together == [7] * 5 and source.reads == 1  # one read for one turn
        conn.execute("UPDATE data_versions SET version = 8")  # committed (autocommit)
        assert await source.current() == 8 and source.reads == 2

    try:
        asyncio.run(scenario())
    finally:
        source.close()
        conn.close()


def test_single_flight_shares_one_build_per_page_and_version() -> None:
    from backend.api.page_cache import SingleFlight

    async def scenario() -> None:
        flights = SingleFlight()
        builds: list[str] = []
        gate = asyncio.Event()

        async def build(tag: str) -> str:
            builds.append(tag)
            await gate.wait()
            return f"page-{tag}"

        same = [asyncio.ensure_future(flights.run(("k", 1), lambda: build("a"))) for _ in range(5)]
        newer = asyncio.ensure_future(flights.run(("k", 2), lambda: build("b")))
        await asyncio.sleep(0)
        gate.set()
        assert [await f for f in same] == ["page-a"] * 5 and await newer == "page-b"
        assert builds == ["a", "b"] and flights.shared == 4

        async def broken() -> str:
            await asyncio.sleep(0)
            raise RuntimeError("db down")

        failing = [asyncio.ensure_future(flights.run(("k", 3), broken)) for _ in range(3)]
        results = await asyncio.gather(*failing, return_exceptions=True)
        assert all(isinstance(r, RuntimeError) for r in results)  # none hangs, none succeeds

        hold = asyncio.Event()

        async def slow() -> str:
            await hold.wait()
            return "never"

        leader = asyncio.ensure_future(flights.run(("k", 4), slow))
        await asyncio.sleep(0)
        follower = asyncio.ensure_future(flights.run(("k", 4), lambda: build("c")))
        await asyncio.sleep(0)
        leader.cancel()  # the leader's client went away: the follower builds for itself
        assert await follower == "page-c"

    asyncio.run(scenario())
