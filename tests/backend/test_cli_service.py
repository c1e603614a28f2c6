"""exo serve / exo db upgrade / exo users create: real processes, one-line errors, exit 2."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
from typer.testing import CliRunner

from backend.cli import app as cli
from backend.db.engine import Database
from tests.backend.live_server import free_port

EXO = [sys.executable, "-c", "from backend.cli import app; app()"]
ROOT = Path(__file__).resolve().parents[2]


def _env(tmp_path: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("EXO_")}
    env.update({"EXO_DATA_DIR": str(tmp_path / "data"), "PYTHONPATH": str(ROOT)})
    env.update(extra)
    return env


def _run(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*EXO, *args], env=env, cwd=ROOT, capture_output=True, text=True, timeout=120
    )


def test_serve_refuses_a_missing_or_default_secret(tmp_path: Path) -> None:
    # A real process once (exit code and stderr as a user sees them) ...
    r = _run(["serve", "--port", str(free_port())], _env(tmp_path))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "EXO_SECRET_KEY" in lines[0] and "Traceback" not in r.stderr
    # ... and in process for the other unsafe secrets.
    for secret in ("changethis", "short", "secret"):
        res = CliRunner().invoke(cli, ["serve"], env=_env(tmp_path, EXO_SECRET_KEY=secret))
        assert res.exit_code == 2 and "EXO_SECRET_KEY" in res.output, res.output


def test_users_create_and_db_upgrade(tmp_path: Path) -> None:
    env = _env(tmp_path)
    r = CliRunner().invoke(cli, ["db", "upgrade"], env=env)
    assert r.exit_code == 0 and "0003" in r.output, r.output
    args = ["users", "create", "--username", "kim", "--role", "researcher"]
    ok = CliRunner().invoke(cli, [*args, "--password", "long-enough-1"], env=env)
    assert ok.exit_code == 0, ok.output
    again = CliRunner().invoke(cli, [*args, "--password", "long-enough-1"], env=env)
    assert again.exit_code == 2 and "taken" in again.output
    bad = CliRunner().invoke(
        cli, ["users", "create", "--username", "x\x01y", "--role", "nurse", "--password", "p"],
        env=env,
    )  # fmt: skip
    assert bad.exit_code == 2 and len(bad.output.strip().splitlines()) == 1, bad.output
    with Database(f"sqlite:///{tmp_path / 'data' / 'exoclinic.db'}").session() as db:
        from sqlalchemy import select

        from backend.db.models import User
        from backend.security import verify_password

        kim = db.scalar(select(User).where(User.username == "kim"))
        assert kim is not None and kim.role == "researcher"
        assert verify_password("long-enough-1", kim.password_hash)


def test_serve_demo_prints_credentials_that_log_in(tmp_path: Path) -> None:
    port = free_port()
    proc = subprocess.Popen(
        [*EXO, "serve", "--demo", "--port", str(port)],
        env=_env(tmp_path, EXO_START_RUNNER="false"),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert proc.stdout is not None
        lines: list[str] = []
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not any("admin " in ln for ln in lines):
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
        text = "".join(lines)
        m = re.search(r"therapist\s+(\S+)\s+/\s+(\S+)", text)
        assert m, text
        base = f"http://127.0.0.1:{port}/api/v1"
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{base}/health", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.2)
        r = httpx.post(f"{base}/auth/token", data={"username": m[1], "password": m[2]}, timeout=10)
        assert r.status_code == 200, r.text
        token = r.json()["access_token"]
        patients = httpx.get(
            f"{base}/patients", headers={"Authorization": f"Bearer {token}"}, timeout=10
        ).json()
        assert [p["mrn"] for p in patients["items"]] == ["DEMO-0001"]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        if proc.stdout is not None:
            proc.stdout.close()
