"""Session runner machinery (worker process per session), with the test loop of
``test_runner_support`` so that these tests fail only for the runner's own faults."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from backend.services import telemetry_store as store
from backend.services.runner import ProcessSessionRunner, read_events

FACTORY = "tests.backend.test_runner_support:make_loop"
ROOT = Path(__file__).resolve().parents[2]


class Sink:
    def __init__(self) -> None:
        self.events: list[tuple[int, str, float | None, dict[str, Any]]] = []
        self.finished: dict[int, tuple[str, Any, dict[str, Any]]] = {}

    def on_event(self, sid: int, kind: str, t_s: float | None, data: Mapping[str, Any]) -> None:
        self.events.append((sid, kind, t_s, dict(data)))

    def on_finished(self, sid: int, status: str, report: Any, summary: Mapping[str, Any]) -> None:
        self.finished[sid] = (status, report, dict(summary))

    def kinds(self, sid: int) -> list[str]:
        return [k for s, k, _, _ in self.events if s == sid]


def spec(tmp: Path, sid: int = 1, duration_s: float = 2.0, **params: Any) -> dict[str, Any]:
    return {
        "session_id": sid,
        "device": "test",
        "mode": "passive",
        "trajectory": "sine",
        "parameters": params,
        "duration_s": duration_s,
        "strides": None,
        "patient": {"height_m": 1.7, "mass_kg": 70.0, "affected_side": "left", "rom_rad": {}},
        "telemetry_dir": str(tmp / f"s{sid}"),
    }


@pytest.fixture
def runner() -> Any:
    r = ProcessSessionRunner(loop_factory=FACTORY)
    yield r
    r.shutdown(timeout_s=5)


def _tick_starts(cols: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> np.ndarray:
    """Monotonic-clock time at which each tick actually started (schedule + lateness)."""
    return meta["t0_monotonic_s"] + cols["tick"] * meta["dt_s"] + cols["lateness_s"]


def test_estop_takes_effect_at_the_first_tick_after_the_command(
    runner: Any, tmp_path: Path
) -> None:
    sink = Sink()
    s = spec(tmp_path, duration_s=20.0)
    runner.start(s, sink)
    sub = runner.subscribe(1)
    while (batch := sub.get(5.0)) is not None and batch.values[-1, 0] < 0.5:
        pass  # let it run half a second
    before = time.monotonic()
    runner.estop(1)
    after = time.monotonic()
    assert runner.wait(1, 10)
    status, _, summary = sink.finished[1]
    assert status == "estopped"
    cols = store.read_columns(Path(s["telemetry_dir"]))
    meta = store.read_meta(Path(s["telemetry_dir"]))
    starts = _tick_starts(cols, meta)
    hit = np.flatnonzero(cols["mode"] == "estop")
    assert hit.size, "no tick recorded the e-stop"
    k_e = int(hit[0])
    applied = [d for sid, k, _, d in sink.events if k == "estop_applied"]
    assert applied and applied[0]["tick"] == k_e
    sent = next(c for c in runner.command_log(1) if c["kind"] == "estop")
    assert before <= sent["stamped_s"] == applied[0]["command_sent_monotonic_s"] <= after
    # Within one tick: not before the tick during which it was sent, and no later than the
    # first tick that began once it was in the worker's pipe.
    assert k_e >= int(np.searchsorted(starts, sent["stamped_s"], side="right")) - 1
    assert k_e <= int(np.searchsorted(starts, sent["written_s"], side="right")), k_e
    # the torque is off from the e-stop tick on, and the session ended (device safe)
    torque = np.column_stack([v for c, v in cols.items() if c.startswith("tau_device_nm.")])
    assert np.all(torque[k_e:] == 0.0) and np.any(torque[:k_e] != 0.0)
    assert summary["ticks"] == cols["t_s"].size


def test_pause_resume_parameters_and_stop(runner: Any, tmp_path: Path) -> None:
    sink = Sink()
    s = spec(tmp_path, duration_s=30.0, amplitude_rad=0.5)
    runner.start(s, sink)
    sub = runner.subscribe(1)

    def run_until(t_s: float) -> None:
        while (b := sub.get(5.0)) is not None and b.values[-1, 0] < t_s:
            pass

    run_until(0.3)
    with pytest.raises(ValueError, match="amplitude_rad"):
        runner.set_parameters(1, {"amplitude_rad": 3.0})
    with pytest.raises(ValueError, match="parameters.gain"):
        runner.set_parameters(1, {"gain": 1.0})
    runner.set_parameters(1, {"amplitude_rad": 0.2})
    run_until(1.6)
    runner.pause(1)
    run_until(1.9)
    live = runner.live_status(1)
    assert live is not None and live["status"] == "paused" and live["mode"] == "paused"
    runner.resume(1)
    run_until(2.2)
    runner.stop(1)
    assert runner.wait(1, 10)
    assert sink.finished[1][0] == "stopped"
    cols = store.read_columns(Path(s["telemetry_dir"]))
    ref = cols["q_ref_rad.left_knee_flexion"]
    _, _, t_change, change = next(e for e in sink.events if e[1] == "parameter_change")
    assert t_change is not None
    k_change = int(round(t_change * 1000))
    assert change["parameters"] == {"amplitude_rad": 0.2}
    assert np.max(np.abs(ref[:k_change])) == pytest.approx(0.5, abs=0.01)
    assert np.max(np.abs(ref[k_change:])) == pytest.approx(0.2, abs=0.01)
    paused = cols["mode"] == "paused"
    assert 0.2 < paused.mean() * cols["t_s"][-1] < 10.0  # paused between the two commands
    # the reference holds still while paused
    assert np.ptp(ref[paused]) < 1e-9


def test_a_loop_fault_stops_safely_and_is_recorded(runner: Any, tmp_path: Path) -> None:
    sink = Sink()
    s = spec(tmp_path, duration_s=5.0, fail_at_tick=300)
    runner.start(s, sink)
    assert runner.wait(1, 15)
    status, _, summary = sink.finished[1]
    assert status == "stopped"
    fault = next(d for sid, k, _, d in sink.events if k == "fault")
    assert fault["code"] == "loop_error" and fault["tick"] == 300
    cols = store.read_columns(Path(s["telemetry_dir"]))
    assert cols["t_s"].size == 300 and summary["ticks"] == 300
    assert any(e["kind"] == "fault" for e in read_events(Path(s["telemetry_dir"])))


def test_a_session_that_cannot_start_is_reported_not_hung(runner: Any, tmp_path: Path) -> None:
    sink = Sink()
    runner.start(spec(tmp_path, amplitude_rad="not a number"), sink)
    assert runner.wait(1, 15)
    assert sink.finished[1][0] == "stopped"
    assert sink.events[0][1] == "fault" and sink.events[0][3]["code"] == "start_failed"
    with pytest.raises(KeyError):
        runner.estop(1)
    with pytest.raises(ValueError, match="telemetry_dir"):
        bad: Any = {"session_id": 2, "device": "x", "mode": "passive"}
        runner.start(bad, sink)


def test_concurrent_sessions_do_not_interfere(runner: Any, tmp_path: Path) -> None:
    sink = Sink()
    amplitudes = {1: 0.2, 2: 0.4, 3: 0.6}
    for sid, amp in amplitudes.items():
        runner.start(spec(tmp_path, sid, duration_s=2.0, amplitude_rad=amp), sink)
    subs = {sid: runner.subscribe(sid, max_queue=1000) for sid in amplitudes}
    runner.estop(2)
    received: dict[int, list[Any]] = {sid: [] for sid in amplitudes}
    for sid, sub in subs.items():
        while not sub.closed:
            batch = sub.get(5.0)
            if batch is not None:
                received[sid].append(batch)
    for sid in amplitudes:
        assert runner.wait(sid, 10)
    assert {sid: sink.finished[sid][0] for sid in amplitudes} == {
        1: "completed",
        2: "estopped",
        3: "completed",
    }
    for sid, amp in amplitudes.items():
        directory = tmp_path / f"s{sid}"
        cols = store.read_columns(directory)
        assert store.read_meta(directory)["session_id"] == sid
        ref = cols["q_ref_rad.right_knee_flexion"]
        assert np.max(np.abs(ref)) == pytest.approx(amp, abs=0.01) or sid == 2
        np.testing.assert_array_equal(cols["tick"], np.arange(cols["tick"].size))
        if sid != 2:
            assert cols["t_s"].size == 2000
        # the stream is this session's telemetry, decimated (every 10th tick), ≥ 50 Hz
        rows = np.concatenate([b.values for b in received[sid]])
        channels = subs[sid].channels
        ticks = rows[:, channels.index("tick")].astype(int)
        assert np.all(ticks % 10 == 0)
        np.testing.assert_allclose(
            rows[:, channels.index("q_ref_rad.right_knee_flexion")], ref[ticks], rtol=1e-6
        )
        # from the moment it subscribed: ≥ 50 Hz of the 100 Hz decimated stream arrived
        assert (
            ticks.size >= 0.5 * (ticks[-1] - ticks[0]) / 10 and ticks[-1] >= cols["t_s"].size - 200
        )
        wall = np.concatenate([b.wall_s for b in received[sid]])
        assert np.all(np.diff(wall) > 0)


_PARENT = textwrap.dedent(
    """
    import sys, time
    from backend.services.runner import ProcessSessionRunner
    class Sink:
        def on_event(self, *a): pass
        def on_finished(self, *a): pass
    if __name__ == "__main__":
        r = ProcessSessionRunner(loop_factory=sys.argv[2])
        r.start({"session_id": 7, "device": "t", "mode": "passive", "trajectory": "sine",
                 "parameters": {}, "duration_s": 60.0, "strides": None,
                 "patient": {"height_m": 1.7, "mass_kg": 70.0, "affected_side": "left",
                             "rom_rad": {}},
                 "telemetry_dir": sys.argv[1]}, Sink())
        info = r.session_info(7)
        print(info["pid"], flush=True)
        time.sleep(120)
    """
)


def test_worker_makes_the_device_safe_when_its_server_dies(tmp_path: Path) -> None:
    script = tmp_path / "parent.py"
    script.write_text(_PARENT)
    directory = tmp_path / "s7"
    with subprocess.Popen(
        [sys.executable, str(script), str(directory), FACTORY],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    ) as parent:
        assert parent.stdout is not None
        worker_pid = int(parent.stdout.readline())
        time.sleep(1.0)
        killed_at = time.monotonic()
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        try:
            os.kill(worker_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        os.kill(worker_pid, signal.SIGKILL)
        pytest.fail("the worker outlived its server")
    events = read_events(directory)
    lost = [e for e in events if e["kind"] == "parent_lost"]
    assert lost and lost[0]["data"]["action"] == "estop"
    for path in store.list_files(directory).readable:  # every file readable as it is
        store.pq.read_metadata(path)
    meta = store.read_meta(directory)
    cols = store.read_columns(directory)
    starts = _tick_starts(cols, meta)
    assert starts[-1] >= killed_at - 1.0  # at most the last second lost (here: none)
    k_lost = lost[0]["data"]["tick"]
    assert cols["mode"][k_lost] == "estop" and cols["mode"][k_lost - 1] != "estop"
    assert json.loads(json.dumps(meta))["session_id"] == 7


def test_the_product_loop_runs_on_the_simulator_in_a_worker(tmp_path: Path) -> None:
    """Default factory: device_factory's SimulatedExo driven by the session engine, end to end."""
    from therapy.telemetry import MODE_NAMES, telemetry_columns

    runner = ProcessSessionRunner()  # EXO_DEVICE=sim, the session engine
    sink = Sink()
    s = spec(tmp_path, duration_s=1.0)
    # full-7dof's walking default on the treadmill (its normative gait there is refused)
    s.update(device="full-7dof", trajectory="gait")
    s["parameters"] = {"speed": "VerySlow", "belt_adapted": True}
    with pytest.raises(ValueError, match="mode"):
        bad: Any = {**s, "mode": "levitate"}
        runner.start(bad, sink)  # refused before any process starts
    good: Any = s
    runner.start(good, sink)
    try:
        assert runner.wait(1, 60)
    finally:
        runner.shutdown(timeout_s=5)
    status, report, summary = sink.finished[1]
    assert status in ("completed", "estopped", "stopped")
    directory = Path(s["telemetry_dir"])
    cols = store.read_columns(directory)
    joints = [c.split(".", 1)[1] for c in cols if c.startswith("q_rad.")]
    assert tuple(cols) == telemetry_columns(joints)
    assert summary["ticks"] == cols["t_s"].size <= 1001
    assert report is not None and report["samples"] == cols["t_s"].size
    # a fault the supervisor saw in the loop reached the sink as an event
    modes = {MODE_NAMES.get(int(m), "?") for m in cols["mode"]}
    if "estop" in modes:
        assert "fault" in sink.kinds(1) or "device_fault" in sink.kinds(1)


def test_sigterm_to_the_worker_is_a_recorded_safe_stop(runner: Any, tmp_path: Path) -> None:
    sink = Sink()
    s = spec(tmp_path, duration_s=30.0)
    runner.start(s, sink)
    pid = runner.session_info(1)["pid"]
    sub = runner.subscribe(1)
    while (b := sub.get(5.0)) is not None and b.values[-1, 0] < 0.3:
        pass
    os.kill(pid, signal.SIGTERM)
    assert runner.wait(1, 15)
    assert sink.finished[1][0] == "interrupted"
    sig = next(d for _, k, _, d in sink.events if k == "signal")
    assert sig["signal"] == signal.SIGTERM and sig["action"] == "estop"
    cols = store.read_columns(Path(s["telemetry_dir"]))
    assert cols["mode"][sig["tick"]] == "estop" and cols["mode"][sig["tick"] - 1] == "passive"
    assert sink.finished[1][2]["telemetry_files"] == [store.FINAL_NAME]
