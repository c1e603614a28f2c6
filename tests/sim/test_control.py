"""Controllers: paper 002's computed-torque result in simulation, passive gait on every device,
and the control laws' own properties (saturation, anti-windup, two CTC paths agree)."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from therapy.control import (
    PID,
    ComputedTorque,
    ControlState,
    DoublePI,
    Impedance,
    PDGravity,
    Reference,
    SuperTwistingSMC,
    device_model,
    make_controller,
)
from therapy.devices import list_devices, load_device
from therapy.engine import SessionEngine, run_headless
from therapy.loop import build_kernel
from therapy.plan import SessionPlan

sim = pytest.importorskip("sim")

PATIENT = {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "right"}


@functools.cache
def _passive_gait(
    device: str, friction: bool, duration_s: float = 5.0, speed: str = "Free"
) -> dict[str, float]:
    """Max tracking error (deg) per actuated joint: suspended, relaxed patient, 002's CTC."""
    spec = SessionPlan(
        device=device,
        scenario="suspended",
        duration_s=duration_s,
        friction=friction,
        patient=PATIENT,
        controller="computed_torque",
        speed=speed,
    )
    exo = sim.SimulatedExo(
        device, patient=PATIENT, scenario="suspended", seed=0, friction=friction, intent="none"
    )
    coupling = getattr(exo, "knee_coupling", None)  # the curve the simulator really follows
    kw = {}
    if callable(coupling):
        profile = load_device(device)
        fns = {s: coupling(s) for s in ("left", "right")}
        kw["model"] = device_model(profile, PATIENT, friction=friction, coupling_fns=fns)
    kernel = build_kernel(
        spec,
        load_device(device),
        joint_names=exo.joint_names,
        actuated_joint_names=exo.actuated_joint_names,
        **kw,
    )
    result = run_headless(SessionEngine(kernel, exo))
    assert result.status == "completed", result.events
    cols = result.telemetry.as_columns()
    return {
        j: float(np.rad2deg(np.max(np.abs(cols[f"q_rad.{j}"] - cols[f"q_ref_rad.{j}"]))))
        for j in kernel.actuated_joint_names
    }


def test_paper_002_computed_torque_without_friction_below_0_001_deg() -> None:
    err = _passive_gait("full-7dof", False)
    assert max(err.values()) < 0.001, err


def test_paper_002_computed_torque_without_friction_coupling_aside() -> None:
    """Everything but the simulator's soft knee coupling: < 0.001° on a device without one
    (slow gait: treadmill-3dof's hip drive saturates at Free speed), and on full-7dof two orders
    of magnitude below the friction case."""
    assert max(_passive_gait("treadmill-3dof", False, 5.0, "VerySlow").values()) < 0.001
    err = _passive_gait("full-7dof", False)
    assert max(err.values()) < 0.01, err


def test_paper_002_computed_torque_with_friction_below_1_deg() -> None:
    err = _passive_gait("full-7dof", True)
    assert max(err.values()) < 1.0, err
    assert max(err.values()) > 0.01  # friction is really there: it costs accuracy


@pytest.mark.parametrize("device", [d for d in list_devices() if d != "full-7dof"])
def test_passive_mode_tracks_the_normative_gait_on_every_device(device: str) -> None:
    err = _passive_gait(device, True)
    assert max(err.values()) < 1.0, err


# ------------------------------------------------------------------ the laws themselves


class _Pendulum:
    """1-DOF pendulum with armature: I q̈ + m g l sin q = τ (a DynamicsModel)."""

    n = 1
    inertia = 0.4
    mgl = 12.0

    def gravity_torque(self, q: np.ndarray) -> np.ndarray:
        return self.mgl * np.sin(q)

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        return self.inertia * np.asarray(qdd) + self.mgl * np.sin(q)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        return np.array([[self.inertia]])

    def friction_torque(self, qd: np.ndarray) -> np.ndarray:
        return np.zeros_like(qd)


def _track(
    ctrl: object, steps: int = 3000, limit: float = 50.0, target: float = 0.8
) -> tuple[float, float]:
    """Step to ``target`` (min-jerk over 1 s); returns (final error, max |τ|)."""
    p = _Pendulum()
    st = ControlState(np.zeros(1), np.zeros(1))
    ref = Reference.zeros(1)
    dt = 1e-3
    tau_max = 0.0
    for k in range(steps):
        x = min(k * dt / 1.0, 1.0)
        s = x**3 * (10 - 15 * x + 6 * x * x)
        ds = 30 * x * x * (1 - x) ** 2
        dds = 60 * x * (1 - 3 * x + 2 * x * x)
        ref.q_rad[:] = target * s
        ref.qd_rad_s[:] = target * ds
        ref.qdd_rad_s2[:] = target * dds
        tau = ctrl.compute(st, ref, dt)  # type: ignore[attr-defined]
        tau_max = max(tau_max, float(np.abs(tau).max()))
        qdd = (tau - p.mgl * np.sin(st.q_rad)) / p.inertia
        st.qd_rad_s += dt * qdd
        st.q_rad += dt * st.qd_rad_s
    return float(abs(target - st.q_rad[0])), tau_max


@pytest.mark.parametrize(
    "name", ["pid", "pd_gravity", "computed_torque", "smc_super_twisting", "double_pi", "impedance"]
)
def test_every_controller_reaches_the_target_within_its_torque_limit(name: str) -> None:
    gains = {
        "pid": {"kp": 300.0, "ki": 200.0, "kd": 20.0},
        "pd_gravity": {"kp": 300.0, "kd": 20.0},
        "computed_torque": {"kp": 500.0, "kd": 45.0, "model_at": "state"},
        "smc_super_twisting": {},
        "double_pi": {"kp_pos": 10.0, "ki_pos": 0.15, "kp_vel": 8.0, "ki_vel": 40.0},
        "impedance": {"stiffness_nm_per_rad": 300.0, "damping_nm_s_per_rad": 20.0},
    }[name]
    ctrl = make_controller(name, np.array([50.0]), model=_Pendulum(), gains=gains)  # type: ignore[arg-type]
    err, tau_max = _track(ctrl)
    assert tau_max <= 50.0 + 1e-12
    assert err < {"impedance": 0.02, "pd_gravity": 0.01}.get(name, 2e-3), err


def test_saturation_and_pid_anti_windup() -> None:
    """A target out of reach: the torque stays at the limit and the integrator does not wind
    up, so once the target comes back into reach there is little overshoot."""
    lim = 8.0  # below m g l sin(0.8) ≈ 8.6: 0.8 rad cannot be held
    pid = PID(np.array([lim]), kp=100.0, ki=200.0, kd=5.0, i_limit_nm=1e9, model=None)
    _, tau_max = _track(pid, steps=4000, limit=lim)
    assert tau_max <= lim
    assert abs(pid._integral[0]) < lim + 100.0 * 0.8  # bounded by the unwinding rule
    err, _ = _track(PID(np.array([50.0]), kp=100.0, ki=200.0, kd=5.0), steps=4000)
    assert err < 0.01


def test_ctc_feedforward_path_equals_the_textbook_law_on_the_reference() -> None:
    m = _Pendulum()
    a = ComputedTorque(np.array([1e3]), m, model_at="state")
    b = ComputedTorque(np.array([1e3]), m, model_at="reference")
    q = np.linspace(0, 1, 5)[:, None]
    qd = np.cos(q)
    qdd = -np.sin(q)
    b.prepare_block(q, qd, qdd)
    for i in range(5):
        st = ControlState(q[i].copy(), qd[i].copy())
        ref = Reference(q[i].copy(), qd[i].copy(), qdd[i].copy())
        assert np.allclose(a.compute(st, ref, 1e-3), b.compute(st, ref, 1e-3))


def test_all_laws_share_one_interface() -> None:
    m = _Pendulum()
    lim = np.array([5.0])
    laws = [
        PID(lim),
        PDGravity(lim, m),
        ComputedTorque(lim, m),
        SuperTwistingSMC(lim, m),
        DoublePI(lim),
        Impedance(lim),
    ]
    st = ControlState(np.array([3.0]), np.array([-9.0]))
    ref = Reference(np.array([-3.0]), np.array([9.0]), np.array([100.0]))
    for law in laws:
        law.reset()
        tau = law.compute(st, ref, 1e-3)
        assert tau.shape == (1,) and abs(tau[0]) <= 5.0
    with pytest.raises(ValueError, match="controller"):
        make_controller("lqr", lim)
    with pytest.raises(ValueError, match="kp"):
        make_controller("pid", lim, gains={"kp": -1.0})
