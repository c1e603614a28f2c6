"""Simulation jobs for researchers: a plan or a grid run headless on the server.

POST   /simulations                 a plan or a grid → 202 with the job (id, status, progress)
GET    /simulations                 the caller's jobs (an admin sees every job)
GET    /simulations/{id}            status and progress
GET    /simulations/{id}/results    summary rows (+ the report of a single-plan job); 409 until done
GET    /simulations/{id}/files/{name}   summary.csv | summary.parquet
DELETE /simulations/{id}            cancel (queued: at once; running: after the current case)

Researchers and admins only. Limits per job (cases, simulated seconds) give 413, limits per
user (jobs queued or running) 429. Another user's job is 404, never 403.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Path, Request, status
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field, model_validator

from backend.api.deps import JobsDep, SessionDep, audit, require_roles
from backend.api.errors import error_responses
from backend.db.models import User
from backend.services import simulations as sims

router = APIRouter(tags=["simulations"], responses=error_responses(401, 403, 404))

Researcher = Annotated[User, Depends(require_roles("researcher", "admin"))]
JobIdPath = Annotated[str, Path(pattern=r"^[0-9a-f]{32}$", description="simulation job id")]


class SimulationRequest(BaseModel):
    """Exactly one of ``plan`` (what ``exo simulate --plan`` takes) or ``grid`` (the JSON form
    of a GRID.toml: ``base``, ``grid``, ``patients``, ``study``)."""

    model_config = ConfigDict(extra="forbid")

    plan: dict[str, Any] | None = Field(default=None, examples=[{"device": "full-7dof"}])
    grid: dict[str, Any] | None = Field(
        default=None,
        examples=[
            {
                "base": {"device": "full-7dof", "mode": "active-assist", "duration_s": 10},
                "grid": {"strength_pct": [20, 60], "guidance_pct": [40, 70]},
            }
        ],
    )

    @model_validator(mode="after")
    def _one(self) -> SimulationRequest:
        if (self.plan is None) == (self.grid is None):
            raise ValueError("give exactly one of 'plan' or 'grid'")
        return self


class Progress(BaseModel):
    done: int
    total: int
    failed: int
    fraction: float


class SimulationJobOut(BaseModel):
    id: str
    kind: Literal["plan", "grid"]
    status: Literal["queued", "running", "completed", "failed", "cancelled", "interrupted"]
    progress: Progress
    created_at: float
    started_at: float | None
    finished_at: float | None
    error: str | None
    simulated_s: float
    results_url: str


class SimulationResultsOut(BaseModel):
    id: str
    rows: list[dict[str, Any]]
    reports: list[dict[str, Any] | None]


def _out(job: sims.Job) -> SimulationJobOut:
    d = job.as_dict()
    d.pop("owner_id")
    return SimulationJobOut(**d, results_url=f"/api/v1/simulations/{job.id}/results")


def _visible(jobs: sims.JobManager, user: User, job_id: str) -> sims.Job:
    job = jobs.get(job_id)
    if job is None or (job.owner_id != user.id and user.role != "admin"):
        raise HTTPException(status_code=404, detail=f"simulation {job_id} not found")
    return job


@router.post(
    "/simulations",
    response_model=SimulationJobOut,
    status_code=status.HTTP_202_ACCEPTED,
    responses=error_responses(413, 429),
)
def submit_simulation(
    body: SimulationRequest, request: Request, db: SessionDep, user: Researcher, jobs: JobsDep
) -> SimulationJobOut:
    kind: Literal["plan", "grid"] = "plan" if body.plan is not None else "grid"
    data = {"base": body.plan} if body.plan is not None else body.grid
    assert data is not None
    try:
        grid = sims.grid_from_mapping(
            data, max_cases=jobs.limits.max_cases_per_job, shorthand=kind == "grid"
        )
    except sims.GridError as exc:  # a ValueError: 422 in FastAPI's shape, unless too large
        if "exceed the limit" in str(exc):
            raise HTTPException(status_code=413, detail=f"job too large: {exc}") from exc
        raise
    try:
        job = jobs.submit(user.id, grid, kind=kind)
    except sims.JobLimitError as exc:
        raise HTTPException(status_code=exc.status_code, detail=str(exc)) from exc
    audit(
        db,
        request,
        user,
        "simulate",
        "simulation",
        job.id,
        detail={"kind": kind, "cases": job.total, "simulated_s": job.simulated_s},
    )
    return _out(job)


@router.get("/simulations", response_model=list[SimulationJobOut])
def list_simulations(user: Researcher, jobs: JobsDep) -> list[SimulationJobOut]:
    owner = None if user.role == "admin" else user.id
    return [_out(j) for j in jobs.list(owner)]


@router.get("/simulations/{job_id}", response_model=SimulationJobOut)
def get_simulation(job_id: JobIdPath, user: Researcher, jobs: JobsDep) -> SimulationJobOut:
    return _out(_visible(jobs, user, job_id))


@router.get(
    "/simulations/{job_id}/results",
    response_model=SimulationResultsOut,
    responses=error_responses(409),
)
def get_simulation_results(
    job_id: JobIdPath, user: Researcher, jobs: JobsDep
) -> SimulationResultsOut:
    job = _visible(jobs, user, job_id)
    if job.status in ("queued", "running"):
        raise HTTPException(
            status_code=409,
            detail=f"simulation {job_id} is {job.status}: {job.done}/{job.total} cases done",
        )
    try:
        data = jobs.results(job_id)
    except FileNotFoundError as exc:
        raise HTTPException(
            status_code=409, detail=f"simulation {job_id} has no results ({job.status})"
        ) from exc
    return SimulationResultsOut(id=job_id, rows=data["rows"], reports=data["reports"])


@router.get(
    "/simulations/{job_id}/files/{name}",
    response_class=FileResponse,
    responses=error_responses(409),
)
def get_simulation_file(
    job_id: JobIdPath,
    name: Literal["summary.csv", "summary.parquet"],
    user: Researcher,
    jobs: JobsDep,
) -> FileResponse:
    job = _visible(jobs, user, job_id)
    path = jobs.results_path(job_id, name)
    if path is None:
        raise HTTPException(status_code=409, detail=f"simulation {job_id} has no {name} yet")
    media = "text/csv" if name.endswith(".csv") else "application/vnd.apache.parquet"
    return FileResponse(path, media_type=media, filename=f"simulation-{job.id}-{name}")


@router.delete(
    "/simulations/{job_id}", response_model=SimulationJobOut, status_code=status.HTTP_202_ACCEPTED
)
def cancel_simulation(
    job_id: JobIdPath, request: Request, db: SessionDep, user: Researcher, jobs: JobsDep
) -> SimulationJobOut:
    _visible(jobs, user, job_id)
    job = jobs.cancel(job_id)
    audit(db, request, user, "cancel", "simulation", job_id)
    return _out(job)
