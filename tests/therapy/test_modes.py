"""Therapy modes on a rigid-body plant with a simulated patient (test-local, see _patient)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from tests.therapy.test_loop_plant import ChainPlant
from therapy.devices import load_device
from therapy.engine import SessionEngine, run_headless
from therapy.loop import build_kernel
from therapy.metrics import session_report
from therapy.modes import ActiveAssistMode
from therapy.plan import SessionPlan
from therapy.trajectories import build_trajectory

DEV = "hemiplegic-2dof"  # one driven leg: the cheapest plant
PROFILE = load_device(DEV)
ACT = PROFILE.actuated_joint_names("right")


def _intent(duration_s: float, speed: str = "Slow") -> object:
    rom = {a: PROFILE.joint(a.split("_", 1)[1]).rom_rad for a in ACT}
    vmax = {a: PROFILE.joint(a.split("_", 1)[1]).actuator.max_speed_rad_s for a in ACT}  # type: ignore[union-attr]
    return build_trajectory(
        "gait",
        ACT,
        np.zeros(len(ACT)),
        duration_s=duration_s,
        speed=speed,
        rom_rad=rom,
        max_speed_rad_s=vmax,
    )


def _patient(plant: ChainPlant, strength: float, duration_s: float) -> Callable[..., np.ndarray]:
    """A patient who walks the same gait: strength × (the limb torque the motion needs + a PD
    pull toward it), saturated at strength × a maximal voluntary torque."""
    intent = _intent(duration_s)
    tmax = np.array([150.0, 120.0]) * strength

    def torque(t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        qi, qdi, qddi = intent.sample(t)  # type: ignore[attr-defined]
        ff = plant.model.inverse_dynamics(qi, qdi, qddi)
        return np.clip(strength * (ff + 400.0 * (qi - q) + 20.0 * (qdi - qd)), -tmax, tmax)

    return torque


def _run(mode: str, strength: float, duration_s: float, **params: object) -> tuple[dict, object]:
    plant = ChainPlant(DEV)
    plant.patient_torque = _patient(plant, strength, duration_s)
    spec = SessionPlan(
        device=DEV, mode=mode, duration_s=duration_s, speed="Slow", parameters=dict(params)
    )
    kernel = build_kernel(
        spec,
        PROFILE,
        joint_names=plant.joint_names,
        actuated_joint_names=plant.actuated_joint_names,
    )
    result = run_headless(SessionEngine(kernel, plant))
    assert result.status == "completed", result.events
    return session_report(result.telemetry.as_columns())["summary"], kernel


def test_weaker_patient_receives_more_assistance() -> None:
    weak, k_weak = _run("active-assist", 0.2, 5.0, guidance_pct=60.0)
    strong, k_strong = _run("active-assist", 0.9, 5.0, guidance_pct=60.0)
    assert weak["assistance_fraction"] > strong["assistance_fraction"] + 0.05
    assert weak["device_work_positive_j"] > 1.1 * strong["device_work_positive_j"]
    assert strong["patient_work_positive_j"] > weak["patient_work_positive_j"]
    # the guidance adapted stride by stride (strides of 1.3 s)
    mode = k_weak.mode  # type: ignore[attr-defined]
    assert isinstance(mode, ActiveAssistMode) and len(mode.stride_errors_rad) >= 3
    assert mode.guidance_pct != 60.0


def test_patient_work_rises_with_resistance() -> None:
    works = [
        _run("active-resist", 1.0, 3.0, resistance=b)[0]["patient_work_positive_j"]
        for b in (0.0, 10.0)
    ]
    assert works[1] > 1.4 * works[0]


def test_mirror_affected_leg_follows_the_healthy_leg_within_2_deg() -> None:
    """Walking: the affected leg half a cycle behind the healthy one."""
    period = 1.6  # Very slow: the fastest mirror walks at on this device
    healthy = build_trajectory(
        "gait",
        ("left_hip_flexion", "left_knee_flexion"),
        np.zeros(2),
        duration_s=5.0,
        speed="VerySlow",
        period_s=period,
    )

    def healthy_motion(t: float) -> tuple[np.ndarray, np.ndarray]:
        q, qd, _ = healthy.sample(t)
        return q, qd

    plant = ChainPlant(DEV, passive_motion=healthy_motion)
    spec = SessionPlan(
        device=DEV,
        mode="mirror",
        duration_s=5.0,
        speed="VerySlow",
        parameters={"phase_offset": 0.5, "period_s": period},
    )
    k = build_kernel(
        spec,
        PROFILE,
        joint_names=plant.joint_names,
        actuated_joint_names=plant.actuated_joint_names,
    )
    res = run_headless(SessionEngine(k, plant))
    c = res.telemetry.as_columns()
    t = c["t_s"]
    lag = int(round(0.5 * period / 1e-3))
    for j in ("hip_flexion", "knee_flexion"):
        affected = c[f"q_rad.right_{j}"][lag:]
        mirrored = c[f"q_rad.left_{j}"][:-lag]
        window = t[lag:] > 2.5  # after the blend-in
        err = np.rad2deg(np.abs(affected - mirrored))[window]
        assert err.max() < 2.0, (j, err.max())
        assert np.rad2deg(np.ptp(affected[window])) > 20.0  # it really walks


def test_mirror_measures_the_healthy_legs_cadence() -> None:
    """Paper 003 follows the patient's own speed: cycle time from the healthy hip's maxima."""
    from therapy.control import PID, Reference
    from therapy.modes import MirrorMode, Transparency

    mode = MirrorMode(
        PID(np.full(2, 50.0)),
        Transparency(2),
        [(0, 0), (1, 1)],
        dt_s=1e-3,
        period_s=1.14,
        phase_offset=0.5,
        estimate_period=True,
        hip_indices=[0],
    )
    ref = Reference.zeros(2)
    w = 2.0 * np.pi / 1.5
    for i in range(8000):
        t = i * 1e-3
        q = np.array([0.4 * np.sin(w * t), 0.5 * np.sin(w * t - 1.0)])
        qd = np.array([0.4 * w * np.cos(w * t), 0.5 * w * np.cos(w * t - 1.0)])
        mode.update_reference(t, q, qd, ref, 1e-3)
    assert mode.measured_periods_s[-1] == pytest.approx(1.5, abs=2e-3)
    assert mode.delay_s == pytest.approx(0.75, abs=2e-3)


def test_mode_parameters_are_validated_and_ramp() -> None:
    with pytest.raises(ValueError, match="guidance_pct"):
        SessionPlan(mode="active-assist", parameters={"guidance_pct": 150})
    with pytest.raises(ValueError, match="resistance"):
        SessionPlan(mode="active-resist", parameters={"resistance": float("nan")})


class _SineGravity:
    """A cheap stand-in model: G(q) = 30·sin(q) (N·m); the fused path only needs gravity."""

    n = 6

    def gravity_torque(self, q: np.ndarray) -> np.ndarray:
        return 30.0 * np.sin(q)


def _assist_pair(fused: bool) -> ActiveAssistMode:
    from therapy.control import PDGravity
    from therapy.friction import FrictionParams, StribeckFriction
    from therapy.modes import Transparency

    n = 6
    fr = StribeckFriction(
        [FrictionParams(2.0 + i, 1.0 + 0.5 * i, 0.3 * i, 0.05 + 0.02 * i) for i in range(n)]
    )
    lim = np.array([40.0, 80.0, 20.0, 60.0, 10.0, 30.0])  # low: the controller saturates
    ctrl = PDGravity(lim, _SineGravity(), kp=np.linspace(50, 600, n), kd=np.linspace(2, 40, n))  # type: ignore[arg-type]
    tr = Transparency(
        n,
        _SineGravity(),
        friction=fr.torque_nm,
        armature_kgm2=np.linspace(0.05, 0.6, n),  # type: ignore[arg-type]
    )
    mode = ActiveAssistMode(ctrl, tr, guidance_pct=70.0, band_rad=0.05, step_pct=10.0)
    assert (mode._fused is not None) is True
    if not fused:
        mode._fused = None
    return mode


def test_fused_active_assist_equals_the_plain_formulation() -> None:
    """The stacked active-assist tick (`therapy.modes._FusedAssist`: one product for the PD
    and friction terms, the inertia filter on c·acc − c·(a/dt)·q̇, the blend as one product)
    gives the plain path's torque, assistance, saturation flags and stride errors on random
    states, references, band and guidance changes, a reset and a change of dt."""
    from therapy.control import ControlState, Reference

    rng = np.random.default_rng(7)
    fast, plain = _assist_pair(True), _assist_pair(False)
    n = fast.n
    sf, sp = ControlState.zeros(n), ControlState.zeros(n)
    rf, rp = Reference.zeros(n), Reference.zeros(n)
    dt = 1e-3
    saturated_ticks = 0
    for k in range(3000):
        x = rng.normal(size=(2, n)) * np.array([[0.1], [2.0]])
        r = x + rng.normal(size=(2, n)) * 0.08
        for s in (sf, sp):
            s.stacked[...] = x  # type: ignore[index]
        for ref in (rf, rp):
            ref.stacked[:2] = r  # type: ignore[index]
            ref.stacked[2] = rng.normal(size=n)  # type: ignore[index]
        if k % 400 == 0:
            band_deg, guidance = rng.uniform(0.0, 8.0), rng.uniform(0.0, 100.0)
            for m in (fast, plain):
                m.set_parameter("band_deg", float(band_deg))
                m.set_parameter("guidance_pct", float(guidance))
        if k % 97 == 0:
            for m in (fast, plain):
                m.on_stride(k // 97)
        if k == 1500:
            fast.reset()
            plain.reset()
        if k == 2000:
            dt = 2e-3
        tf = fast.torque(sf, rf, dt).copy()
        tp = plain.torque(sp, rp, dt).copy()
        np.testing.assert_allclose(tf, tp, rtol=1e-12, atol=1e-9, err_msg=f"tick {k}")
        np.testing.assert_allclose(fast.assist_tau_nm, plain.assist_tau_nm, rtol=1e-9, atol=1e-9)
        assert np.array_equal(fast.controller.saturated, plain.controller.saturated)
        saturated_ticks += bool(fast.controller.saturated.any())
    assert fast._fused is not None and fast._fused.used
    assert saturated_ticks > 100  # the saturation was exercised
    assert len(fast.stride_errors_rad) > 20
    np.testing.assert_allclose(fast.stride_errors_rad, plain.stride_errors_rad, rtol=1e-12)
    assert fast.guidance_pct == plain.guidance_pct


@pytest.mark.parametrize("fused", [True, False])
def test_assist_pull_grows_beyond_the_band_to_the_drives_peak(fused: bool) -> None:
    """Assist-as-needed: inside the band no pull; beyond it Kp·e plus a stiffening K2·e·|e|
    that reaches the drive's peak torque at ``full_pull_rad`` (the PD's spring alone, Kp·e,
    is far below it there); ``full_pull_rad=0`` keeps the plain spring."""
    from therapy.control import ControlState, Reference
    from therapy.modes import ASSIST_FULL_PULL_RAD

    mode = _assist_pair(fused)
    mode.set_parameter("guidance_pct", 100.0)
    mode.adaptive = False
    mode._g.value = 100.0
    n, band = mode.n, 0.05
    kp, lim = mode.controller.kp, mode.controller.tau_limit_nm

    def pull(m: ActiveAssistMode, beyond_rad: float) -> np.ndarray:
        s, r = ControlState.zeros(n), Reference.zeros(n)
        r.q_rad[...] = band + beyond_rad  # at rest, gravity 0 at q = 0: only the pull
        return m.torque(s, r, 1e-3).copy()

    assert np.allclose(pull(mode, -0.5 * band), 0.0, atol=1e-9)  # inside the band
    soft = kp * ASSIST_FULL_PULL_RAD < lim  # joints whose spring alone falls short
    assert soft.sum() >= 2
    full = pull(mode, ASSIST_FULL_PULL_RAD)
    np.testing.assert_allclose(full[soft], lim[soft], rtol=1e-9)
    small = pull(mode, 0.3 * ASSIST_FULL_PULL_RAD)
    spring = kp * 0.3 * ASSIST_FULL_PULL_RAD
    grow = (lim - kp * ASSIST_FULL_PULL_RAD) * 0.09
    np.testing.assert_allclose(small[soft], np.minimum(spring + grow, lim)[soft], rtol=1e-9)
    plain_spring = _assist_pair(fused)
    plain_spring.__init__(  # type: ignore[misc]
        plain_spring.controller, plain_spring.transparency, guidance_pct=100.0,
        band_rad=band, adaptive=False, full_pull_rad=0.0,
    )  # fmt: skip
    if not fused:
        plain_spring._fused = None
    np.testing.assert_allclose(
        pull(plain_spring, ASSIST_FULL_PULL_RAD), np.minimum(kp * ASSIST_FULL_PULL_RAD, lim)
    )
