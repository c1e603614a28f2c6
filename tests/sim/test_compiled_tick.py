"""The compiled tick (`sim.compiled_tick`) against the Python tick it stands in for.

Same sessions twice — every tick through `control_tick`, and with the compiled stretches —
must agree to rounding (the computed-torque product sums in another order), take the same
path through faults and stops, and the compiled one must actually run most ticks. Loops
that step it differently (one tick a call, a stretch a call) must give identical bytes."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from backend.services.device_factory import make_session_device
from therapy.device import CompiledTickProvider
from therapy.devices import load_device
from therapy.engine import HeadlessRun, SessionEngine, compile_session, run_headless
from therapy.loop import build_kernel
from therapy.plan import SessionPlan
from therapy.safety import FAULT_CODES

pytest.importorskip("numba")

PATIENT = {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "right"}

#: (device, scenario parameters): the legs-free setting of paper 002, and the treadmill
#: defaults the product walks (VerySlow, belt-adapted gait)
SETUPS = [
    ("full-7dof", {"scenario": "suspended"}),
    ("treadmill-3dof", {"scenario": "treadmill", "speed": "VerySlow", "belt_adapted": True}),
    ("full-7dof", {"scenario": "treadmill", "speed": "VerySlow", "belt_adapted": True}),
    ("hemiplegic-2dof", {"scenario": "suspended"}),
]


def _plan(device: str, params: dict[str, Any], duration_s: float = 6.0) -> Any:
    return SessionPlan.from_record(
        {
            "device": device,
            "mode": "passive",
            "trajectory": "gait",
            "duration_s": duration_s,
            "patient": PATIENT,
            "parameters": dict(params),
        }
    )


def _kernel_and_device(spec: Any) -> tuple[Any, Any]:
    dev = make_session_device(spec, "sim")
    k = build_kernel(
        spec,
        load_device(spec.device),
        joint_names=dev.joint_names,
        actuated_joint_names=dev.actuated_joint_names,
    )
    return k, dev


def _run(
    device: str, params: dict[str, Any], *, compiled: bool, duration_s: float = 6.0
) -> tuple[HeadlessRun, SessionEngine, Any]:
    k, dev = _kernel_and_device(_plan(device, params, duration_s))
    engine = SessionEngine(k, dev, compiled=compiled)
    res = run_headless(engine)
    return res, engine, k


def _stepped(
    device: str,
    params: dict[str, Any],
    monkeypatch: pytest.MonkeyPatch,
    *,
    compiled: bool,
    between: Any,
    duration_s: float = 6.0,
) -> tuple[SessionEngine, np.ndarray]:
    """The session stepped one tick a call (the backend worker's way), ``between(loop)``
    after each tick."""
    with monkeypatch.context() as m:
        m.setenv("EXO_COMPILED_TICK", "1" if compiled else "0")
        loop = _therapy_loop(device, params, duration_s)
    rows = []
    while not loop.finished:
        rows.append(loop.step(0.0).copy())
        between(loop)
    return loop, np.array(rows)


def _columns(res: HeadlessRun) -> dict[str, np.ndarray]:
    return res.telemetry.as_columns()


def _group(cols: dict[str, np.ndarray], prefix: str) -> np.ndarray:
    return np.stack([v for name, v in cols.items() if name.startswith(prefix)], axis=1)


@pytest.mark.parametrize(
    ("device", "params"), SETUPS, ids=[f"{d}-{p['scenario']}" for d, p in SETUPS]
)
def test_compiled_session_equals_the_python_tick_to_rounding(
    device: str, params: dict[str, Any]
) -> None:
    py, _, _ = _run(device, params, compiled=False)
    fast, engine, _ = _run(device, params, compiled=True)
    assert fast.status == py.status == "completed"
    assert fast.ticks == py.ticks
    assert fast.events == py.events == []
    a, b = _columns(py), _columns(fast)
    assert list(a) == list(b)
    for name in a:  # the same columns written, the same left NaN
        assert np.array_equal(np.isnan(a[name]), np.isnan(b[name])), name
    for col in ("t_s", "tick", "mode", "fault", "lateness_s", "guidance_pct"):
        assert np.array_equal(a[col], b[col]), col
    # references come from the same blocks: exactly equal
    assert np.array_equal(_group(a, "q_ref_rad."), _group(b, "q_ref_rad."), equal_nan=True)
    # the state and torques: rounding only, grown over 6 s of contact (1e-8 rad is 6e-7°)
    assert np.max(np.abs(_group(a, "q_rad.") - _group(b, "q_rad."))) < 1e-8
    assert np.max(np.abs(_group(a, "qd_rad_s.") - _group(b, "qd_rad_s."))) < 1e-5
    assert np.max(np.abs(_group(a, "tau_device_nm.") - _group(b, "tau_device_nm."))) < 1e-5
    grf = _group(a, "grf_n.")  # contact forces: rounding relative to the body's weight
    assert np.max(np.abs(grf - _group(b, "grf_n."))) < 1e-5 + 1e-6 * np.max(np.abs(grf))
    # and most ticks ran compiled: all but the first of each 200-tick reference block, the
    # blend-in's first ticks and the finishing tick
    assert fast.ticks_compiled == engine.ticks_compiled
    assert fast.ticks_compiled > 0.9 * fast.ticks, (fast.ticks_compiled, fast.ticks)


def test_compiled_off_by_environment_or_by_the_engine(monkeypatch: pytest.MonkeyPatch) -> None:
    k, dev = _kernel_and_device(_plan("full-7dof", {"scenario": "suspended"}))
    assert isinstance(dev, CompiledTickProvider)
    assert dev.compiled_ticks(k) is not None
    assert SessionEngine(k, dev).fast is not None
    assert SessionEngine(k, dev, compiled=False).fast is None
    monkeypatch.setenv("EXO_COMPILED_TICK", "0")
    assert dev.compiled_ticks(k) is None
    assert SessionEngine(k, dev).fast is None


def test_uncovered_set_ups_run_in_python() -> None:
    """Sensor noise is drawn in Python, active-assist is not compiled: no compiled tick."""
    for device, params, mode in (
        ("full-7dof", {"scenario": "suspended", "sim": {"noise_q_rad": 1e-4}}, "passive"),
        ("full-7dof", {"scenario": "suspended"}, "active-assist"),
    ):
        spec = SessionPlan.from_record(
            {
                "device": device,
                "mode": mode,
                "trajectory": "gait",
                "duration_s": 2.0,
                "patient": PATIENT,
                "parameters": dict(params),
            }
        )
        k, dev = _kernel_and_device(spec)
        assert dev.compiled_ticks(k) is None, (device, params, mode)


def _therapy_loop(device: str, params: dict[str, Any], duration_s: float) -> SessionEngine:
    """The engine as the backend worker drives it: started, planned from the measured pose."""
    spec = _plan(device, params, duration_s)
    engine = compile_session(spec, make_session_device(spec, "sim"))
    engine.start()
    return engine


@pytest.mark.parametrize(("device", "params"), SETUPS[:2], ids=["full-7dof", "treadmill-3dof"])
def test_one_tick_calls_and_stretches_give_identical_bytes(
    device: str, params: dict[str, Any]
) -> None:
    """The backend worker steps one tick a call, re-simulation a stretch a call: the same
    ticks run compiled, so the telemetry is the same bytes."""
    one = _therapy_loop(device, params, 4.0)
    rows_one = []
    while not one.finished:
        rows_one.append(one.step(0.0).copy())
    many = _therapy_loop(device, params, 4.0)
    rows_many = []
    late = np.zeros(256)
    while not many.finished:
        buf = np.full((256, len(many.columns)), np.nan)
        done = many.step_many(buf, late)
        rows_many.extend(buf[:done].copy())
    a, b = np.array(rows_one), np.array(rows_many)
    assert a.shape == b.shape
    assert a.tobytes() == b.tobytes()
    assert one.outcome == many.outcome == "completed"
    assert many.fast is not None and many.ticks_compiled > 0.9 * len(a)


def _faults(loop: SessionEngine) -> list[tuple[str, Any, float]]:
    k = loop.kernel
    return [(e.code, e.joint, round(e.t_s, 6)) for e in [*k.events, *k.supervisor.events]]


def test_a_joint_pushed_past_its_hard_limit_stops_the_same_way(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A jolt between two compiled ticks (the knee placed past its hard limit): the next
    tick is the Python tick's, which stops with the same fault at the same time."""

    def jolt(loop: SessionEngine) -> None:
        dev = loop.device
        if abs(dev._t - 3.0) < 5e-4:
            j = list(dev.joint_names).index("right_knee_flexion")
            dev.data.qpos[dev._qadr[j]] = 3.0  # far past any knee's range

    setup = ("full-7dof", {"scenario": "suspended"})
    py, _ = _stepped(*setup, monkeypatch, compiled=False, between=jolt)
    fast, rows = _stepped(*setup, monkeypatch, compiled=True, between=jolt)
    assert fast.fast is not None and fast.ticks_compiled > 2500  # before the jolt
    assert py.fast is None
    for loop in (py, fast):
        assert loop.outcome == "estopped"
    assert _faults(py) == _faults(fast)
    assert _faults(fast)[0][:2] == ("joint_limit", "right_knee_flexion")
    assert rows[:, loop.columns.index("fault")].max() == FAULT_CODES["joint_limit"]


def test_a_nan_state_turns_the_torque_off_in_both_paths(monkeypatch: pytest.MonkeyPatch) -> None:
    def poison(loop: SessionEngine) -> None:
        dev = loop.device
        if abs(dev._t - 2.5) < 5e-4:
            dev.data.qvel[dev._dadr[0]] = np.nan

    setup = ("full-7dof", {"scenario": "suspended"})
    runs = [_stepped(*setup, monkeypatch, compiled=c, between=poison) for c in (False, True)]
    (py, py_rows), (fast, fast_rows) = runs
    assert fast.fast is not None and fast.ticks_compiled > 2000
    assert _faults(py) == _faults(fast)
    assert "nan_state" in {code for code, _, _ in _faults(fast)}
    for loop, rows in runs:
        assert loop.outcome == "estopped"
        tau = rows[:, [i for i, c in enumerate(loop.columns) if c.startswith("tau_device_nm.")]]
        assert np.all(np.isfinite(tau))
    # MuJoCo resets the diverged state: both stop the same way, to rounding
    assert py_rows.shape == fast_rows.shape
    assert np.allclose(py_rows, fast_rows, rtol=0.0, atol=1e-6, equal_nan=True)


def test_a_scheduled_estop_stops_every_joint_within_the_stop_time_in_both_paths() -> None:
    params = {"scenario": "suspended", "estop_at_s": 3.0}
    for compiled in (False, True):
        res, engine, k = _run("full-7dof", params, compiled=compiled, duration_s=8.0)
        assert res.status == "estopped"
        cols = _columns(res)
        t = cols["t_s"]
        qd = _group(cols, "qd_rad_s.")
        stop_s = k.supervisor.config.stop_time_s
        after = t >= 3.0 + stop_s
        assert after.any()
        assert np.max(np.abs(qd[after])) < 0.01, compiled
        if compiled:
            assert engine.ticks_compiled > 2000
