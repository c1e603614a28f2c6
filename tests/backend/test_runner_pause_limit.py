"""The session engine as the worker steps it (`therapy.engine.SessionEngine`): a pause
past `therapy.loop.MAX_PAUSED_S` ends the session as a stop, recorded as an ``auto_stop`` event
that re-simulation does not re-apply as a command (its kernel makes the same stop itself)."""

from __future__ import annotations

import pytest

import therapy.loop
from backend.services.device_factory import make_session_device
from backend.services.simulations import command_schedule, run_as_the_runner_did
from therapy.engine import compile_session
from therapy.plan import SessionPlan

PLAN = {
    "device": "treadmill-3dof", "scenario": "suspended", "mode": "passive",
    "trajectory": "gait", "speed": "Slow", "duration_s": 6.0, "seed": 1,
    "patient": {"height_m": 1.7, "mass_kg": 70.0, "affected_side": "left"},
}  # fmt: skip
PAUSE_TICK = 2000


def test_a_long_pause_stops_the_runner_session_and_is_recorded(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(therapy.loop, "MAX_PAUSED_S", 1.0)
    spec = SessionPlan.from_dict(dict(PLAN))
    loop = compile_session(spec, make_session_device(spec))
    loop.start()
    events: list[dict[str, object]] = [{"kind": "start", "t_s": None, "data": {}}]
    k = 0
    try:
        while not loop.finished and k < 20_000:
            if k == PAUSE_TICK:
                loop.pause()
                events.append({"kind": "pause", "t_s": k * 1e-3, "data": {"tick": k}})
            loop.step(0.0)
            for kind, t_s, data in loop.pop_events():
                events.append({"kind": kind, "t_s": t_s, "data": data})
            k += 1
    finally:
        loop.device.close()
    assert loop.finished and loop.outcome == "stopped", loop.outcome
    auto = [e for e in events if e["kind"] == "auto_stop"]
    assert len(auto) == 1 and auto[0]["data"] == {"reason": "pause_limit"}
    t_auto = float(auto[0]["t_s"])  # type: ignore[arg-type]
    # 1 s of therapy time lost: the pause's 0.5 s min-jerk ramp loses half of it, then 1:1
    assert t_auto == pytest.approx(PAUSE_TICK * 1e-3 + 0.25 + 1.0, abs=2e-3)
    assert k * 1e-3 < spec.duration_s + 1.0  # ended on the slow-down, not at the extended end
    # re-simulation: only the therapist's pause is a command; the stop is made again
    commands, unplaced = command_schedule(events)
    assert [(c.tick, c.kind) for c in commands] == [(PAUSE_TICK, "pause")] and not unplaced
    columns, _report, _outcomes = run_as_the_runner_did(dict(PLAN), commands)
    assert len(columns["t_s"]) == k
