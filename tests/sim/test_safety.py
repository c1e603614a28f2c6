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


#: The load a standing foot put on its pronation in the treadmill e-stop (GRF on the lateral
#: forefoot: −0.3 → −7.6 N·m while the hold kept it; tests/sim/test_belt.py).
PRONATION_LOAD_NM = 10.0


def test_category_1_hold_is_stiff_on_a_loaded_small_joint() -> None:
    """After a category-1 stop (suspended full-7dof, passive gait, e-stop at 1 s) the hold is at
    least as stiff as the drive's peak torque per ``hold_yield_rad`` (therapy.safety), not
    only m_diag·wn² (weak on small-inertia joints): a 10 N·m torque about the left ankle pronation
    axis, applied to the foot at 2 s, deflects it by ≤ 1.25 × 10 N·m × hold_yield / peak
    (measured 0.29° = 10 N·m / 2000 N·m/rad; the inertia-scaled hold alone, m_diag·wn² ≈ 165
    N·m/rad, gave 2.8°, still creeping at 0.027 rad/s half a second later) and
    it is at rest (< 0.01 rad/s) again within 0.3 s."""
    import mujoco

    from backend.services.device_factory import make_session_device
    from backend.services.headless import normalise_plan
    from therapy.devices import load_device
    from therapy.engine import SessionEngine, run_headless
    from therapy.loop import build_kernel

    spec = normalise_plan(
        {
            "device": "full-7dof",
            "scenario": "suspended",
            "mode": "passive",
            "trajectory": "gait",
            "duration_s": 10.0,
            "patient": {"height_m": 1.70, "mass_kg": 70.0},
            "seed": 0,
            "parameters": {"estop_at_s": 1.0, "stop_time_s": 1.0},
        }
    )
    exo = make_session_device(spec)
    kernel = build_kernel(
        spec,
        load_device(spec.device),
        joint_names=exo.joint_names,
        actuated_joint_names=exo.actuated_joint_names,
    )
    cfg = kernel.supervisor.config
    act = cfg.joint_names.index("left_ankle_pronation")
    j = exo.joint_names.index("left_ankle_pronation")
    jid = mujoco.mj_name2id(exo.model, mujoco.mjtObj.mjOBJ_JOINT, "left_ankle_pronation")
    foot = int(exo.model.jnt_bodyid[jid])
    seen: list[tuple[float, float, float]] = []

    def on_rows(_rows: np.ndarray) -> None:  # after each stretch of ≤ 10 ticks
        if exo.t_s >= 2.0:  # the load: a pure torque about the joint's axis, on the foot
            exo.data.xfrc_applied[foot, 3:] = PRONATION_LOAD_NM * exo.data.xaxis[jid]
        s = exo.read()
        seen.append((exo.t_s, float(s.q_rad[j]), float(np.abs(s.qd_rad_s).max())))

    res = run_headless(SessionEngine(kernel, exo), on_rows=on_rows, chunk_rows=10)
    assert res.status == "estopped"
    t, q, speed = (np.array(c) for c in zip(*seen, strict=True))
    held = q[(t > 1.8) & (t < 2.0)]
    assert np.ptp(held) < 1e-4  # at rest before the load
    loaded = q[(t > 2.3) & (t < 2.6)]
    yield_rad = 1.25 * PRONATION_LOAD_NM * cfg.hold_yield_rad / cfg.tau_limit_nm[act]
    assert np.abs(loaded - held.mean()).max() < yield_rad
    assert speed[t > 2.3].max() < 0.01
