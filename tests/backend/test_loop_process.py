"""The session's two processes: a loop process whose only Python thread is the loop, and a
recorder that may stall, crash or fall behind without making the loop wait or losing what the
loop published (backend/services/session_loop.py, backend/services/telemetry_ring.py)."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from backend.services import telemetry_store as store
from backend.services.runner import ProcessSessionRunner
from backend.services.telemetry_ring import (
    PUBLISH_EVERY_TICKS,
    FrameReader,
    FrameWriter,
    TelemetryRing,
)
from tests.backend.test_runner import FACTORY, Sink, _tick_starts, spec


@pytest.fixture
def runner() -> Any:
    r = ProcessSessionRunner(loop_factory=FACTORY)
    yield r
    r.shutdown(timeout_s=5)


def _wait_t(runner: Any, sid: int, t_s: float, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while (live := runner.live_status(sid)) is None or live["t_s"] < t_s:
        assert time.monotonic() < deadline, f"the session did not reach {t_s} s"
        time.sleep(0.02)


def test_the_loop_process_runs_the_loop_alone_and_the_recorder_apart(tmp_path: Path) -> None:
    """The product loop on the simulator: its process holds one Python thread, the loop's; the
    telemetry writer and the server's messages are another process's."""
    runner = ProcessSessionRunner()
    sink = Sink()
    s = spec(tmp_path, duration_s=0.5)
    s.update(device="hemiplegic-2dof", trajectory="sit_to_stand")
    s["parameters"] = {}
    runner.start(s, sink)  # type: ignore[arg-type]
    try:
        info = runner.session_info(1)
        assert runner.wait(1, 60)
    finally:
        runner.shutdown(timeout_s=5)
    assert info["threads"] == ["MainThread"]
    assert info["recorder_pid"] != info["pid"] != os.getpid()
    status, report, summary = sink.finished[1]
    cols = store.read_columns(Path(s["telemetry_dir"]))
    assert summary["ticks"] == cols["t_s"].size and report["samples"] == cols["t_s"].size


def test_a_stalled_recorder_does_not_stall_the_loop_and_loses_nothing(
    runner: Any, tmp_path: Path
) -> None:
    """SIGSTOP the recorder for 0.6 s: the loop goes on ticking meanwhile (in one process, as
    before, it would have stopped with it), and every tick reaches the telemetry in order."""
    sink = Sink()
    s = spec(tmp_path, duration_s=3.0)
    runner.start(s, sink)
    info = runner.session_info(1)
    _wait_t(runner, 1, 0.5)
    recorder = info["recorder_pid"]
    stopped_at = time.monotonic()
    os.kill(recorder, signal.SIGSTOP)
    time.sleep(0.6)
    resumed_at = time.monotonic()
    os.kill(recorder, signal.SIGCONT)
    assert runner.wait(1, 30)
    status, _, summary = sink.finished[1]
    assert status == "completed"
    directory = Path(s["telemetry_dir"])
    cols = store.read_columns(directory)
    ticks = cols["tick"].astype(np.int64)
    assert np.array_equal(ticks, np.arange(ticks.size)) and ticks.size == summary["ticks"]
    starts = _tick_starts(cols, store.read_meta(directory))
    during = int(np.count_nonzero((starts > stopped_at) & (starts < resumed_at)))
    assert during >= 200, f"only {during} ticks ran while the recorder was stopped"


def test_a_loop_process_killed_mid_session_keeps_what_it_published(
    runner: Any, tmp_path: Path
) -> None:
    sink = Sink()
    s = spec(tmp_path, duration_s=30.0)
    runner.start(s, sink)
    info = runner.session_info(1)
    _wait_t(runner, 1, 1.0)
    os.kill(info["pid"], signal.SIGKILL)
    assert runner.wait(1, 30)
    status, report, summary = sink.finished[1]
    assert status == "stopped"
    died = [d for _, k, _, d in sink.events if k == "fault" and d.get("code") == "worker_died"]
    assert died and died[0]["process"] == "loop" and died[0]["pid"] == info["pid"]
    assert summary["telemetry_files"] == [store.FINAL_NAME]
    cols = store.read_columns(Path(s["telemetry_dir"]))
    # ≥ 1 s ran; at most the last unpublished ticks (< PUBLISH_EVERY_TICKS) are lost
    assert cols["t_s"].size >= 1000 and cols["t_s"].size == summary["ticks"]
    # the rows end at the kill: the status that said 1.0 s was sent once they were published
    assert cols["t_s"][-1] >= 1.0 - PUBLISH_EVERY_TICKS * 0.001


def test_a_killed_recorder_makes_the_loop_stop_safely_and_leave(
    runner: Any, tmp_path: Path
) -> None:
    sink = Sink()
    s = spec(tmp_path, duration_s=60.0)
    runner.start(s, sink)
    info = runner.session_info(1)
    _wait_t(runner, 1, 1.0)
    os.kill(info["recorder_pid"], signal.SIGKILL)
    assert runner.wait(1, 30)
    # the loop leaves by itself (after its few seconds of controlled stop)
    assert _gone(info["pid"]), "the loop process outlived its recorder"
    status, _, summary = sink.finished[1]
    assert status == "stopped"
    assert any(d.get("code") == "worker_died" for _, k, _, d in sink.events if k == "fault")
    # recovered from the segments on disk: all but the last ≤ 0.5 s (the 0.25 s segment being
    # filled and the one being written when the recorder died)
    assert summary["ticks"] >= 500


# -- the channels alone ---------------------------------------------------------------------
def test_the_ring_hands_rows_over_in_order_across_its_wrap() -> None:
    ring = TelemetryRing.create(8 * 3 * 50)  # 50 rows of 3
    try:
        reader = TelemetryRing.attach(ring.name)
        assert ring.configure(3) == 50
        reader.view()
        taken = []
        posts: list[int] = []
        for k in range(130):
            assert ring.room(k)
            ring.slot(k)[:] = (k, 2.0 * k, -k)
            if (k + 1) % PUBLISH_EVERY_TICKS == 0:
                ring.publish(k + 1, lambda: posts.append(1))
                taken.append(reader.take(reader.published()))
        rows = np.concatenate(taken)
        assert np.array_equal(rows[:, 0], np.arange(130)) and np.array_equal(
            rows[:, 2], -rows[:, 0]
        )
        assert len(posts) == 13
        reader.close_mapping()
    finally:
        ring.close(unlink=True)


def test_the_ring_refuses_to_overwrite_a_row_not_yet_read() -> None:
    ring = TelemetryRing.create(8 * 2 * 40)
    try:
        reader = TelemetryRing.attach(ring.name)
        ring.configure(2)
        reader.view()
        for k in range(40):
            assert ring.room(k)
            ring.slot(k)[:] = k
        assert not ring.room(40)  # the reader has read nothing: row 0 is still wanted
        ring.publish(40, lambda: None)
        assert reader.take(25)[-1, 0] == 24
        assert ring.room(40 + 24) and not ring.room(40 + 25)
        reader.close_mapping()
    finally:
        ring.close(unlink=True)


def test_frames_never_block_the_writer_and_arrive_whole_and_in_order() -> None:
    r, w = os.pipe()
    writer, reader = FrameWriter(w), FrameReader(r)
    payload = b"x" * 10_000
    t0 = time.monotonic()
    for i in range(500):  # 5 MB: more than the pipe holds while nobody reads
        writer.send(("event", i, payload))
    assert time.monotonic() - t0 < 5.0  # (it would block for good if it waited on the pipe)
    assert writer.pending_bytes > 0
    got = []
    while len(got) < 500:
        reader.wait(0.1)
        got += reader.read()
        writer.flush()
    assert [g[1] for g in got] == list(range(500)) and all(g[2] == payload for g in got)
    writer.close()
    reader.wait(0.5)
    assert reader.read() == [] and reader.eof
    reader.close()


def _gone(pid: int, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def _spare_pids(runner: Any, timeout_s: float = 60.0) -> tuple[int, int]:
    deadline = time.monotonic() + timeout_s
    while (spare := runner._spare) is None:
        assert time.monotonic() < deadline, "no spare was started"
        time.sleep(0.05)
    return spare.loop_process.pid, spare.process.pid


def test_a_spare_pair_of_processes_takes_the_next_session_and_is_replaced(
    tmp_path: Path,
) -> None:
    """The runner keeps a loop and a recorder started ahead of the next session; a session
    runs in them as in a pair spawned for it, the next session gets a new spare, and an
    unused spare leaves with the runner."""
    runner = ProcessSessionRunner(loop_factory=FACTORY, spare=True)
    try:
        sink = Sink()
        first_loop, first_recorder = _spare_pids(runner)
        runner.start(spec(tmp_path, sid=1, duration_s=0.5), sink)
        info = runner.session_info(1)
        assert (info["pid"], info["recorder_pid"]) == (first_loop, first_recorder)
        assert runner.wait(1, 30) and sink.finished[1][0] == "completed"
        cols = store.read_columns(tmp_path / "s1")
        assert np.array_equal(cols["tick"], np.arange(cols["tick"].size))
        second_loop, _ = _spare_pids(runner)
        assert second_loop != first_loop
        runner.start(spec(tmp_path, sid=2, duration_s=0.3), sink)
        assert runner.session_info(2)["pid"] == second_loop
        assert runner.wait(2, 30) and sink.finished[2][0] == "completed"
        third = _spare_pids(runner)
    finally:
        runner.shutdown(timeout_s=5)
    assert all(_gone(pid) for pid in third)  # the unused spare left with the runner
