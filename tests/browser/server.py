"""Start the real ExoClinic server (uvicorn on a loopback port, temp SQLite, simulated device)
for the browser tests and the streaming benchmark, with one seeded therapist."""

from __future__ import annotations

import os
import secrets
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[2]
USERNAME = "therapist1"
PASSWORD = "browser-test-password"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def seed_user(database_url: str, username: str, password: str, role: str = "therapist") -> None:
    from sqlalchemy.orm import Session

    from backend.db.engine import make_engine
    from backend.db.migrate import upgrade
    from backend.db.models import User
    from backend.security import hash_password

    engine = make_engine(database_url)
    upgrade(engine)
    with Session(engine) as db, db.begin():
        db.add(
            User(
                username=username,
                role=role,
                password_hash=hash_password(password),
                full_name="Test Therapist",
            )
        )
    engine.dispose()


@dataclass
class LiveServer:
    """``with LiveServer(tmp) as srv:`` → ``srv.url``; the server process is ours alone."""

    data_dir: Path
    port: int = field(default_factory=free_port)
    env_extra: dict[str, str] = field(default_factory=dict)
    proc: subprocess.Popen[bytes] | None = None
    _log: Any = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> LiveServer:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        db_url = f"sqlite:///{self.data_dir / 'exoclinic.db'}"
        seed_user(db_url, USERNAME, PASSWORD)
        env = {
            **os.environ,
            "EXO_DATABASE_URL": db_url,
            "EXO_DATA_DIR": str(self.data_dir),
            "EXO_SECRET_KEY": secrets.token_urlsafe(48),
            "EXO_DEVICE": "sim",
            **self.env_extra,
        }
        self._log = open(self.data_dir / "server.log", "wb")  # noqa: SIM115 - closed in __exit__
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "uvicorn",
                "backend.main:create_app",
                "--factory",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--log-level",
                "warning",
            ],
            cwd=ROOT,
            env=env,
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited early: {self.log_tail()}")
            try:
                if httpx.get(f"{self.url}/api/v1/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.__exit__(None, None, None)
        raise RuntimeError(f"server did not answer within 60 s: {self.log_tail()}")

    def log_tail(self, n: int = 4000) -> str:
        path = self.data_dir / "server.log"
        return path.read_text(errors="replace")[-n:] if path.exists() else ""

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        if self._log is not None:
            self._log.close()
            self._log = None

    def token(self, username: str = USERNAME, password: str = PASSWORD) -> str:
        r = httpx.post(
            f"{self.url}/api/v1/auth/token",
            data={"username": username, "password": password},
            timeout=10.0,
        )
        r.raise_for_status()
        return str(r.json()["access_token"])
