"""Paper 003's NOD-H over its serial line: the driver against an emulated board on a pty whose
motors and potentiometers are the MuJoCo hemiplegic scenario."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hardware.nodh_serial import DcMotor, EmulatedBoard, NodhSerialExo, ProtocolError, StatusLine
from hardware.nodh_serial import protocol as p
from sim import SimulatedExo

PATIENT = {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "right"}
LSB_RAD = p.POT_SPAN_RAD / p.ADC_FULL_SCALE


def test_status_line_round_trip_and_corruption_is_detected() -> None:
    line = StatusLine(42, (0, 511, 1023, 7), p.FLAG_WATCHDOG).encode()
    assert StatusLine.decode(line) == StatusLine(42, (0, 511, 1023, 7), p.FLAG_WATCHDOG)
    assert line.endswith(b"\n") and b"*" in line
    flipped = line.replace(b"511", b"512")
    with pytest.raises(ProtocolError, match="checksum"):
        StatusLine.decode(flipped)
    with pytest.raises(ProtocolError, match="out of range"):
        StatusLine.decode(p.frame("S 1 0 0 0 2000 0"))


@given(st.floats(min_value=-2.5, max_value=2.5))
def test_potentiometer_quantisation_is_half_an_lsb(angle_rad: float) -> None:
    assert abs(p.rad_from_adc(p.adc_from_rad(angle_rad)) - angle_rad) <= LSB_RAD / 2 + 1e-12


@given(
    st.floats(min_value=-60.0, max_value=60.0),
    st.floats(min_value=-2.0, max_value=2.0),
)
def test_dc_motor_current_loop_model(torque_nm: float, speed_rad_s: float) -> None:
    motor = DcMotor()
    current_a = motor.current_for(torque_nm)
    assert motor.torque_nm(current_a) == pytest.approx(torque_nm, abs=1e-9)
    reached = motor.reachable_current_a(current_a, speed_rad_s)
    # The bridge never exceeds the supply: |R·i + back-EMF| ≤ V, and it never flips the sign
    # of what was asked beyond what back-EMF forces.
    volts = reached * motor.resistance_ohm + motor.kt_nm_per_a * motor.gear_ratio * speed_rad_s
    assert abs(volts) <= motor.supply_v + 1e-9
    if (
        abs(current_a * motor.resistance_ohm + motor.kt_nm_per_a * motor.gear_ratio * speed_rad_s)
        < motor.supply_v
    ):
        assert reached == pytest.approx(current_a)


@pytest.fixture
def rig() -> Iterator[tuple[NodhSerialExo, EmulatedBoard]]:
    sim = SimulatedExo("hemiplegic-2dof", patient=PATIENT, scenario="hemiplegic", seed=0)
    motors = (DcMotor(), DcMotor())
    board = EmulatedBoard(sim, motors, affected_side="right")
    board.start()
    # The emulated board shares this (busy) host: a tolerant answer time-out.
    exo = NodhSerialExo(
        board.port,
        affected_side="right",
        motors=motors,
        patient_mass_kg=70.0,
        reply_timeout_s=0.05,
        missed_replies_fault=5,
    )
    exo.start()
    try:
        yield exo, board
    finally:
        exo.close()
        board.close()
        sim.close()


def _ticks(exo: NodhSerialExo, n: int, torque_nm: np.ndarray | None = None) -> None:
    cmd = np.zeros(2) if torque_nm is None else torque_nm
    for _ in range(n):
        exo.read()
        exo.command(cmd)
        exo.advance()


def test_potentiometers_give_both_legs_and_the_mass_reaches_the_board(
    rig: tuple[NodhSerialExo, EmulatedBoard],
) -> None:
    exo, board = rig
    assert board.mass_kg == pytest.approx(70.0)
    assert exo.actuated_joint_names == ("right_hip_flexion", "right_knee_flexion")
    _ticks(exo, 300)
    over_serial = exo.read()
    direct = board.device.read()
    idx = [direct.joint_names.index(j) for j in exo.joint_names]
    np.testing.assert_array_less(np.abs(over_serial.q_rad - direct.q_rad[idx]), LSB_RAD)


def test_commanded_torque_reaches_the_motors(rig: tuple[NodhSerialExo, EmulatedBoard]) -> None:
    exo, board = rig
    cmd = np.array([6.0, -4.0])
    _ticks(exo, 300, cmd)
    assert exo.faulted is None, exo.faulted
    direct = board.device.read()
    idx = [direct.joint_names.index(j) for j in exo.actuated_joint_names]
    # 1 mA resolution of the current set-point: 7.5 mN·m at the joint.
    np.testing.assert_allclose(direct.tau_nm[idx], cmd, atol=0.01)


def test_estop_turns_the_bridges_off_until_reset(rig: tuple[NodhSerialExo, EmulatedBoard]) -> None:
    exo, board = rig
    exo.estop()
    assert board.flags & p.FLAG_ESTOP
    _ticks(exo, 50, np.array([20.0, 20.0]))
    direct = board.device.read()
    idx = [direct.joint_names.index(j) for j in exo.actuated_joint_names]
    assert np.all(direct.tau_nm[idx] == 0.0)
    exo.reset()
    assert not board.flags & p.FLAG_ESTOP
    _ticks(exo, 50, np.array([5.0, 5.0]))
    tau = board.device.read().tau_nm[idx]
    # Torque flows again (the fast-swinging knee may be capped by back-EMF at 24 V).
    assert tau[0] == pytest.approx(5.0, abs=0.01)
    assert tau[1] > 0.1


def test_host_silence_trips_the_board_watchdog_and_the_driver_latches(
    rig: tuple[NodhSerialExo, EmulatedBoard],
) -> None:
    exo, board = rig
    _ticks(exo, 10)
    time.sleep(p.WATCHDOG_S * 2)  # the host stalls
    assert board.flags & p.FLAG_WATCHDOG
    _ticks(exo, 1)
    assert exo.faulted is not None and exo.faulted.code == "board_watchdog"
    _ticks(exo, 20, np.array([20.0, 20.0]))
    direct = board.device.read()
    idx = [direct.joint_names.index(j) for j in exo.actuated_joint_names]
    assert np.all(direct.tau_nm[idx] == 0.0)


@pytest.mark.parametrize(
    ("fault", "code"), [("silent", "board_timeout"), ("corrupt", "protocol_error")]
)
def test_lost_or_corrupt_answers_stop(
    rig: tuple[NodhSerialExo, EmulatedBoard], fault: str, code: str
) -> None:
    exo, board = rig
    _ticks(exo, 10)
    if fault == "silent":
        board.silent = True
    else:
        board.corrupt_replies = True
    _ticks(exo, 6)
    assert exo.faulted is not None and exo.faulted.code == code
    assert board.flags & p.FLAG_ESTOP or board.silent  # E was sent (a silent board still obeys)


def test_over_current_is_reported_and_stops() -> None:
    sim = SimulatedExo("hemiplegic-2dof", patient=PATIENT, scenario="hemiplegic", seed=0)
    weak = (DcMotor(current_limit_a=2.0), DcMotor(current_limit_a=2.0))
    board = EmulatedBoard(sim, weak, affected_side="right")
    board.start()
    exo = NodhSerialExo(board.port, affected_side="right", motors=weak, reply_timeout_s=0.05)
    try:
        exo.start()
        _ticks(exo, 5, np.array([40.0, 0.0]))  # 40 N·m needs 5.3 A
        assert exo.faulted is not None and exo.faulted.code == "over_current"
        assert math.isfinite(exo.read().q_rad.sum())
    finally:
        exo.close()
        board.close()
        sim.close()


def test_a_session_runs_on_the_emulated_board_from_the_device_factory() -> None:
    """EXO_DEVICE=nodh-serial-emulated: a mirror-therapy session through the serial line
    completes, drives only the affected leg, and reads the healthy leg over the line."""
    from backend.services.device_factory import make_session_device
    from backend.services.headless import normalise_plan, run_plan

    spec = normalise_plan(
        {
            "device": "hemiplegic-2dof", "scenario": "hemiplegic", "mode": "mirror",
            "trajectory": "gait", "speed": "VerySlow", "duration_s": 1.5, "seed": 0,
            "patient": PATIENT,
        }
    )  # fmt: skip
    device = make_session_device(spec, "nodh-serial-emulated")
    assert device.actuated_joint_names == ("right_hip_flexion", "right_knee_flexion")
    cols, _report, res = run_plan(spec, device=device)
    assert res.status == "completed", (res.status, res.events[:3])
    for joint in ("left_hip_flexion", "left_knee_flexion"):
        assert np.all(cols[f"tau_device_nm.{joint}"] == 0.0)  # the healthy leg: measured only
    driven = np.abs(cols["tau_device_nm.right_hip_flexion"])
    assert driven.max() > 0.5
    # Angles arrive as 10-bit potentiometer counts: every sample is on the ADC grid.
    q = cols["q_rad.left_knee_flexion"]
    counts = (q / p.POT_SPAN_RAD + 0.5) * p.ADC_FULL_SCALE
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    assert np.ptp(q) > 5 * LSB_RAD  # the healthy knee moves and is seen moving


def test_a_slow_first_period_after_start_re_arms_the_board(
    rig: tuple[NodhSerialExo, EmulatedBoard],
) -> None:
    """A session plans between start() and its first period; the board's watchdog trips
    meanwhile (no current was set). The first period re-arms it instead of faulting."""
    exo, board = rig
    time.sleep(p.WATCHDOG_S * 2)
    assert board.flags & p.FLAG_WATCHDOG
    _ticks(exo, 20, np.array([3.0, 0.0]))
    assert exo.faulted is None, exo.faulted
    assert not board.flags & p.FLAG_WATCHDOG
    direct = board.device.read()
    idx = [direct.joint_names.index(j) for j in exo.actuated_joint_names]
    assert direct.tau_nm[idx][0] == pytest.approx(3.0, abs=0.01)
