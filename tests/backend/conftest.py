"""API fixtures: every API test runs on SQLite (a temp file) and on PostgreSQL (a fresh
database ``exo_test_<random>`` on 127.0.0.1:5432, dropped at the end of the test session)."""

from __future__ import annotations

import secrets
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from backend.config import Settings
from backend.db.engine import make_engine
from backend.db.migrate import upgrade
from backend.db.models import User
from backend.main import create_app
from backend.security import create_access_token, hash_password

PG_ADMIN_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
TEST_SECRET = "test-secret-" + "x" * 40
TEST_PASSWORD = "correct-horse-battery"
#: The users every API test starts with: (username, role).
TEST_USERS: tuple[tuple[str, str], ...] = (
    ("admin", "admin"),
    ("ther1", "therapist"),
    ("ther2", "therapist"),
    ("res", "researcher"),
)
#: Tables emptied between tests (users are seeded once per database and kept).
DATA_TABLES = (
    "audit_log",
    "reports",
    "session_events",
    "therapy_sessions",
    "therapy_plans",
    "care_team",
    "patients",
)


def _pg_available() -> bool:
    try:
        eng = create_engine(PG_ADMIN_URL, connect_args={"connect_timeout": 2})
        with eng.connect():
            pass
        eng.dispose()
        return True
    except Exception:
        return False


@pytest.fixture(
    scope="session", params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)]
)
def db_url(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[str]:
    """A migrated, seeded database URL; the same one for the whole test session per backend."""
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path_factory.mktemp('db') / 'exo.db'}"
        yield from _seeded(url)
        return
    if not _pg_available():
        pytest.fail("PostgreSQL at 127.0.0.1:5432 is not answering (the API suite needs it)")
    name = f"exo_test_{secrets.token_hex(6)}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield from _seeded(f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}")
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def _seeded(url: str) -> Iterator[str]:
    engine = make_engine(url)
    upgrade(engine)
    pw_hash = hash_password(TEST_PASSWORD)  # argon2 is slow: hash once, share
    from sqlalchemy.orm import Session

    with Session(engine) as db, db.begin():
        for username, role in TEST_USERS:
            db.add(User(username=username, role=role, password_hash=pw_hash, full_name=username))
    engine.dispose()
    yield url


@dataclass
class Api:
    """A running app (lifespan entered) with a client and a bearer token per test user."""

    app: FastAPI
    client: TestClient
    users: dict[str, int]
    tokens: dict[str, str]
    db_url: str

    def h(self, username: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[username]}"}

    def get(self, path: str, as_: str, **kw: Any) -> Any:
        return self.client.get(path, headers={**self.h(as_), **kw.pop("headers", {})}, **kw)

    def post(self, path: str, as_: str, **kw: Any) -> Any:
        return self.client.post(path, headers={**self.h(as_), **kw.pop("headers", {})}, **kw)

    def patch(self, path: str, as_: str, **kw: Any) -> Any:
        return self.client.patch(path, headers={**self.h(as_), **kw.pop("headers", {})}, **kw)

    def delete(self, path: str, as_: str, **kw: Any) -> Any:
        return self.client.delete(path, headers={**self.h(as_), **kw.pop("headers", {})}, **kw)

    def audit_rows(self, **where: Any) -> list[dict[str, Any]]:
        from sqlalchemy import select

        from backend.db.models import AuditLog

        with self.app.state.db.session() as db:
            stmt = select(AuditLog).order_by(AuditLog.id)
            for key, value in where.items():
                stmt = stmt.where(getattr(AuditLog, key) == value)
            return [
                {c: getattr(r, c) for c in ("user_id", "username", "action", "resource_type",
                                            "resource_id", "outcome", "detail")}
                for r in db.scalars(stmt).all()
            ]  # fmt: skip


def _truncate(url: str) -> None:
    engine = make_engine(url)
    with engine.begin() as conn:
        if engine.dialect.name == "postgresql":
            conn.execute(text(f"TRUNCATE {', '.join(DATA_TABLES)} RESTART IDENTITY CASCADE"))
        else:
            for table in DATA_TABLES:
                conn.execute(text(f"DELETE FROM {table}"))
    engine.dispose()


ApiFactory = Callable[..., Api]


SettingsFactory = Callable[..., Settings]


@pytest.fixture
def make_settings(db_url: str, tmp_path: Path) -> SettingsFactory:
    """Settings on the (emptied) test database; keyword arguments override."""
    _truncate(db_url)

    def build(**overrides: Any) -> Settings:
        values: dict[str, Any] = {
            "database_url": db_url,
            "secret_key": TEST_SECRET,
            "data_dir": tmp_path / "data",
            "start_runner": False,
            "session_spare": False,  # (its own tests ask for it: a spare costs a core-second)
        }
        values.update(overrides)
        return Settings(**values)

    return build


def user_ids(app: FastAPI) -> dict[str, int]:
    from sqlalchemy import select

    with app.state.db.session() as db:
        return {u.username: u.id for u in db.scalars(select(User)).all()}


def token_for(user_id: int) -> str:
    return create_access_token(user_id=user_id, role="", secret=TEST_SECRET, expire_minutes=15)[0]


@pytest.fixture
def make_api(make_settings: SettingsFactory, db_url: str) -> Iterator[ApiFactory]:
    """Build an app on the test database: ``make_api(start_runner=False, **settings)``;
    ``runner_factory`` / ``jobs_factory`` build its services (``create_app``'s factories)."""
    opened: list[TestClient] = []

    def build(
        *,
        runner_factory: Callable[[Settings], Any] | None = None,
        jobs_factory: Callable[[Settings], Any] | None = None,
        **overrides: Any,
    ) -> Api:
        app = create_app(
            make_settings(**overrides), runner_factory=runner_factory, jobs_factory=jobs_factory
        )
        client = TestClient(app)
        client.__enter__()
        opened.append(client)
        users = user_ids(app)
        tokens = {name: token_for(uid) for name, uid in users.items()}
        return Api(app=app, client=client, users=users, tokens=tokens, db_url=db_url)

    yield build
    for client in reversed(opened):
        client.__exit__(None, None, None)


@pytest.fixture
def product_api(make_api: ApiFactory, monkeypatch: pytest.MonkeyPatch) -> Api:
    """An API whose runner runs the product loop (the real worker), not the test loop."""
    monkeypatch.delenv("EXO_RUNNER_LOOP", raising=False)
    return make_api(start_runner=True)


@pytest.fixture
def api(make_api: ApiFactory) -> Api:
    """An app without a session runner (records and authorization only)."""
    return make_api()


def patient_body(mrn: str = "MRN-1", **kw: Any) -> dict[str, Any]:
    body: dict[str, Any] = {
        "mrn": mrn,
        "first_name": "Ada",
        "last_name": "Lovelace",
        "birth_date": "1961-05-04",
        "sex": "female",
        "height_m": 1.68,
        "mass_kg": 61.5,
        "affected_side": "left",
        "diagnosis": "stroke, left hemiparesis",
    }
    body.update(kw)
    return body
