"""The server's services are built in the lifespan and reached by the routes only through the
dependencies of ``backend.api.deps``: a test swaps one with ``app.dependency_overrides``; no
module under ``backend.api`` imports the runner or the CLI."""

from __future__ import annotations

import ast
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from backend.api.deps import get_optional_runner
from backend.services import SessionRecord, SessionSink
from backend.services.simulations import JobManager
from backend.services.streaming import StreamHub
from backend.services.viewer import ViewerManager
from tests.backend.conftest import Api, ApiFactory, patient_body, token_for, user_ids

V1 = "/api/v1"
API_DIR = Path(__file__).resolve().parents[2] / "backend" / "api"
SUSPENDED = {"device": "treadmill-3dof", "mode": "passive", "trajectory": "gait",
             "duration_s": 30, "parameters": {"scenario": "suspended"}}  # fmt: skip


class RecordingRunner:
    """A runner that records the commands it gets and reports its sessions live."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, int]] = []
        self.live: set[int] = set()

    def start(self, spec: SessionRecord, sink: SessionSink) -> None:
        self.calls.append(("start", spec["session_id"]))
        self.live.add(spec["session_id"])

    def pause(self, session_id: int) -> None:
        self.calls.append(("pause", session_id))

    def resume(self, session_id: int) -> None:
        self.calls.append(("resume", session_id))

    def stop(self, session_id: int) -> None:
        self.calls.append(("stop", session_id))

    def estop(self, session_id: int) -> None:
        self.calls.append(("estop", session_id))

    def set_parameters(self, session_id: int, parameters: Mapping[str, Any]) -> None:
        self.calls.append(("set_parameters", session_id))

    def live_status(self, session_id: int) -> dict[str, Any] | None:
        return {"t_s": 1.0, "mode": "passive"} if session_id in self.live else None

    def recover(self, session_id: int, telemetry_dir: str) -> dict[str, Any]:
        return {}

    def shutdown(self) -> None:
        pass


def _session(api: Api) -> int:
    pid = api.post(f"{V1}/patients", "ther1", json=patient_body()).json()["id"]
    r = api.post(f"{V1}/sessions", "ther1", json={**SUSPENDED, "patient_id": pid})
    assert r.status_code == 201, r.text
    sid: int = r.json()["id"]
    return sid


def test_the_lifespan_builds_the_services(api: Api) -> None:
    state = api.app.state
    assert isinstance(state.stream_hub, StreamHub)
    assert isinstance(state.viewer_manager, ViewerManager)
    assert isinstance(state.simulations, JobManager)
    assert state.simulations.execute is False  # a server without a runner runs no simulations
    assert state.runner is None
    assert api.get(f"{V1}/health", "ther1").json()["runner"] is False


def test_a_runner_swapped_through_dependency_overrides(api: Api) -> None:
    runner = RecordingRunner()
    sid = _session(api)
    # without a runner: a clear 409, and the row stays scheduled
    r = api.post(f"{V1}/sessions/{sid}/start", "ther1")
    assert r.status_code == 409 and "no session runner" in r.json()["detail"]
    assert api.get(f"{V1}/sessions/{sid}", "ther1").json()["status"] == "scheduled"
    api.app.dependency_overrides[get_optional_runner] = lambda: runner
    try:
        r = api.post(f"{V1}/sessions/{sid}/start", "ther1")
        assert r.status_code == 200, r.text
        assert r.json()["status"] == "running" and r.json()["live"]["t_s"] == 1.0
        assert api.post(f"{V1}/sessions/{sid}/pause", "ther1").json()["status"] == "paused"
        r = api.patch(
            f"{V1}/sessions/{sid}/parameters", "ther1", json={"parameters": {"guidance_pct": 80}}
        )
        assert r.status_code == 200 and r.headers["ETag"] == r.json()["parameters_etag"]
        assert api.post(f"{V1}/sessions/{sid}/estop", "ther1").json()["status"] == "estopped"
        assert api.get(f"{V1}/health", "ther1").json()["runner"] is True
    finally:
        api.app.dependency_overrides.clear()
    assert runner.calls == [("start", sid), ("pause", sid), ("set_parameters", sid), ("estop", sid)]
    kinds = [e["kind"] for e in api.get(f"{V1}/sessions/{sid}/events", "ther1").json()]
    # the refused start left nothing behind (rolled back with its transition)
    assert kinds == ["scheduled", "start", "pause", "parameter_change", "estop"]


def test_illegal_commands_are_4xx_not_500(api: Api) -> None:
    sid = _session(api)
    assert api.post(f"{V1}/sessions/{sid}/pause", "ther1").status_code == 409
    assert api.post(f"{V1}/sessions/{sid}/resume", "ther1").status_code == 409
    assert api.post(f"{V1}/sessions/999999/stop", "ther1").status_code == 404
    assert api.post(f"{V1}/sessions/{sid}/stop", "res").status_code == 403
    r = api.patch(f"{V1}/sessions/{sid}/parameters", "ther1", json={"parameters": {"warp": 1}})
    assert r.status_code == 422 and "warp" in r.text
    r = api.patch(
        f"{V1}/sessions/{sid}/parameters",
        "ther1",
        json={"parameters": {"guidance_pct": 50}},
        headers={"If-Match": '"p-stale"'},
    )
    assert r.status_code == 412


def test_a_stream_without_a_runner_is_not_live(api: Api) -> None:
    sid = _session(api)
    token = api.tokens["ther1"]
    url = f"{V1}/sessions/{sid}/stream?token={token}"
    with pytest.raises(WebSocketDisconnect) as info, api.client.websocket_connect(url) as ws:
        ws.receive_text()
    assert info.value.code == 4410


def test_the_factories_build_the_services(make_api: ApiFactory) -> None:
    runner = RecordingRunner()
    built: list[JobManager] = []

    def jobs(settings: Any) -> JobManager:
        built.append(JobManager(settings.data_dir / "jobs", execute=False))
        return built[-1]

    api = make_api(start_runner=True, runner_factory=lambda _: runner, jobs_factory=jobs)
    assert api.app.state.runner is runner and api.app.state.simulations is built[0]
    assert api.get(f"{V1}/simulations", "res").json() == []


def test_the_services_stop_with_the_server(make_settings: Any) -> None:
    from backend.main import create_app

    app = create_app(make_settings())
    with TestClient(app) as client:
        hub = app.state.stream_hub
        token = token_for(user_ids(app)["ther1"])
        r = client.get(f"{V1}/health", headers={"Authorization": f"Bearer {token}"})
        assert r.status_code == 200
    assert not hub.threads_alive() and not app.state.viewer_manager.threads_alive()


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_the_api_imports_neither_the_runner_nor_the_cli() -> None:
    modules = sorted(API_DIR.rglob("*.py"))
    assert modules
    for path in modules:
        bad = {
            n for n in _imports(path) if n.startswith(("backend.services.runner", "backend.cli"))
        }
        assert not bad, (path.relative_to(API_DIR), sorted(bad))


def test_routes_reach_the_services_only_through_dependencies() -> None:
    for path in sorted((API_DIR / "routes").glob("*.py")):
        assert "app.state" not in path.read_text(), path.name
