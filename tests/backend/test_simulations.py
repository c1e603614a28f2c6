"""The simulations API: roles, ownership, job status and results, limits per job and user."""

from __future__ import annotations

import time
from typing import Any

from backend.main import default_jobs
from backend.services.simulations import JobLimits
from tests.backend.conftest import Api, ApiFactory

# legs in the air (a passive normative gait on the loaded belt is refused at plan time)
PLAN = {
    "device": "treadmill-3dof",
    "scenario": "suspended",
    "mode": "passive",
    "duration_s": 0.2,
    "seed": 5,
}
LIMITS = JobLimits(
    max_cases_per_job=4,
    max_simulated_s_per_job=2.0,
    max_duration_s_per_case=1.0,
    max_active_jobs_per_user=1,
)


def _api(make_api: ApiFactory, *, execute: bool) -> Api:
    return make_api(jobs_factory=lambda s: default_jobs(s, limits=LIMITS, execute=execute))


def _wait(api: Api, job_id: str, who: str, timeout_s: float = 90.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job: dict[str, Any] = api.get(f"/api/v1/simulations/{job_id}", who).json()
        if job["status"] not in ("queued", "running"):
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish")


def test_a_researcher_runs_a_plan_and_gets_its_results(make_api: ApiFactory) -> None:
    api = _api(make_api, execute=True)
    try:
        r = api.post("/api/v1/simulations", "res", json={"plan": PLAN})
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["kind"] == "plan" and job["progress"]["total"] == 1
        assert job["status"] in ("queued", "running")
        done = _wait(api, job["id"], "res")
        assert done["status"] == "completed", done
        assert done["progress"] == {"done": 1, "total": 1, "failed": 0, "fraction": 1.0}
        res = api.get(f"/api/v1/simulations/{job['id']}/results", "res")
        assert res.status_code == 200, res.text
        body = res.json()
        (row,) = body["rows"]
        assert row["error"] == "" and row["simulated_s"] > 0.19
        (report,) = body["reports"]
        assert report["summary"]["tracking_rms_deg"] == row["tracking_rms_deg"]
        assert report["meta"]["plan"]["seed"] == 5
        csv = api.get(f"/api/v1/simulations/{job['id']}/files/summary.csv", "res")
        assert csv.status_code == 200 and csv.text.startswith("case,")
        # the owner lists it; an admin sees it; the audit trail has it
        assert [j["id"] for j in api.get("/api/v1/simulations", "res").json()] == [job["id"]]
        assert api.get(f"/api/v1/simulations/{job['id']}", "admin").status_code == 200
        rows = api.audit_rows(action="simulate")
        assert rows and rows[-1]["resource_id"] == job["id"] and rows[-1]["outcome"] == "success"
    finally:
        api.app.state.simulations.close()


def test_roles_and_ownership(make_api: ApiFactory) -> None:
    api = _api(make_api, execute=False)
    assert api.client.post("/api/v1/simulations", json={"plan": PLAN}).status_code == 401
    r = api.post("/api/v1/simulations", "ther1", json={"plan": PLAN})
    assert r.status_code == 403
    mine = api.post("/api/v1/simulations", "admin", json={"plan": PLAN}).json()
    # a researcher cannot see (or learn of) someone else's job
    assert api.get(f"/api/v1/simulations/{mine['id']}", "res").status_code == 404
    assert api.delete(f"/api/v1/simulations/{mine['id']}", "res").status_code == 404
    assert api.get("/api/v1/simulations", "res").json() == []
    assert api.get("/api/v1/simulations/" + "0" * 32, "res").status_code == 404
    assert api.get("/api/v1/simulations/not-a-job", "res").status_code == 422
    api.app.state.simulations.close()


def test_limits_per_job_and_per_user(make_api: ApiFactory) -> None:
    api = _api(make_api, execute=False)
    post = lambda body: api.post("/api/v1/simulations", "res", json=body)  # noqa: E731
    too_many = {"base": PLAN, "grid": {"seed": [1, 2, 3, 4, 5]}}
    r = post({"grid": too_many})
    assert r.status_code == 413 and "5 cases" in r.json()["detail"]
    r = post({"plan": {**PLAN, "duration_s": 5.0}})
    assert r.status_code == 413 and "duration_s 5" in r.json()["detail"]
    r = post({"grid": {"base": {**PLAN, "duration_s": 0.9}, "grid": {"seed": [1, 2, 3]}}})
    assert r.status_code == 413 and "simulated seconds" in r.json()["detail"]
    first = post({"plan": PLAN})
    assert first.status_code == 202
    second = post({"plan": PLAN})
    assert second.status_code == 429 and "limit 1 per user" in second.json()["detail"]
    # results of a job that has not run: 409 with its progress
    job_id = first.json()["id"]
    r = api.get(f"/api/v1/simulations/{job_id}/results", "res")
    assert r.status_code == 409 and "0/1" in r.json()["detail"]
    # cancelling frees the slot
    cancelled = api.delete(f"/api/v1/simulations/{job_id}", "res")
    assert cancelled.status_code == 202 and cancelled.json()["status"] == "cancelled"
    assert post({"plan": PLAN}).status_code == 202
    api.app.state.simulations.close()


def test_bad_requests_are_422_naming_the_field(make_api: ApiFactory) -> None:
    api = _api(make_api, execute=False)
    post = lambda body: api.post("/api/v1/simulations", "res", json=body)  # noqa: E731
    r = post({"plan": {**PLAN, "mode": "flying"}})
    assert r.status_code == 422 and "mode must be one of" in r.text
    r = post({"plan": {**PLAN, "bogus": 1}})
    assert r.status_code == 422 and "bogus" in r.text
    r = post({"grid": {"grid": {"mode": "passive"}}})
    assert r.status_code == 422 and "must be a list" in r.text
    assert post({}).status_code == 422
    assert post({"plan": PLAN, "grid": {"base": PLAN}}).status_code == 422
    assert post({"plan": PLAN, "extra": 1}).status_code == 422
    assert api.get("/api/v1/simulations", "res").json() == []  # nothing was queued
    api.app.state.simulations.close()


def test_jobs_survive_a_restart_as_interrupted(tmp_path: Any) -> None:
    from backend.services.simulations import JobManager, grid_from_mapping

    grid = grid_from_mapping({"base": PLAN}, shorthand=False)
    first = JobManager(tmp_path, limits=LIMITS, execute=False)
    job = first.submit(7, grid, kind="plan")
    first.close()
    again = JobManager(tmp_path, limits=LIMITS, execute=False)
    (found,) = again.list(7)
    assert found.id == job.id and found.status == "interrupted"
    assert found.error is not None and "submit it again" in found.error
    assert again.list(8) == []
    # an interrupted job no longer counts against the user's active jobs
    again.submit(7, grid, kind="plan")
    again.close()
