"""The kernel and the engine without MuJoCo: telemetry columns, the plan, the watchdog, device
faults and fuzzing the tick (on a rigid test plant or frozen states)."""

from __future__ import annotations

import contextlib
import json
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.therapy.test_loop_plant import ChainPlant
from therapy.device import FOOT_NAMES, TAXEL_NAMES, DeviceState
from therapy.devices import load_device
from therapy.engine import SessionEngine, compile_session, run_headless
from therapy.loop import build_kernel, control_tick
from therapy.plan import SessionPlan
from therapy.telemetry import Telemetry, telemetry_columns


def test_telemetry_columns_are_the_contract_ones() -> None:
    names = ("left_knee_flexion", "right_knee_flexion")
    cols = telemetry_columns(names)
    assert cols[:5] == ("t_s", "tick", "lateness_s", "mode", "fault")
    for group in (
        "q_rad",
        "qd_rad_s",
        "q_ref_rad",
        "qd_ref_rad_s",
        "tau_device_nm",
        "tau_patient_nm",
        "tau_interaction_nm",
    ):
        assert all(f"{group}.{j}" in cols for j in names)
    assert all(f"plantar_n.{f}.{t}" in cols for f in FOOT_NAMES for t in TAXEL_NAMES)
    assert {
        "grf_n.left",
        "grf_n.right",
        "cop_m.left.x",
        "cop_m.right.y",
        "harness_n",
        "guidance_pct",
    } <= set(cols)
    assert len(cols) == len(set(cols)) == 5 + 7 * 2 + 12 + 2 + 4 + 2


def test_watchdog_nan_state_stops_with_torque_off() -> None:
    plant = ChainPlant("hemiplegic-2dof")
    plant.nan_at_s = 0.3
    spec = SessionPlan(device="hemiplegic-2dof", duration_s=3.0, trajectory="hold")
    k = build_kernel(
        spec,
        load_device("hemiplegic-2dof"),
        joint_names=plant.joint_names,
        actuated_joint_names=plant.actuated_joint_names,
    )
    res = run_headless(SessionEngine(k, plant))
    assert res.status == "estopped" and plant.estopped
    assert res.events[0].code == "nan_state" and res.events[0].t_s == pytest.approx(0.3, abs=2e-3)


@pytest.mark.parametrize(("code", "stops"), [("heartbeat_lost", True), ("torque_limit", False)])
def test_device_faults_are_recorded_and_stop_unless_informational(code: str, stops: bool) -> None:
    from therapy.device import FaultEvent

    plant = ChainPlant("hemiplegic-2dof")
    spec = SessionPlan(device="hemiplegic-2dof", duration_s=0.6, trajectory="hold")
    engine = compile_session(spec, plant)
    engine.start()
    events: list[tuple[str, float | None, dict[str, Any]]] = []
    for i in range(300):
        if i == 100:
            plant.faults.append(FaultEvent(code, "from the drive", plant.t, "right_knee_flexion"))
        engine.step()
        events += engine.pop_events()
    # (pop_events gives the supervisor's faults before the device's)
    kind, t_s, data = next(e for e in events if e[0] == "device_fault")
    assert data["code"] == code and t_s == pytest.approx(0.1, abs=2e-3)
    assert (not engine.kernel.supervisor.active) is stops


class _Frozen:
    """A device that reports given states (no physics): for fuzzing the tick."""

    def __init__(self, names: tuple[str, ...], act: tuple[str, ...]) -> None:
        self.joint_names, self.actuated_joint_names = names, act
        self.dt_s = 1e-3

    def state(self, t: float, q: np.ndarray, qd: np.ndarray) -> DeviceState:
        return DeviceState(t, self.joint_names, q, qd, np.zeros(len(q)))


wild = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1e9, -1e9, 0.0, 3.0])
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    mode=st.sampled_from(["passive", "active", "active-assist", "active-resist"]),
    params=st.lists(
        st.tuples(
            st.sampled_from(
                [
                    "guidance_pct",
                    "resistance",
                    "stiffness_nm_per_rad",
                    "band_deg",
                    "phase_offset",
                    "bogus",
                ]
            ),
            wild,
        ),
        max_size=4,
    ),
    states=st.lists(
        st.lists(st.floats(-4.0, 4.0), min_size=12, max_size=12), min_size=1, max_size=8
    ),
    bad_ref=wild,
)
def test_fuzz_parameters_and_references_never_break_the_limits(
    mode: str, params: list[tuple[str, float]], states: list[list[float]], bad_ref: float
) -> None:
    profile = load_device("treadmill-3dof")
    names = profile.device_joint_names()
    act = profile.actuated_joint_names()
    spec = SessionPlan(device="treadmill-3dof", mode=mode, duration_s=1.0, controller="pid")
    # the supervisor under test, not the plan: feasibility off (a 1 s gait blends in too fast)
    k = build_kernel(
        spec, profile, joint_names=names, actuated_joint_names=act, check_feasibility=False
    )
    dev = _Frozen(names, act)
    cfg = k.supervisor.config
    tel = Telemetry(k.columns)
    for i in range(40):
        s = np.array(states[i % len(states)])
        if i == 20:  # a corrupt reference arrives
            k._bq[k._bi % k.block_ticks] = bad_ref
        for name, value in params:
            with contextlib.suppress(ValueError):
                k.set_parameter(name, value)
        cmd, _ = control_tick(k, dev.state(i * 1e-3, s[:6], s[6:]), 0.0, tel.next_row())
        assert np.all(np.isfinite(cmd)) and np.all(np.abs(cmd) <= cfg.tau_limit_nm + 1e-9)
    cols = tel.as_columns()
    for j, lo, hi in zip(act, cfg.rom_lo_rad, cfg.rom_hi_rad, strict=True):
        q_ref = cols[f"q_ref_rad.{j}"]
        assert np.all(np.isfinite(q_ref)) and np.all(q_ref >= lo) and np.all(q_ref <= hi)


def test_session_plan_from_dict_json_and_the_backend_seam() -> None:
    spec = SessionPlan.from_dict(
        {
            "session_id": 3,
            "device": "hemiplegic-2dof",
            "mode": "mirror",
            "trajectory": "gait",
            "parameters": {"phase_offset": 0.5},
            "duration_s": None,
            "strides": None,
            "patient": {"height_m": 1.6, "mass_kg": 60.0, "affected_side": "left", "rom_rad": {}},
            "telemetry_dir": "/tmp/x",
        }
    )
    assert spec.duration_s == 20.0 and spec.patient["affected_side"] == "left"
    again = SessionPlan.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert again == spec
    for bad, field in (
        ({"mode": "jog"}, "mode"),
        ({"duration_s": -1}, "duration_s"),
        ({"speed": "x"}, "speed"),
        ({"patient": {"height_m": 9}}, "height_m"),
        ({"colour": 1}, "colour"),
        ({"parameters": {"estop_at_s": "soon"}}, "estop_at_s"),
        ({"seed": 1.5}, "seed"),
    ):
        with pytest.raises(ValueError, match=field):
            SessionPlan.from_dict(bad)


class _Tremor(ChainPlant):
    """A limb that never quite settles: its knee's measured speed carries a 0.05 rad/s,
    2 Hz tremor on top of the physics."""

    def read(self) -> DeviceState:
        s = super().read()
        i = self.joint_names.index("right_knee_flexion")
        s.qd_rad_s[i] += 0.05 * np.sin(2 * np.pi * 2.0 * s.t_s)
        return s


def test_a_stopped_session_that_never_settles_ends_after_its_stop_and_hold() -> None:
    """After an e-stop the session holds until the joints rest plus the hold; a limb that
    never rests (a tremor) does not keep it running to its planned end: it ends the stop time
    plus the hold after the stop, e-stopped, the tremor still in its last second."""
    plant = _Tremor("treadmill-3dof")
    plan = SessionPlan(
        device="treadmill-3dof",
        scenario="suspended",
        speed="Slow",
        duration_s=30.0,
        parameters={"estop_at_s": 1.0},
    )
    run = run_headless(compile_session(plan, plant, check_feasibility=False))
    cols = run.telemetry.as_columns()
    assert run.status == "estopped"
    assert run.duration_s == pytest.approx(1.0 + 1.0 + 3.0, abs=0.01)  # stop + 1 s + 3 s hold
    t = cols["t_s"]
    knee = np.abs(cols["qd_rad_s.right_knee_flexion"][t > t[-1] - 1.0])
    assert knee.max() > 0.01  # it never came to rest: the bound, not the rest, ended it
