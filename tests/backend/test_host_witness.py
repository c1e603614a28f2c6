"""The host witness: a missed-ticks e-stop says whether the whole computer paused or the
session's loop alone stalled (backend/services/host_witness.py).

A paused host is made for real: SIGSTOP of every process involved (the witness and the session
worker) at once, as a hypervisor freezing the VM's vCPUs does to all of them; a stalled loop is
the product loop sleeping inside its step while the host runs on (test_runner_pacing)."""

from __future__ import annotations

import os
import signal
import struct
import time
from pathlib import Path
from typing import Any

import pytest

from backend.services.host_witness import (
    GAP_THRESHOLD_S,
    HostWitness,
    WitnessView,
    _fifo_allowed,
    describe,
)
from backend.services.runner import ProcessSessionRunner
from tests.backend.test_runner import Sink
from tests.backend.test_runner_pacing import suspended_gait_spec

needs_fifo = pytest.mark.skipif(
    not _fifo_allowed(), reason="the witness runs only where SCHED_FIFO is allowed"
)


def _wait_heartbeat(view: WitnessView, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while view.heartbeat_s() < time.monotonic() - 0.01:
        assert time.monotonic() < deadline, "the witness never started beating"
        time.sleep(0.01)


def _suspend(pids: list[int], seconds: float) -> tuple[float, float]:
    t0 = time.monotonic()
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    time.sleep(seconds)
    for pid in pids:
        os.kill(pid, signal.SIGCONT)
    return t0, time.monotonic()


def test_the_verdict_reads_the_overlap_of_the_recorded_gaps(tmp_path: Path) -> None:
    """The read side alone, on a file written by hand: overlaps are clipped to the window,
    the longest one wins, a window the witness has not reached yet gets no verdict."""
    from backend.services import host_witness as hw

    path = tmp_path / "witness"
    buf = bytearray(hw._SIZE)
    gaps = [(10.0, 10.030), (20.0, 20.080), (30.0, 30.004)]
    for i, (a, b) in enumerate(gaps):
        struct.pack_into("dd", buf, 8 * (hw._HEAD + 2 * i), a, b)
    struct.pack_into("d", buf, 8, float(len(gaps)))
    struct.pack_into("d", buf, 0, 40.0)  # heartbeat
    path.write_bytes(bytes(buf))
    view = WitnessView(str(path))
    try:
        assert view.host_pause_s(20.010, 20.050) == pytest.approx(0.040)
        assert view.host_pause_s(19.9, 20.2) == pytest.approx(0.080)
        assert view.host_pause_s(9.0, 31.0) == pytest.approx(0.080)  # the longest
        assert view.host_pause_s(11.0, 19.0) == 0.0  # nothing overlaps
        assert view.host_pause_s(41.0, 42.0, wait_s=0.01) is None  # not caught up
    finally:
        view.close()
    assert "computer itself stalled for 80 ms" in str(describe(0.080, 0.085))
    assert "this session's" in str(describe(0.0, 0.085))
    assert describe(None, 0.085) is None


def test_every_pause_health_counts_is_named_by_a_stall_over_it(tmp_path: Path) -> None:
    """GET /health and a session's verdict read one record: for each pause /health counts, a
    loop stall over the same moment names that pause in its fault (wholly the computer's, or
    partly); a stall elsewhere is the session's own."""
    from backend.services import host_witness as hw
    from backend.services.runner import host_verdict

    path = tmp_path / "witness"
    buf = bytearray(hw._SIZE)
    gaps = [(10.0, 10.050), (20.0, 20.025), (30.0, 30.004), (40.0, 40.021)]
    for i, (a, b) in enumerate(gaps):
        struct.pack_into("dd", buf, 8 * (hw._HEAD + 2 * i), a, b)
    struct.pack_into("d", buf, 8, float(len(gaps)))
    struct.pack_into("d", buf, 0, 100.0)  # heartbeat
    path.write_bytes(bytes(buf))
    health = hw.pauses_over_watchdog(bytes(buf), 0.0, 100.0)
    assert health["pauses_over_watchdog"] == 3 and health["longest_pause_ms"] == 50.0
    view = WitnessView(str(path))
    try:
        annotate = host_verdict(view)
        for (a, b), listed in zip([g for g in gaps if g[1] - g[0] > 0.02],
                                  health["recent_pauses"], strict=True):  # fmt: skip
            assert listed["pause_ms"] == pytest.approx((b - a) * 1e3, abs=0.1)
            for stall in ((a - 0.002, b + 0.002), (a - 0.100, b + 0.040)):  # short, long
                data = annotate("fault", {"code": "missed_ticks", "message": "missed ticks",
                                          "stall_monotonic_s": list(stall)})  # fmt: skip
                assert data["host_pause_ms"] == pytest.approx(listed["pause_ms"], abs=0.1)
                assert (
                    f"computer itself {'stalled' if stall[1] - stall[0] < 0.1 else 'paused'}"
                    f" for {listed['pause_ms']:.0f} ms" in data["message"]
                ), data
        own = annotate("fault", {"code": "missed_ticks", "message": "m",
                                 "stall_monotonic_s": [50.0, 50.06]})  # fmt: skip
        assert "the stall was this session's" in own["message"] and own["host_pause_ms"] == 0.0
    finally:
        view.close()


@needs_fifo
def test_the_witness_records_its_own_suspension_and_nothing_else() -> None:
    witness = HostWitness()
    path = witness.start()
    assert path is not None and Path(path).exists()
    view = WitnessView(path)
    try:
        _wait_heartbeat(view)
        # Nothing suspended: the witness reports no pause longer than an independent observer
        # (this thread, sleeping 1 ms at a time) saw in the same window — this VM itself has
        # 5–10 ms hiccups now and then, which both then see.
        quiet_from = prev = time.monotonic()
        seen_gap_s = 0.0
        while prev - quiet_from < 0.3:
            time.sleep(0.001)
            now = time.monotonic()
            seen_gap_s, prev = max(seen_gap_s, now - prev), now
        quiet = view.host_pause_s(quiet_from, prev)
        assert quiet is not None and quiet < max(seen_gap_s, GAP_THRESHOLD_S) + 0.002, (
            quiet,
            seen_gap_s,
        )
        start, end = _suspend([witness._process.pid], 0.08)
        pause = view.host_pause_s(start, end, wait_s=1.0)
        assert pause is not None and 0.06 <= pause <= (end - start) + 0.002
    finally:
        view.close()
        witness.close()
    assert not Path(path).exists()  # the server removes its file


def test_without_real_time_there_is_no_witness(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EXO_REALTIME", "off")
    witness = HostWitness()
    assert witness.start() is None
    witness.close()


def _missed(sink: Sink) -> dict[str, Any]:
    faults = [d for _, kind, _, d in sink.events if kind == "fault"]
    missed = [d for d in faults if d.get("code") == "missed_ticks"]
    assert missed, faults
    return missed[0]


@needs_fifo
def test_a_paused_host_is_named_in_the_e_stop(tmp_path: Path) -> None:
    """The witness and the session's worker frozen together for 80 ms: the watchdog's e-stop
    says the computer itself stalled, over the interval of the freeze. (The loop stalling
    alone while the host runs on: test_runner_pacing's stalled product loop.)"""
    runner = ProcessSessionRunner()
    sink = Sink()
    runner.start(suspended_gait_spec(tmp_path, 3.0), sink)
    try:
        sub = runner.subscribe(1)
        assert sub.get(30.0) is not None  # the session is ticking
        time.sleep(0.3)
        info = runner.session_info(1)
        pids = [runner._witness._process.pid, int(info["pid"])]
        start, end = _suspend(pids, 0.08)
        assert runner.wait(1, 90)
    finally:
        runner.shutdown(timeout_s=5)
    fault = _missed(sink)
    assert fault["host_pause_ms"] >= 60.0
    assert "the computer itself stalled for" in fault["message"]
    stall_start, stall_end = fault["stall_monotonic_s"]
    assert stall_start <= start + 0.005 and stall_end >= end - 0.005
    assert sink.finished[1][0] == "estopped"


def test_health_without_a_runner_has_no_host_figures(api: Any) -> None:
    r = api.client.get("/api/v1/health")
    assert r.status_code == 200 and r.json()["host"] is None and r.json()["runner"] is False


@needs_fifo
def test_health_reports_the_machines_own_pauses(make_api: Any) -> None:
    """GET /health for a clinic's monitoring: the witness's pauses past the 20 ms watchdog in
    the last hour. Before the first session there is no witness; a SIGSTOP of it for 80 ms
    (the machine pausing) is counted, a 10 ms one is not."""
    api = make_api(start_runner=True)
    host = api.client.get("/api/v1/health").json()["host"]
    assert host == {"witness": False, "window_s": 0.0, "pauses_over_watchdog": 0,
                    "longest_pause_ms": None, "recent_pauses": []}  # fmt: skip
    witness = api.app.state.runner._witness
    view = WitnessView(witness.start())  # what the first session does
    try:
        _wait_heartbeat(view)
        start, end = _suspend([witness._process.pid], 0.010)
        assert view.host_pause_s(start, end, wait_s=1.0) is not None
        host = api.client.get("/api/v1/health").json()["host"]
        assert host["witness"] is True and host["pauses_over_watchdog"] == 0, host
        start, end = _suspend([witness._process.pid], 0.08)
        view.host_pause_s(start, end, wait_s=1.0)  # the witness has caught up
        host = api.client.get("/api/v1/health").json()["host"]
    finally:
        view.close()
    assert host["pauses_over_watchdog"] == 1 and 60.0 <= host["longest_pause_ms"] <= 100.0, host
    (pause,) = host["recent_pauses"]
    assert pause["pause_ms"] == host["longest_pause_ms"]
    assert abs(pause["ended_unix_s"] - time.time()) < 60.0
    assert 0.0 < host["window_s"] <= 3600.0
