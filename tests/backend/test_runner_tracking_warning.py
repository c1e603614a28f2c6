"""Tracking warnings of a session on the product runner: sent live from the telemetry the
worker writes (not from the control tick), the same as its report's and a re-simulation's."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

from backend.services import simulations as sims
from backend.services import telemetry_store as store
from backend.services.runner import ProcessSessionRunner, read_events

pytest.importorskip("sim")


class _Sink:
    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []
        self.finished: tuple[str, Any, dict[str, Any]] | None = None

    def on_event(self, sid: int, kind: str, t_s: float | None, data: Mapping[str, Any]) -> None:
        self.events.append({"kind": kind, "t_s": t_s, "data": dict(data)})

    def on_finished(self, sid: int, status: str, report: Any, summary: Any) -> None:
        self.finished = (status, report, dict(summary))


def _key(e: Mapping[str, Any]) -> tuple[float, str]:
    return (float(e["t_s"]), str(e["joint"]))


def test_a_knee_held_off_is_warned_live_once_and_as_the_report_and_resimulation_say(
    tmp_path: Path,
) -> None:
    """Passive knee bends against a patient holding the legs straight (4 s paced at 1 kHz):
    one ``tracking_warning`` event per knee, the session goes on to its end."""
    patient = {"height_m": 1.7, "mass_kg": 70.0, "affected_side": "right"}
    params: dict[str, Any] = {
        "seed": 0,
        "scenario": "suspended",
        "sim": {"intent": "hold", "strength_pct": 100.0},
        "trajectory_options": {"repetitions": 1},
        "tracking_warning_hold_s": 0.8,
    }
    spec: Any = {"session_id": 1, "device": "treadmill-3dof", "mode": "passive",
                 "trajectory": "exercise", "parameters": params, "duration_s": 4.0,
                 "strides": None, "patient": {**patient, "rom_rad": {}},
                 "telemetry_dir": str(tmp_path / "s1")}  # fmt: skip
    runner, sink = ProcessSessionRunner(), _Sink()
    runner.start(spec, sink)
    try:
        assert runner.wait(1, 90)
    finally:
        runner.shutdown(timeout_s=5)
    assert sink.finished is not None
    status, report, _summary = sink.finished
    assert status == "completed"
    live = [e["data"] for e in sink.events if e["kind"] == "tracking_warning"]
    assert sorted(e["joint"] for e in live) == ["left_knee_flexion", "right_knee_flexion"]
    assert all(e["duration_s"] > 0.8 and e["hold_s"] == 0.8 for e in live)
    assert not [e for e in sink.events if e["kind"] in ("fault", "auto_stop")]
    # the report (computed afterwards from the stored telemetry) lists the same warnings
    assert sorted(live, key=_key) == report["tracking_warnings"]
    # events.jsonl has them too (what re-simulation and recovery read)
    on_disk = [e["data"] for e in read_events(tmp_path / "s1") if e["kind"] == "tracking_warning"]
    assert sorted(on_disk, key=_key) == report["tracking_warnings"]
    # re-simulated the way the worker ran it: the same telemetry, the same warnings
    snapshot = {"mode": "passive", "trajectory": "exercise", "duration_s": 4.0}
    plan = sims.plan_from_db_session("treadmill-3dof", snapshot, patient, params)
    recorded = store.read_columns(tmp_path / "s1")
    _cols, again, _outcomes = sims.run_as_the_runner_did(plan, (), recorded["lateness_s"])
    assert again["tracking_warnings"] == report["tracking_warnings"]
