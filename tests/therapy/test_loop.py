"""The loop: spec, pure tick, runner (headless and paced), commands, e-stop, watchdog, fuzzing."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.therapy.test_loop_plant import ChainPlant
from therapy.device import FOOT_NAMES, TAXEL_NAMES, DeviceState
from therapy.devices import load_device
from therapy.loop import (
    MODE_CODES,
    LoopRunner,
    SessionSpec,
    Telemetry,
    build_kernel,
    build_session_loop,
    control_tick,
    telemetry_columns,
)
from therapy.metrics import session_report
from therapy.safety import FAULT_CODES

sim = pytest.importorskip("sim")
PATIENT = {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "right"}


def _sim_kernel(device: str = "treadmill-3dof", **spec_kw: Any) -> tuple[Any, Any]:
    spec = SessionSpec(device=device, scenario="suspended", patient=PATIENT, **spec_kw)
    exo = sim.SimulatedExo(device, patient=PATIENT, scenario="suspended", seed=0, intent="none")
    k = build_kernel(
        spec,
        load_device(device),
        joint_names=exo.joint_names,
        actuated_joint_names=exo.actuated_joint_names,
    )
    return k, exo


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


def test_estop_category_1_brings_every_joint_to_rest_within_the_stop_time_and_holds() -> None:
    stop_time = 0.8
    k, exo = _sim_kernel(duration_s=8.0, parameters={"estop_at_s": 2.5, "stop_time_s": stop_time})
    res = LoopRunner(k, exo, paced=False).run()
    assert res.estop_requested_at_s is not None
    t_stop = res.estop_requested_at_s
    assert res.status == "estopped" and t_stop == pytest.approx(2.5, abs=2e-3)
    cols = res.telemetry.as_columns()
    t = cols["t_s"]
    after = t >= t_stop + stop_time
    speeds = np.max([np.abs(cols[f"qd_rad_s.{j}"]) for j in exo.joint_names], axis=0)
    assert speeds[(t > 2.0) & (t < 2.5)].max() > 0.5  # it was walking
    assert np.all(speeds[after] < 0.01)  # at rest within the stop time ...
    assert t[-1] - (t_stop + stop_time) > 2.0  # ... and held for the rest of the record
    assert np.all(cols["mode"][after] == MODE_CODES["estop"])
    assert np.all(cols["fault"][after] == FAULT_CODES["estop"])
    rep = session_report(cols, estop_at_s=res.estop_requested_at_s)
    assert rep["estop_stop_time_s"] is not None and rep["estop_stop_time_s"] <= stop_time
    assert [e.code for e in res.events] == ["estop"]
    # the exo is rigidly bound to the limb: the interaction torque is the patient's own
    for j in exo.joint_names:
        ti = cols[f"tau_interaction_nm.{j}"]
        assert np.all(np.isfinite(ti)) and np.array_equal(ti, cols[f"tau_patient_nm.{j}"])
    for j in exo.actuated_joint_names:
        assert isinstance(rep["joints"][j]["interaction_torque_rms_nm"], float)


def test_estop_category_0_turns_the_torque_off_at_once() -> None:
    k, exo = _sim_kernel(duration_s=5.0, parameters={"estop_at_s": 1.0, "estop_category": 0})
    res = LoopRunner(k, exo, paced=False).run()
    cols = res.telemetry.as_columns()
    assert res.status == "estopped" and exo.estopped
    last = {j: cols[f"tau_device_nm.{j}"][-1] for j in exo.actuated_joint_names}
    assert all(v == 0.0 for v in last.values())
    assert cols["t_s"][-1] == pytest.approx(1.0, abs=2e-3)


def test_commands_while_running_pause_resume_stop_and_set() -> None:
    k, exo = _sim_kernel(
        duration_s=30.0, mode="active-assist", parameters={"guidance_pct": 80.0, "adaptive": False}
    )
    runner = LoopRunner(k, exo, paced=False, block_rows=50)
    seen: list[float] = []

    def on_block(cols: tuple[str, ...], rows: np.ndarray, wall: np.ndarray) -> None:
        t = rows[-1, 0]
        seen.append(t)
        if abs(t - 2.0) < 0.025:
            runner.send("pause")
        if abs(t - 3.5) < 0.025:
            runner.send("resume")
            runner.send("set", guidance_pct=30.0)
        if abs(t - 4.0) < 0.025:
            with pytest.raises(ValueError, match="guidance_pct"):
                runner.send("set", guidance_pct=500.0)  # refused at once
            runner.send("set", phase_offset=0.5)  # valid value, wrong mode: refused in the loop
        if abs(t - 5.0) < 0.025:
            runner.send("stop")

    runner.on_block = on_block
    with pytest.raises(ValueError, match="guidance_pct"):
        runner.send("set", guidance_pct=float("nan"))
    with pytest.raises(ValueError, match="command"):
        runner.send("jump")
    res = runner.run()
    assert res.status == "stopped" and res.duration_s < 9.0
    cols = res.telemetry.as_columns()
    t = cols["t_s"]
    qd_ref = np.array([cols[f"qd_ref_rad_s.{j}"] for j in exo.actuated_joint_names])
    paused = (t > 2.8) & (t < 3.5)
    assert np.abs(qd_ref[:, paused]).max() < 1e-9  # the reference stood still while paused
    assert np.abs(np.diff(qd_ref, axis=1)).max() < 0.15  # and never jumped (gait: q̈ ≲ 100)
    g = cols["guidance_pct"]
    assert g[t < 2.0].max() == pytest.approx(80.0) and g[(t > 4.9) & (t < 5.0)].max() < 80.0
    assert np.abs(np.diff(g)).max() <= 20.0 * 1e-3 + 1e-9  # ramps at ≤ 20 %/s
    (err,) = runner.command_errors()
    assert "phase_offset" in err
    assert np.abs(qd_ref[:, -1]).max() < 1e-3  # stopped: blended to rest


def test_signal_makes_a_controlled_stop_and_restores_the_handler() -> None:
    k, exo = _sim_kernel(duration_s=60.0)
    before = signal.getsignal(signal.SIGINT)
    timer = threading.Timer(0.5, lambda: os.kill(os.getpid(), signal.SIGINT))
    timer.start()
    res = LoopRunner(k, exo, paced=True).run()
    timer.join()
    assert res.status == "estopped" and res.duration_s < 10.0
    assert signal.getsignal(signal.SIGINT) is before
    lat = res.telemetry.as_columns()["lateness_s"]
    assert np.all(np.isfinite(lat)) and np.all(lat >= 0.0)
    assert res.lateness_p99_s >= 0.0


def test_watchdog_nan_state_stops_with_torque_off() -> None:
    plant = ChainPlant("hemiplegic-2dof")
    plant.nan_at_s = 0.3
    spec = SessionSpec(device="hemiplegic-2dof", duration_s=3.0, trajectory="hold")
    k = build_kernel(
        spec,
        load_device("hemiplegic-2dof"),
        joint_names=plant.joint_names,
        actuated_joint_names=plant.actuated_joint_names,
    )
    res = LoopRunner(k, plant, paced=False).run()
    assert res.status == "estopped" and plant.estopped
    assert res.events[0].code == "nan_state" and res.events[0].t_s == pytest.approx(0.3, abs=2e-3)


@pytest.mark.parametrize(("code", "stops"), [("heartbeat_lost", True), ("torque_limit", False)])
def test_device_faults_are_recorded_and_stop_unless_informational(code: str, stops: bool) -> None:
    from therapy.device import FaultEvent

    plant = ChainPlant("hemiplegic-2dof")
    spec = SessionSpec(device="hemiplegic-2dof", duration_s=0.6, trajectory="hold")
    loop = build_session_loop(spec, plant)
    for i in range(300):
        if i == 100:
            plant.faults.append(FaultEvent(code, "from the drive", plant.t, "right_knee_flexion"))
        loop.step_row()
    kind, t_s, data = loop.pop_events()[0]
    assert kind == "device_fault" and data["code"] == code and t_s == pytest.approx(0.1, abs=2e-3)
    assert (not loop.kernel.supervisor.active) is stops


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
    spec = SessionSpec(device="treadmill-3dof", mode=mode, duration_s=1.0, controller="pid")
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


def test_session_spec_from_dict_json_and_the_backend_seam() -> None:
    spec = SessionSpec.from_dict(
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
    again = SessionSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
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
            SessionSpec.from_dict(bad)


def test_mode_change_mid_session_is_smooth() -> None:
    """passive → active-resist → passive while walking: the torque never steps faster than
    the torque-rate limit, and the new mode takes over (crossfade of 1 s)."""
    exo = sim.SimulatedExo("treadmill-3dof", patient=PATIENT, scenario="suspended", intent="none")
    loop = build_session_loop(
        {
            "device": "treadmill-3dof",
            "duration_s": 6.0,
            "patient": PATIENT,
            "scenario": "suspended",
        },
        exo,
    )
    cols = loop.columns
    act = [cols.index(f"tau_device_nm.{j}") for j in exo.actuated_joint_names]
    taus, modes = [], []
    for i in range(5000):
        if i == 2500:
            loop.set_parameters({"mode": "active-resist"})
        if i == 4000:
            loop.set_parameters({"mode": "passive"})
        row = loop.step_row()
        taus.append(row[act].copy())
        modes.append(row[3])
    tau = np.array(taus)
    rate = loop.kernel.supervisor.config.tau_rate_nm_s * 1e-3
    assert np.all(np.abs(np.diff(tau, axis=0)) <= rate + 1e-9)
    assert modes[2400] == MODE_CODES["passive"] and modes[3000] == MODE_CODES["active-resist"]
    assert modes[4500] == MODE_CODES["passive"] and loop.kernel.supervisor.active


def test_session_loop_steps_for_the_backend_worker(tmp_path: Path) -> None:
    exo = sim.SimulatedExo("treadmill-3dof", patient=PATIENT, scenario="suspended", intent="none")
    loop = build_session_loop(
        {
            "device": "treadmill-3dof",
            "duration_s": 0.5,
            "patient": PATIENT,
            "scenario": "suspended",
        },
        exo,
    )
    rec = loop.step()
    assert set(rec) == set(loop.columns) and rec["mode"] == "passive" and rec["fault"] == ""
    for _ in range(100):
        loop.step_row()
    loop.set_parameters({"mode": "active"})
    loop.step()
    loop.estop(category=0)
    assert exo.estopped
    rec = loop.step()
    assert rec["mode"] == "estop" and rec["fault"] == "estop"
    kinds = [e[0] for e in loop.pop_events()]
    assert "fault" in kinds and "mode_change" in kinds
    assert loop.finished and loop.outcome == "estopped"
