"""The one place the golden tests call product code: how sessions run today, as small functions
that a refactor of the session-running code can point at its new engine.

- `simulate`: what ``exo simulate`` does with a plan (``backend.services.headless``).
- `server_session`: what a server session does with a session record and in-session commands,
  unpaced and with zero lateness: the session engine with the worker's commands
  (``backend.services.simulations.run_as_the_runner_did``) and the server's report
  (``backend.services.runner.compute_report``).

Both return the telemetry columns as stored (float32 round trip except ``t_s`` / ``tick``) and
JSON-able data; a plan the product refuses raises ValueError with the product's message.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

#: What ``exo simulate --no-plots`` lists in report.json (the report's ``files`` key).
SIMULATE_FILES = ["telemetry.parquet", "report.json", "plan.json", "run.json"]


def canonical(report: Mapping[str, Any] | None) -> Any:
    """The report as its canonical JSON reads back (what report.json holds)."""
    from therapy.metrics import dumps_report

    if report is None:
        return None
    return json.loads(dumps_report(report))


def resolve_plan(plan: Mapping[str, Any]) -> dict[str, Any]:
    """The resolved plan (what ``exo simulate`` writes to plan.json)."""
    from backend.services.headless import normalise_plan

    out: dict[str, Any] = json.loads(json.dumps(normalise_plan(dict(plan)).to_dict()))
    return out


def simulate(plan: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """``exo simulate --plan`` of ``plan`` (sim backend): (columns, report as in report.json,
    without the wall-clock figures that go to run.json). ValueError: the refusal ``exo
    simulate`` prints (a bad field, or a plan `therapy.feasibility` knows would fault)."""
    from backend.services.headless import make_device, normalise_plan, run_plan
    from therapy.devices import load_device
    from therapy.feasibility import require_feasible

    spec = normalise_plan(dict(plan))
    require_feasible(spec, load_device(spec.device))
    exo = make_device(spec, "sim")
    columns, report, _result = run_plan(spec, device=exo)
    report["files"] = list(SIMULATE_FILES)
    return columns, canonical(report)


def seam_plan(seam_spec: Mapping[str, Any]) -> dict[str, Any]:
    """The plan the runner builds from a session record (``SessionPlan.from_record``)."""
    from therapy.plan import SessionPlan

    out: dict[str, Any] = json.loads(json.dumps(SessionPlan.from_record(seam_spec).to_dict()))
    return out


def server_session(
    seam_spec: Mapping[str, Any], commands: Sequence[Mapping[str, Any]]
) -> tuple[dict[str, np.ndarray], Any, dict[str, Any]]:
    """A server session of ``seam_spec`` with ``commands`` (``{"tick", "kind", "parameters"}``,
    each applied before its tick, as the worker drains its command pipe), unpaced, zero
    lateness. Returns (columns, the server's report or None, what the worker reports besides:
    status, ticks, the kernel's e-stop time, each command's outcome). The report's
    ``estop_at_s`` is the tick of the first applied e-stop × dt, as the worker records it."""
    from backend.services.device_factory import CONTROL_DT_S
    from backend.services.runner import compute_report
    from backend.services.simulations import Command, run_as_the_runner_did

    cmds = [
        Command(int(c["tick"]), str(c["kind"]), dict(c.get("parameters") or {})) for c in commands
    ]
    columns, report, outcomes = run_as_the_runner_did(seam_plan(seam_spec), cmds)
    estops = [o["tick"] for o in outcomes if o["kind"] == "estop" and o.get("applied")]
    estop_at_s = estops[0] * CONTROL_DT_S if estops else None
    server_report = compute_report(columns, dict(seam_spec), estop_at_s=estop_at_s)
    run = report["run"]
    session = {
        "status": run["status"],
        "ticks": run["ticks"],
        "kernel_estop_requested_at_s": run["estop_requested_at_s"],
        "estop_at_s": estop_at_s,
        "mode_changes": run["mode_changes"],
        "commands": outcomes,
    }
    return columns, canonical(server_report), json.loads(json.dumps(session))
