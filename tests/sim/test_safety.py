"""Safe states: context manager on exception, e-stop, torque saturation, bad input."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import sim
from therapy.device import ExoDevice


def _exo(**kw: Any) -> sim.SimulatedExo:
    return sim.SimulatedExo("treadmill-3dof", scenario="suspended", intent="none", **kw)


def test_implements_the_protocol() -> None:
    assert isinstance(_exo(), ExoDevice)


def test_exit_on_exception_leaves_actuators_safe() -> None:
    exo = _exo()
    n = len(exo.actuated_joint_names)
    with pytest.raises(RuntimeError, match="controller bug"), exo:
        exo.command(np.full(n, 10.0))
        exo.advance()
        assert np.all(exo.data.ctrl[:n] != 0.0)  # the motors (the patient's servos follow)
        raise RuntimeError("controller bug")
    assert np.all(exo.data.ctrl[:n] == 0.0)
    # the closed device refuses to move: a command is ignored, advance raises
    exo.command(np.full(n, 10.0))
    assert np.all(exo.data.ctrl[:n] == 0.0)
    with pytest.raises(RuntimeError, match="closed"):
        exo.advance()


def test_estop_zeros_torque_until_restarted() -> None:
    exo = _exo()
    n = len(exo.actuated_joint_names)
    exo.start()
    exo.command(np.full(n, 20.0))
    exo.advance()
    assert np.allclose(exo.read().tau_nm, 20.0)
    exo.estop()
    exo.command(np.full(n, 20.0))
    exo.advance()
    assert np.all(exo.read().tau_nm == 0.0)
    exo.start()  # re-armed
    exo.command(np.full(n, 5.0))
    exo.advance()
    assert np.allclose(exo.read().tau_nm, 5.0)


def test_torque_saturates_at_peak_and_reports_it() -> None:
    exo = _exo()
    peak = exo.peak_torque_nm
    exo.command(2.0 * peak)
    exo.advance()
    state = exo.read()
    act = [exo.joint_names.index(a) for a in exo.actuated_joint_names]
    np.testing.assert_allclose(state.tau_nm[act], peak, rtol=1e-9)
    codes = {f.code for f in state.faults}
    assert codes == {"torque_limit"}
    assert {f.joint for f in state.faults} == set(exo.actuated_joint_names)
    # edge-triggered: holding the saturation does not flood the record
    exo.command(2.0 * peak)
    exo.advance()
    assert exo.read().faults == ()


def test_bad_commands_and_options_are_value_errors() -> None:
    exo = _exo()
    n = len(exo.actuated_joint_names)
    with pytest.raises(ValueError, match="shape"):
        exo.command(np.zeros(n + 1))
    with pytest.raises(ValueError, match="finite"):
        exo.command(np.full(n, np.nan))
    with pytest.raises(ValueError, match="scenario"):
        sim.SimulatedExo("treadmill-3dof", scenario="moon")
    with pytest.raises(ValueError, match="unknown device"):
        sim.SimulatedExo("no-such-device")
    with pytest.raises(ValueError, match="body_weight_support_pct"):
        sim.SimulatedExo("treadmill-3dof", body_weight_support_pct=130)
    with pytest.raises(ValueError, match="unknown option"):
        sim.SimulatedExo("treadmill-3dof", warp_drive=True)
    with pytest.raises(ValueError, match="dt_s"):
        sim.SimulatedExo("treadmill-3dof", dt_s=0.5)
    with pytest.raises(ValueError, match="height_m"):
        sim.SimulatedExo("treadmill-3dof", patient={"height_m": 9.0, "mass_kg": 70.0})
    with pytest.raises(ValueError, match="mass_kg"):
        sim.SimulatedExo("treadmill-3dof", patient={"height_m": 1.7})


def test_joint_limits_hold_against_the_motor() -> None:
    """The patient's range of motion is a hard stop in the model: the peak knee torque driving
    into hyperextension (and the hip into flexion) stops at the range, within 2 mrad."""
    exo = _exo(friction=False)
    exo.start()
    names = exo.actuated_joint_names
    tau = np.zeros(len(names))
    knee, hip = names.index("right_knee_flexion"), names.index("left_hip_flexion")
    tau[knee] = -exo.peak_torque_nm[knee]
    tau[hip] = exo.peak_torque_nm[hip]
    for _ in range(1500):
        exo.command(tau)
        exo.advance()
    q = exo.read().q_rad
    lo_knee = exo.spec.joints["right_knee_flexion"].range[0]
    hi_hip = exo.spec.joints["left_hip_flexion"].range[1]
    assert q[exo.joint_names.index("right_knee_flexion")] == pytest.approx(lo_knee, abs=2e-3)
    assert q[exo.joint_names.index("left_hip_flexion")] == pytest.approx(hi_hip, abs=2e-3)
