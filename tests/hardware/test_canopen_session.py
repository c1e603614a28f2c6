"""A therapy session in the server's worker process on EXO_DEVICE=canopen-emulated: the real
CANopen driver against emulated drives, paced at 1 kHz, recorded like any other session."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from backend.services import telemetry_store as store
from backend.services.runner import ProcessSessionRunner
from therapy.telemetry import telemetry_columns


class _Sink:
    def __init__(self) -> None:
        self.finished: dict[int, tuple[str, Any, Any]] = {}
        self.events: list[tuple[int, str, Any]] = []

    def on_event(self, session_id: int, kind: str, t_s: float | None, data: Any) -> None:
        self.events.append((session_id, kind, dict(data)))

    def on_finished(self, session_id: int, status: str, report: Any, summary: Any) -> None:
        self.finished[session_id] = (status, report, summary)


def test_a_session_runs_through_the_canopen_driver_in_the_worker(tmp_path: Path) -> None:
    runner = ProcessSessionRunner(device_backend="canopen-emulated")
    sink = _Sink()
    spec: Any = {
        "session_id": 7,
        "device": "hemiplegic-2dof",
        "mode": "passive",
        "trajectory": "gait",
        "parameters": {"scenario": "suspended"},
        "duration_s": 1.5,
        "strides": None,
        "patient": {"height_m": 1.7, "mass_kg": 70.0, "affected_side": "right", "rom_rad": {}},
        "telemetry_dir": str(tmp_path / "s7"),
    }
    runner.start(spec, sink)
    try:
        assert runner.wait(7, 90)
    finally:
        runner.shutdown(timeout_s=5)
    status, report, summary = sink.finished[7]
    faults = [d.get("code") for _, kind, d in sink.events if kind == "fault"]
    # A host too busy to keep the emulated bus at 1 kHz must end in a safe stop for missed
    # ticks (the watchdog), never in anything else; an idle host completes.
    assert status == "completed" or (status == "estopped" and set(faults) == {"missed_ticks"}), (
        status,
        sink.events,
    )
    cols = store.read_columns(Path(spec["telemetry_dir"]))
    joints = [c.split(".", 1)[1] for c in cols if c.startswith("q_rad.")]
    assert tuple(cols) == telemetry_columns(joints)
    assert cols["t_s"].size >= 1400
    # The driver's readings are what the loop controlled: the driven leg followed the gait
    # (over the whole session when it completed, else until the safe stop).
    if status == "completed":
        assert report["joints"]["right_hip_flexion"]["tracking_rms_deg"] < 2.0
    else:
        live = cols["mode"] == cols["mode"][0]
        err = cols["q_rad.right_hip_flexion"][live] - cols["q_ref_rad.right_hip_flexion"][live]
        assert live.sum() > 10 and float(abs(err).max()) < 0.05
