"""The worker's pacing: what the safety supervisor is told about late ticks.

The watchdog must still stop a loop that is really stalled (one gap of more than the
supervisor's 20 ms, or a schedule that drifts past ``MAX_DRIFT_S``), and must not fault a
session for a busy host's short hiccups that only add up on the schedule."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from backend.services import telemetry_store as store
from backend.services.host_witness import _fifo_allowed
from backend.services.runner import ProcessSessionRunner
from backend.services.session_loop import MAX_DRIFT_S, Pacer
from tests.backend.test_runner import Sink, spec
from tests.backend.test_runner_support import STALL_ENV

DT = 0.001
LIMIT_S = 0.02  # therapy.safety's max_lateness_s


def _run(starts: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """Feed tick start times (s after t0) to a Pacer: (schedule, watchdog) lateness."""
    pacer = Pacer(DT, 0.0)
    out = [pacer.start_tick(k, t) for k, t in enumerate(starts)]
    sched, watch = (np.array(x) for x in zip(*out, strict=True))
    return sched, watch


def _catch_up(starts: list[float], k0: int, n: int, cost_s: float = 0.0002) -> None:
    """Ticks k0..k0+n-1 run back to back (each ``cost_s``) until they are on time again."""
    for k in range(k0, k0 + n):
        starts.append(max(k * DT, starts[-1] + cost_s))


def test_on_time_ticks_are_not_late() -> None:
    sched, watch = _run([k * DT + 0.00005 for k in range(100)])
    assert np.allclose(sched, 0.00005) and np.all(watch <= sched + 1e-12)


def test_one_stall_longer_than_the_limit_is_seen_by_the_watchdog() -> None:
    starts = [k * DT for k in range(100)]
    starts.append(100 * DT + 0.025)  # tick 100 starts 25 ms late: the device went 26 ms stale
    _catch_up(starts, 101, 200)
    sched, watch = _run(starts)
    assert watch[100] == pytest.approx(0.025) and watch[100] > LIMIT_S
    assert sched[100] == pytest.approx(0.025)
    assert watch[101:].max() < 1e-3  # the catch-up ticks are late on the schedule only
    assert sched[101] > 0.02


def test_two_short_hiccups_add_up_on_the_schedule_but_not_for_the_watchdog() -> None:
    starts = [k * DT for k in range(100)]
    starts.append(100 * DT + 0.012)  # a 12 ms hiccup
    _catch_up(starts, 101, 3, cost_s=0.0009)  # slow catch-up (busy host) ...
    starts.append(starts[-1] + 0.013)  # ... and another 12 ms hiccup before it is back
    _catch_up(starts, 105, 300, cost_s=0.0009)
    sched, watch = _run(starts)
    assert sched.max() > LIMIT_S, "the schedule is more than 20 ms behind"
    assert watch.max() < LIMIT_S, "yet no gap was longer than the limit"
    assert sched[-1] == 0.0  # caught up


def test_a_loop_that_cannot_keep_1_khz_is_stopped_by_its_drift() -> None:
    starts = [k * 0.0011 for k in range(2600)]  # every tick 1.1 ms: 0.1 ms drift per tick
    sched, watch = _run(starts)
    assert watch[: int(MAX_DRIFT_S / 0.0001) - 5].max() < LIMIT_S
    assert sched[-1] > MAX_DRIFT_S and watch[-1] == sched[-1] > LIMIT_S


def test_reanchor_judges_the_next_tick_against_the_new_origin() -> None:
    pacer = Pacer(DT, 0.0)
    pacer.start_tick(0, 0.0)
    pacer.reanchor(0.5)  # tick 0 took long; the clock restarts after it
    sched, watch = pacer.start_tick(1, 0.5 + DT + 0.0001)
    assert sched == pytest.approx(0.0001) and watch == pytest.approx(0.0001)


def suspended_gait_spec(tmp_path: Path, duration_s: float) -> Any:
    """A product-loop session of treadmill-3dof's gait with the legs in the air (a passive
    normative gait on the loaded belt is refused at plan time)."""
    s: Any = spec(tmp_path, duration_s=duration_s)
    s.update(
        device="treadmill-3dof",
        trajectory="gait",
        parameters={"speed": "Free", "scenario": "suspended"},
    )
    return s


def test_a_stalled_product_loop_is_still_stopped_missed_ticks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """End to end: the product loop stalls 60 ms once → the supervisor faults missed_ticks and
    the session e-stops; telemetry shows the stall in ``lateness_s`` (the schedule)."""
    monkeypatch.setenv(STALL_ENV, "300:0.06")
    runner = ProcessSessionRunner(
        loop_factory="tests.backend.test_runner_support:make_stalling_loop"
    )
    sink = Sink()
    s = suspended_gait_spec(tmp_path, 2.0)
    runner.start(s, sink)
    try:
        assert runner.wait(1, 90)
    finally:
        runner.shutdown(timeout_s=5)
    faults = [d.get("code") for sid, kind, _, d in sink.events if kind == "fault"]
    assert "missed_ticks" in faults, faults
    # (on a loaded host a real stall may have e-stopped the loop before the injected one:
    # then that one is the fault; the supervisor reports the first and stops)
    missed = [
        d for _, kind, _, d in sink.events if kind == "fault" and d.get("code") == "missed_ticks"
    ]
    assert missed[0]["value"] > LIMIT_S and missed[0]["limit"] == pytest.approx(LIMIT_S)
    stall_start, stall_end = missed[0]["stall_monotonic_s"]
    assert stall_end - stall_start > LIMIT_S
    if _fifo_allowed():  # the host witness ran on meanwhile: the stall was the loop's own
        # (unless a real host pause came first on a busy VM: then the verdict says so)
        if missed[0]["host_pause_ms"] < 0.5 * (stall_end - stall_start) * 1e3:
            assert "the stall was this session's" in missed[0]["message"], missed[0]
        assert missed[0]["message"].startswith("tick ")  # the supervisor's words first
    from backend.services.runner import read_events

    assert missed[0] in [e["data"] for e in read_events(Path(s["telemetry_dir"]))]
    status, _, summary = sink.finished[1]
    assert status == "estopped"
    cols = store.read_columns(Path(s["telemetry_dir"]))
    assert cols["lateness_s"][301] >= 0.05  # the tick after the stall, against its slot
    assert summary["lateness_max_ms"] >= 50.0


def test_the_session_lateness_quantile_comes_from_the_whole_session() -> None:
    from backend.services.session_loop import LATENESS_HIST_BINS, _hist_quantile_ms

    hist = np.zeros(LATENESS_HIST_BINS + 1, np.int64)
    late = np.r_[np.full(980, 0.00005), np.full(20, 0.0031)]  # 2 % of ticks 3.1 ms late
    for x in late:
        hist[min(int(x * 1e5), LATENESS_HIST_BINS)] += 1
    assert _hist_quantile_ms(hist, 0.99, late.max()) == pytest.approx(
        np.percentile(late, 99) * 1e3, abs=0.011
    )
    hist[LATENESS_HIST_BINS] += 50  # ticks ≥ 100 ms late: the quantile is the maximum
    assert _hist_quantile_ms(hist, 0.99, 0.4) == pytest.approx(400.0)
