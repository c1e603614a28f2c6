"""A pause is not therapy time: a paused session ends that much later, on its own slow-down;
a pause longer than `therapy.loop.MAX_PAUSED_S` ends the session as the therapist's stop does."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import therapy.loop
from therapy.commands import Command
from therapy.devices import load_device
from therapy.engine import SessionEngine, run_headless
from therapy.loop import build_kernel
from therapy.plan import SessionPlan

sim = pytest.importorskip("sim")
PATIENT = {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "right"}
DURATION_S, PAUSE_AT_S, RESUME_AT_S = 8.0, 3.0, 5.5


def _run(pause_at_s: float | None, resume_at_s: float | None) -> tuple[Any, dict[str, Any]]:
    device = "treadmill-3dof"
    spec = SessionPlan(
        device=device, scenario="suspended", patient=PATIENT, duration_s=DURATION_S,
        mode="passive", trajectory="gait", speed="Slow",
    )  # fmt: skip
    exo = sim.SimulatedExo(device, patient=PATIENT, scenario="suspended", seed=0, intent="none")
    k = build_kernel(
        spec,
        load_device(device),
        joint_names=exo.joint_names,
        actuated_joint_names=exo.actuated_joint_names,
    )
    # the pause and the resume apply before the tick at their time (1 ms ticks from t = 0)
    commands = [
        Command(round(t_s / spec.dt_s), kind)
        for t_s, kind in ((pause_at_s, "pause"), (resume_at_s, "resume"))
        if t_s is not None
    ]
    res = run_headless(SessionEngine(k, exo), commands=commands)
    assert all(err is None for _cmd, err in res.command_outcomes), res.command_outcomes
    return res, res.telemetry.as_columns()


def _joint_speed(cols: dict[str, Any]) -> np.ndarray:
    return np.abs(np.stack([cols[c] for c in cols if c.startswith("qd_rad_s.")], axis=1)).max(1)


def _ref(cols: dict[str, Any]) -> np.ndarray:
    return np.stack([cols[c] for c in cols if c.startswith("q_ref_rad.")], axis=1)


def test_a_paused_session_ends_the_paused_time_later_at_rest() -> None:
    plain, cols0 = _run(None, None)
    paused, cols1 = _run(PAUSE_AT_S, RESUME_AT_S)
    assert plain.status == "completed" and paused.status == "completed", paused.status
    assert plain.duration_s == pytest.approx(DURATION_S, abs=2e-3)
    # the clock lost the pause and half of each 0.5 s min-jerk ramp: 2.5 s in all
    assert paused.duration_s == pytest.approx(DURATION_S + RESUME_AT_S - PAUSE_AT_S, abs=0.01)
    # both end on the trajectory's own end: the same pose and reference, legs at rest
    assert np.abs(_ref(cols1)[-1] - _ref(cols0)[-1]).max() < 1e-6
    assert _joint_speed(cols1)[-20:].max() < 0.05 and _joint_speed(cols0)[-20:].max() < 0.05
    # the reference ran the same therapy: equal samples of τ give equal references
    late0 = cols0["t_s"] > RESUME_AT_S + 1.0
    shift = int(round((RESUME_AT_S - PAUSE_AT_S) / 1e-3))
    ref0, ref1 = _ref(cols0), _ref(cols1)
    i0 = np.flatnonzero(late0)
    assert np.abs(ref1[i0 + shift] - ref0[i0]).max() < 1e-6


def test_a_pause_past_the_limit_ends_the_session_as_a_stop(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(therapy.loop, "MAX_PAUSED_S", 1.5)
    res, cols = _run(PAUSE_AT_S, None)  # never resumed
    assert res.status == "stopped", res.status
    # stopped after 1.5 s paused (the stop resumes the clock into the slow-down), well
    # before the 8 s plan would have ended, and at rest
    assert PAUSE_AT_S + 1.5 < res.duration_s < DURATION_S + 1.5 + 0.01
    assert _joint_speed(cols)[-20:].max() < 0.05
