"""schemathesis against /openapi.json (ASGI, in process), as an admin and as a therapist:
0 server errors, 0 response-schema violations. Bounded: a few examples per operation."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance
from sqlalchemy import select

from backend.db import crud
from backend.db.models import User
from backend.main import create_app
from backend.schemas.patients import PatientCreate
from tests.backend.conftest import SettingsFactory, patient_body, token_for, user_ids

MAX_EXAMPLES = 6
_STATE: dict[str, Any] = {}


def _build_app() -> Any:
    """The app, built at import (schemathesis' pytest integration needs the schema at
    collection); its database is attached by the ``_st_database`` fixture at run time."""
    from backend.config import Settings
    from tests.backend.conftest import TEST_SECRET

    return create_app(
        Settings(
            database_url="sqlite://",  # in memory; replaced before the tests run
            secret_key=TEST_SECRET,
            start_runner=False,
            login_rate_limit_per_minute=10_000,
        )
    )


ST_APP = _build_app()
schema = schemathesis.openapi.from_asgi("/openapi.json", ST_APP)
# Bounded for CI's budget: the explicit examples and a few generated cases per operation; the
# exhaustive "coverage" phase (hundreds of boundary cases per operation) is left to manual runs.
schema.config.phases.coverage.enabled = False


@pytest.fixture(scope="module", autouse=True)
def _st_database(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """A SQLite database with the test users, a patient, a plan and a session to hit."""
    from backend.db.engine import Database
    from tests.backend.conftest import _seeded

    tmp = tmp_path_factory.mktemp("st")
    url = f"sqlite:///{tmp / 'st.db'}"
    next(_seeded(url))
    placeholder = ST_APP.state.db
    database = Database(url)
    ST_APP.state.db = database
    ST_APP.state.settings.data_dir = tmp / "data"
    with database.session() as db:
        ther = db.scalar(select(User).where(User.username == "ther1"))
        assert ther is not None
        p = crud.create_patient(db, user=ther, data=PatientCreate(**patient_body()).model_dump())
        plan = crud.create_plan(
            db,
            user=ther,
            data={"patient_id": p.id, "name": "p", "device": "x", "mode": "passive",
                  "trajectory": "gait", "parameters": {"guidance_pct": 80.0},
                  "duration_s": 10.0, "progression": []},
        )  # fmt: skip
        crud.create_session(db, user=ther, data={"plan_id": plan.id})
    _STATE["users"] = user_ids(ST_APP)
    yield
    database.dispose()
    placeholder.dispose()
    ST_APP.state.db = placeholder


@pytest.fixture
def st_app() -> Any:
    return ST_APP


ST_SETTINGS = settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
    database=None,
)


def _call(case: Any, who: str) -> None:
    token = token_for(_STATE["users"][who])
    case.call_and_validate(
        headers={"Authorization": f"Bearer {token}"},
        checks=[not_a_server_error, response_schema_conformance],
    )


@schema.parametrize()
@ST_SETTINGS
def test_openapi_as_admin(case: Any) -> None:
    _call(case, "admin")


@schema.parametrize()
@ST_SETTINGS
def test_openapi_as_therapist(case: Any) -> None:
    _call(case, "ther1")


def test_openapi_documents_errors_and_examples(st_app: Any) -> None:
    doc = st_app.openapi()
    ops = [(p, m, op) for p, item in doc["paths"].items() for m, op in item.items()]
    assert len(ops) >= 25
    for path, method, op in ops:
        if path.startswith("/api/v1/") and path not in ("/api/v1/health", "/api/v1/auth/token"):
            assert "401" in op["responses"], (method, path)
    schemas = doc["components"]["schemas"]
    assert schemas["PatientCreate"].get("examples")
    assert schemas["SessionCreate"].get("examples")


def test_cors_is_closed_by_default_and_opens_for_configured_origins(
    make_settings: SettingsFactory,
) -> None:
    from fastapi.testclient import TestClient

    pre = {"Origin": "https://evil.example", "Access-Control-Request-Method": "GET"}
    with TestClient(create_app(make_settings())) as closed:
        _check_closed(closed, pre)
    with TestClient(create_app(make_settings(cors_origins=["https://clinic.example"]))) as opened:
        ok = opened.options(
            "/api/v1/patients",
            headers={"Origin": "https://clinic.example", "Access-Control-Request-Method": "GET"},
        )
        assert ok.headers["access-control-allow-origin"] == "https://clinic.example"
        bad = opened.options("/api/v1/patients", headers=pre)
        assert "access-control-allow-origin" not in bad.headers


def _check_closed(closed: Any, pre: dict[str, str]) -> None:
    r = closed.options("/api/v1/patients", headers=pre)
    assert "access-control-allow-origin" not in r.headers
    r = closed.get("/api/v1/health", headers={"Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in r.headers
