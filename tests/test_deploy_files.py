"""The Docker files, read statically (no Docker engine on the CI machines): the image holds
every package the wheel ships and everything the service reads at run time, and the compose
file wires the service to its database the way backend/config.py reads it."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _copied() -> set[str]:
    text = (ROOT / "Dockerfile").read_text()
    out: set[str] = set()
    for line in text.splitlines():
        m = re.match(r"COPY\s+(?!--from)(.+)\s+\S+$", line.strip())
        if m:
            out.update(m.group(1).split())
    return out


def test_the_image_copies_every_package_and_run_time_file() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = project["tool"]["hatch"]["build"]["targets"]["wheel"]["packages"]
    copied = _copied()
    missing = [
        p for p in [*packages, "migrations", "alembic.ini", "frontend_static"] if p not in copied
    ]
    assert not missing, f"Dockerfile does not COPY {missing}"
    text = (ROOT / "Dockerfile").read_text()
    assert "python -m sim.compiled_tick" in text  # built in the image, not per container
    assert re.search(r'CMD \["exo", "serve"', text)


def test_compose_gives_the_service_its_database_secret_and_real_time_limits() -> None:
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    app = compose["services"]["app"]
    env = app["environment"]
    assert env["EXO_DATABASE_URL"].startswith("postgresql+psycopg://")
    assert "@db:5432/" in env["EXO_DATABASE_URL"] and "db" in compose["services"]
    assert "?" in env["EXO_SECRET_KEY"]  # compose refuses to start without a secret
    assert app["depends_on"]["db"]["condition"] == "service_healthy"
    assert app["ulimits"]["rtprio"] >= 41  # the host witness runs at FIFO 41
    assert app["ports"] == ["127.0.0.1:8000:8000"]  # loopback unless the clinic opens it
