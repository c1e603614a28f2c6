"""kill -9 of a real server process (uvicorn on loopback) during a running session, then a
restart on the same database and data directory: committed records intact, telemetry up to
≤ 1 s before the kill readable, the session ``interrupted`` with what was recovered."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pyarrow.parquet as pq

from backend.services import telemetry_store as store
from tests.backend.conftest import TEST_PASSWORD, TEST_SECRET, _truncate, patient_body
from tests.backend.live_server import free_port
from tests.backend.test_exports import parse_opensim_storage

ROOT = Path(__file__).resolve().parents[2]
V1 = "/api/v1"
TEST_LOOP = "tests.backend.test_runner_support:make_loop"


def _server_command(port: int) -> list[str]:
    exo = Path(sys.executable).with_name("exo")
    serve = (ROOT / "backend" / "cli" / "serve.py").exists()
    if serve and exo.exists():
        return [str(exo), "serve", "--host", "127.0.0.1", "--port", str(port)]
    # `exo serve` not built yet: the same app through uvicorn's own command line
    return [sys.executable, "-m", "uvicorn", "--factory", "backend.main:create_app",
            "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"]  # fmt: skip


@contextmanager
def server(env: dict[str, str], port: int, log: Path) -> Iterator[subprocess.Popen[bytes]]:
    with (
        open(log, "ab") as out,
        subprocess.Popen(
            _server_command(port), cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT
        ) as proc,
    ):
        try:
            deadline = time.monotonic() + 60
            while True:
                if proc.poll() is not None:
                    raise AssertionError(f"server exited: {log.read_text()[-2000:]}")
                try:
                    if (
                        httpx.get(f"http://127.0.0.1:{port}{V1}/health", timeout=1).status_code
                        == 200
                    ):
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    raise AssertionError("server did not start")
                time.sleep(0.1)
            yield proc
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()


def test_kill_9_mid_session_then_restart(db_url: str, tmp_path: Path) -> None:
    _truncate(db_url)
    data_dir = tmp_path / "data"
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "EXO_DATABASE_URL": db_url,
        "EXO_SECRET_KEY": TEST_SECRET,
        "EXO_DATA_DIR": str(data_dir),
        "EXO_RUNNER_LOOP": TEST_LOOP,
    }
    log = tmp_path / "server.log"
    with server(env, port, log) as proc:
        token = httpx.post(
            f"{base}{V1}/auth/token", data={"username": "ther1", "password": TEST_PASSWORD}
        ).json()["access_token"]
        h = {"Authorization": f"Bearer {token}"}
        patient = httpx.post(
            f"{base}{V1}/patients", json=patient_body(mrn="MRN-CRASH"), headers=h
        ).json()
        from backend.api.devices import device_names

        session = httpx.post(
            f"{base}{V1}/sessions",
            headers=h,
            # the plan check synthesises the treadmill pattern (~1 s idle, more on a busy host)
            timeout=60,
            json={
                "patient_id": patient["id"],
                "device": device_names()[0],
                "mode": "passive",
                "trajectory": "gait",
                "duration_s": 120,
            },
        ).json()
        sid = session["id"]
        assert httpx.post(f"{base}{V1}/sessions/{sid}/start", headers=h).status_code == 200
        deadline = time.monotonic() + 30
        while True:
            live = httpx.get(f"{base}{V1}/sessions/{sid}", headers=h).json().get("live")
            if live and live["t_s"] >= 1.0:
                break
            assert time.monotonic() < deadline, "the session did not run"
            time.sleep(0.1)
        before = httpx.get(f"{base}{V1}/sessions/{sid}", headers=h).json()
        killed_at = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)

    directory = data_dir / "sessions" / str(sid)
    # Before any recovery: every telemetry file under its final name is readable.
    for path in store.list_files(directory).readable:
        pq.read_metadata(path)

    with server(env, port, log):
        token = httpx.post(
            f"{base}{V1}/auth/token", data={"username": "ther1", "password": TEST_PASSWORD}
        ).json()["access_token"]
        h = {"Authorization": f"Bearer {token}"}
        after = httpx.get(f"{base}{V1}/sessions/{sid}", headers=h).json()
        assert after["status"] == "interrupted"
        summary: dict[str, Any] = after["summary"]
        assert summary["recovered"] is True and summary["telemetry_files"] == [store.FINAL_NAME]
        # committed records intact
        again = httpx.get(f"{base}{V1}/patients/{patient['id']}", headers=h).json()
        for key in ("mrn", "first_name", "last_name", "birth_date", "mass_kg"):
            assert again[key] == patient[key]
        kinds = [e["kind"] for e in after["events"]]
        assert kinds[: len(before["events"])] == [e["kind"] for e in before["events"]]
        assert "interrupted" in kinds
        assert any(e["kind"] == "parent_lost" for e in summary.get("events", []))
        mot = httpx.get(f"{base}{V1}/sessions/{sid}/export", params={"format": "mot"}, headers=h)
        assert mot.status_code == 200
        _, _, data = parse_opensim_storage(mot.text)

    cols = store.read_columns(directory)
    meta = store.read_meta(directory)
    starts = meta["t0_monotonic_s"] + cols["tick"] * meta["dt_s"] + cols["lateness_s"]
    assert starts[-1] >= killed_at - 1.0, f"lost {killed_at - starts[-1]:.3f} s"
    np.testing.assert_array_equal(cols["tick"], np.arange(cols["tick"].size))
    assert summary["ticks"] == cols["t_s"].size == data.shape[0]
    # the worker made the device safe when its server died: the session ends in e-stop
    assert cols["mode"][-1] == "estop"
    shutil.rmtree(data_dir, ignore_errors=True)
