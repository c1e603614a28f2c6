"""The CANopen driver against emulated CiA 402 drives whose motors are the MuJoCo simulation.

Everything here crosses python-can's virtual bus through the canopen stack: SDO start-up checks,
PDO cycles, heartbeats, EMCY. Faults are injected into the emulated drives and the driver must
safe-stop every joint, record the fault and refuse to move again until an explicit reset.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from hardware.canopen import DriveConfigError, State402
from hardware.canopen import od as odx
from hardware.canopen.emulated import EmulatedCanopenExo
from hardware.canopen.emulator import EMCY_FOLLOWING_ERROR, EMCY_OVER_CURRENT

PATIENT = {"height_m": 1.70, "mass_kg": 70.0}


def _make(device: str = "treadmill-3dof", **kw: object) -> EmulatedCanopenExo:
    return EmulatedCanopenExo(device=device, patient=PATIENT, scenario="suspended", **kw)  # type: ignore[arg-type]


@pytest.fixture
def exo() -> Iterator[EmulatedCanopenExo]:
    e = _make()
    e.start()
    try:
        yield e
    finally:
        e.close()


def _ticks(exo: EmulatedCanopenExo, n: int, torque_nm: np.ndarray | None = None) -> None:
    cmd = np.zeros(len(exo.actuated_joint_names)) if torque_nm is None else torque_nm
    for _ in range(n):
        exo.read()
        exo.command(cmd)
        exo.advance()


def _all_states(exo: EmulatedCanopenExo) -> set[State402]:
    return {exo.emulator.drive_state(d.spec.node_id) for d in exo.emulator.drives}


def test_start_up_configures_every_drive_over_sdo(exo: EmulatedCanopenExo) -> None:
    assert len(exo.actuated_joint_names) == 6
    assert _all_states(exo) == {State402.OPERATION_ENABLED}
    cfg = exo.config
    for node in exo.driver._nodes:
        sdo = node.sdo
        assert sdo.get(odx.MODES_DISPLAY) == odx.MODE_CST
        assert sdo.get(odx.PRODUCER_HEARTBEAT) == cfg.heartbeat_ms
        assert sdo.get(odx.CONSUMER_HEARTBEAT, 1) >> 16 == cfg.master_node_id
        # TPDO1: statusword, torque actual, torque sensor; TPDO2: position, velocity.
        assert sdo.get(0x1A00, 0) == 3
        assert [sdo.get(0x1A00, i) >> 16 for i in (1, 2, 3)] == [
            odx.STATUSWORD,
            odx.TORQUE_ACTUAL,
            odx.JOINT_TORQUE_SENSOR,
        ]
        assert [sdo.get(0x1A01, i) >> 16 for i in (1, 2)] == [
            odx.POSITION_ACTUAL,
            odx.VELOCITY_ACTUAL,
        ]
        assert sdo.get(0x1800, 2) == 1  # synchronous
        # The torque limit written to the drive is the profile's peak torque.
        spec = node.spec
        limit_nm = sdo.get(odx.MAX_TORQUE) * spec.joint_nm_per_permille
        assert limit_nm == pytest.approx(spec.peak_torque_nm, abs=spec.joint_nm_per_permille)


def test_torque_and_angles_cross_the_bus_in_si_units(exo: EmulatedCanopenExo) -> None:
    n = len(exo.actuated_joint_names)
    cmd = np.linspace(-3.0, 3.0, n)
    _ticks(exo, 200, cmd)
    # A cycle whose PDOs miss the wait (a loaded CI host) leaves last cycle's values: compare
    # on a cycle that arrived whole.
    for _ in range(20):
        if all(n.got_tpdo1 and n.got_tpdo2 for n in exo.driver._nodes):
            break
        _ticks(exo, 1, cmd)
    assert exo.driver.faulted is None, exo.driver.faulted
    over_can = exo.driver.read()
    direct = exo.sim.read()
    idx = [direct.joint_names.index(j) for j in exo.actuated_joint_names]
    specs = exo.driver.specs
    step_nm = np.array([s.joint_nm_per_permille for s in specs])
    rad_inc = np.array([s.rad_per_increment for s in specs])
    # The simulation applied what was commanded (to one per mille of rated torque) ...
    np.testing.assert_array_less(np.abs(direct.tau_nm[idx] - cmd), step_nm * 0.51 + 1e-12)
    # ... and the driver reports it, and the joint angles, to one count.
    np.testing.assert_array_less(np.abs(over_can.tau_nm - cmd), step_nm * 0.51 + 1e-12)
    np.testing.assert_array_less(np.abs(over_can.q_rad - direct.q_rad[idx]), rad_inc * 0.51 + 1e-12)
    assert np.abs(direct.q_rad[idx]).max() > 1e-3  # the torques did move the legs


def test_heartbeat_loss_stops_every_joint_within_two_periods_plus_a_tick(
    exo: EmulatedCanopenExo,
) -> None:
    _ticks(exo, 50)
    period_s = exo.config.heartbeat_ms / 1000.0
    exo.emulator.stop_heartbeat(2)
    stopped_at = time.monotonic()
    tick_end = stopped_at
    while exo.driver.faulted is None and time.monotonic() - stopped_at < 1.0:
        _ticks(exo, 1)
        tick_end = time.monotonic()
    assert exo.driver.faulted is not None
    assert exo.driver.faulted.joint == exo.actuated_joint_names[1]
    assert tick_end - stopped_at <= 2 * period_s + exo.dt_s + 0.005  # + one tick's own duration
    events = [f for f in exo.driver.fault_log if f.joint == exo.actuated_joint_names[1]]
    assert events and events[0].code in {"heartbeat_lost", "pdo_timeout"}
    _ticks(exo, 20)
    live = [d for d in exo.emulator.drives if d.spec.node_id != 2]
    assert {exo.emulator.drive_state(d.spec.node_id) for d in live} == {State402.QUICK_STOP_ACTIVE}
    # Heartbeat-lost is recorded too once its timeout passes.
    _ticks(exo, 40)
    assert any(f.code == "heartbeat_lost" for f in exo.driver.fault_log)


@pytest.mark.parametrize(
    ("emcy_code", "fault_code"),
    [(EMCY_OVER_CURRENT, "over_current"), (EMCY_FOLLOWING_ERROR, "following_error")],
)
def test_emcy_faults_stop_and_are_recorded(
    exo: EmulatedCanopenExo, emcy_code: int, fault_code: str
) -> None:
    _ticks(exo, 20)
    exo.emulator.send_emcy(3, emcy_code)
    deadline = time.monotonic() + 0.5
    while exo.driver.faulted is None and time.monotonic() < deadline:
        _ticks(exo, 1)
    assert exo.driver.faulted is not None
    assert exo.driver.faulted.code == fault_code
    assert exo.driver.faulted.joint == exo.actuated_joint_names[2]
    _ticks(exo, 10)
    assert exo.emulator.drive_state(3) is State402.FAULT
    others = {exo.emulator.drive_state(d.spec.node_id) for d in exo.emulator.drives} - {
        State402.FAULT
    }
    assert others == {State402.QUICK_STOP_ACTIVE}


def test_nan_from_a_drive_stops(exo: EmulatedCanopenExo) -> None:
    _ticks(exo, 20)
    exo.emulator.inject_nan(4)
    _ticks(exo, 3)
    assert exo.driver.faulted is not None
    assert exo.driver.faulted.code == "nan_state"
    _ticks(exo, 10)
    assert _all_states(exo) == {State402.QUICK_STOP_ACTIVE}


def test_bus_off_stops_the_drives_by_their_own_heartbeat_watch(exo: EmulatedCanopenExo) -> None:
    _ticks(exo, 20)
    exo.bus.go_bus_off()  # the controller goes bus-off: nothing is sent or received
    _ticks(exo, 1)
    assert exo.driver.faulted is not None
    assert exo.driver.faulted.code == "bus_off"
    # The drives consume the master's heartbeat: they fault and switch their motors off.
    deadline = time.monotonic() + 1.0
    while _all_states(exo) != {State402.FAULT} and time.monotonic() < deadline:
        time.sleep(0.005)
    assert _all_states(exo) == {State402.FAULT}


def test_estop_quick_stops_every_drive_holds_and_needs_a_reset(exo: EmulatedCanopenExo) -> None:
    peak_nm = np.array([s.peak_torque_nm for s in exo.driver.specs])
    push = 0.3 * peak_nm * np.array([1.0, -1.0, 1.0, 1.0, -1.0, 1.0])
    _ticks(exo, 150, push)
    assert exo.driver.faulted is None, exo.driver.faulted
    assert np.abs(exo.sim.read().qd_rad_s).max() > 0.05  # the legs are moving
    exo.estop()
    _ticks(exo, 5, push)
    assert _all_states(exo) == {State402.QUICK_STOP_ACTIVE}
    _ticks(exo, 400, push)  # commands after the e-stop are ignored
    speeds = [np.abs(exo.sim.read().qd_rad_s).max()]
    for _ in range(100):
        _ticks(exo, 1, push)
        speeds.append(np.abs(exo.sim.read().qd_rad_s).max())
    assert max(speeds) < 0.01  # at rest and held there
    assert np.abs(exo.driver.read().tau_nm - push).min() > 0.5  # the push is not applied
    exo.reset()
    assert _all_states(exo) == {State402.OPERATION_ENABLED}
    _ticks(exo, 100, push)
    assert exo.driver.faulted is None, exo.driver.fault_log[-3:]
    assert np.abs(exo.driver.read().tau_nm - push).max() < 0.1  # torque flows again


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"supported_modes": {1: 1 << 7}}, "cyclic synchronous torque"),
        ({"report_gear": {2: 100.0}}, "gear ratio"),
        ({"report_encoder": {3: 2048}}, "encoder resolution"),
    ],
)
def test_wrong_mode_or_units_refuse_to_start(options: dict[str, object], message: str) -> None:
    e = _make(emulator_options=options)
    with pytest.raises(DriveConfigError, match=message):
        e.start()
    e.bus.shutdown()
    e.emulator.close()
    e.sim.close()


def test_context_manager_leaves_drives_safe_on_exception() -> None:
    e = _make("hemiplegic-2dof")
    with pytest.raises(RuntimeError, match="therapist"), e:
        _ticks(e, 20, np.full(len(e.actuated_joint_names), 2.0))
        raise RuntimeError("therapist pulled the plug")
    assert _all_states(e) == {State402.QUICK_STOP_ACTIVE}


def test_build_exo_reads_can_settings_and_checks_node_ids(monkeypatch: pytest.MonkeyPatch) -> None:
    from hardware.canopen import CanopenExo, build_exo

    monkeypatch.setenv("EXO_CAN_INTERFACE", "virtual")
    monkeypatch.setenv("EXO_CAN_CHANNEL", "exo-settings-test")
    monkeypatch.setenv("EXO_CAN_NODE_IDS", "11,12,13,14,15,16")
    dev = build_exo("treadmill-3dof", patient=PATIENT)
    assert isinstance(dev, CanopenExo)
    assert [s.node_id for s in dev.specs] == [11, 12, 13, 14, 15, 16]
    assert dev.config.channel == "exo-settings-test"
    # The hemiplegic device drives only the affected leg: two nodes.
    monkeypatch.setenv("EXO_CAN_NODE_IDS", "3,4")
    dev = build_exo("hemiplegic-2dof", patient={**PATIENT, "affected_side": "left"})
    assert isinstance(dev, CanopenExo)
    assert dev.joint_names == ("left_hip_flexion", "left_knee_flexion")
    monkeypatch.setenv("EXO_CAN_NODE_IDS", "1,2,3")
    with pytest.raises(ValueError, match="EXO_CAN_NODE_IDS lists 3 nodes"):
        build_exo("treadmill-3dof", patient=PATIENT)
    monkeypatch.setenv("EXO_CAN_NODE_IDS", "1,200")
    with pytest.raises(ValueError, match="not a node id"):
        build_exo("treadmill-3dof", patient=PATIENT)


def test_emulated_backend_exposes_all_measured_joints() -> None:
    from hardware.canopen import build_exo

    dev = build_exo("hemiplegic-2dof", patient={**PATIENT, "affected_side": "right"}, emulated=True)
    assert isinstance(dev, EmulatedCanopenExo)
    # The healthy leg is measured (mirror source) but has no drive.
    assert dev.joint_names == dev.sim.joint_names
    assert dev.actuated_joint_names == ("right_hip_flexion", "right_knee_flexion")
    with dev:
        _ticks(dev, 10)
        state = dev.read()
    assert state.q_rad.shape == (len(dev.joint_names),)
    assert state.plantar_n.shape[0] == 2


def test_passive_gait_through_emulated_drives_tracks_as_the_direct_simulation() -> None:
    """The same plan on MuJoCo directly and through the CANopen driver + emulated drives."""
    from backend.services.headless import make_device, run_plan
    from therapy.plan import SessionPlan

    spec = SessionPlan(
        device="treadmill-3dof",
        mode="passive",
        trajectory="gait",
        duration_s=3.0,
        scenario="suspended",
        friction=True,
        patient={**PATIENT, "affected_side": "right"},
    )
    _, direct, _ = run_plan(spec, device=make_device(spec, "sim"))
    _, over_can, result = run_plan(spec, device=make_device(spec, "canopen-emulated"))
    assert result.status == "completed", result.events
    rms_direct = {
        j: v["tracking_rms_deg"] for j, v in direct["joints"].items() if "tracking_rms_deg" in v
    }
    rms_can = {
        j: v["tracking_rms_deg"] for j, v in over_can["joints"].items() if "tracking_rms_deg" in v
    }
    assert set(rms_can) == set(rms_direct) and len(rms_can) == 6
    for joint, err in rms_direct.items():
        # Per-mille torque resolution and one-count encoders change tracking by a sliver.
        assert abs(rms_can[joint] - err) <= 0.05 * err + 0.05, (joint, err, rms_can[joint])
    print(
        "tracking rms deg, direct vs CANopen:",
        {j: (round(rms_direct[j], 4), round(rms_can[j], 4)) for j in rms_direct},
    )
