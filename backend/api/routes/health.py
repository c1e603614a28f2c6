"""GET /health: liveness, the database behind the service, the machine's own pauses."""

from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import text

from backend.api.deps import OptionalRunnerDep, SessionDep
from backend.schemas.common import HealthOut, HostHealthOut

router = APIRouter(tags=["health"])


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("exoclinic")
    except PackageNotFoundError:
        return "0+unknown"


_pkg_version = _version()


@router.get("/health", response_model=HealthOut)
def health(db: SessionDep, runner: OptionalRunnerDep) -> HealthOut:
    db.execute(text("SELECT 1"))
    host_status = getattr(runner, "host_status", None)
    return HealthOut(
        status="ok",
        version=_pkg_version,
        database=db.get_bind().dialect.name,
        runner=runner is not None,
        host=HostHealthOut(**host_status()) if host_status is not None else None,
    )
