"""Safety supervisor: limits, soft/hard limits, e-stop categories, watchdog, latching, fuzzing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from therapy.devices import load_device
from therapy.safety import SafetyConfig, SafetyError, SafetySupervisor, SupervisorState

DT = 1e-3
PROFILE = load_device("treadmill-3dof")
ACT = PROFILE.actuated_joint_names()


def _config(**kw: object) -> SafetyConfig:
    return SafetyConfig.from_profile(PROFILE, ACT, **kw)  # type: ignore[arg-type]


def test_patient_range_is_never_wider_than_the_mechanism() -> None:
    wide = {"knee_flexion": (-1.0, 4.0)}  # wider than the knee's mechanical stop both ways
    cfg = SafetyConfig.from_profile(PROFILE, ACT, wide)
    i = ACT.index("right_knee_flexion")
    mech = PROFILE.joint("knee_flexion").mech_limit_rad
    assert cfg.rom_lo_rad[i] == pytest.approx(mech[0]) and cfg.rom_hi_rad[i] == pytest.approx(
        mech[1]
    )
    assert np.all(cfg.hard_lo_rad >= cfg.mech_lo_rad) and np.all(cfg.hard_hi_rad <= cfg.mech_hi_rad)
    narrow = SafetyConfig.from_profile(PROFILE, ACT, {"right_knee_flexion": (0.1, 0.5)})
    assert narrow.rom_hi_rad[i] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="empty"):
        SafetyConfig.from_profile(PROFILE, ACT, {"knee_flexion": (0.5, 0.4)})


def test_hard_limit_stops_with_a_fault_event_naming_joint_value_and_limit() -> None:
    sv = SafetySupervisor(_config())
    n = len(ACT)
    q = np.zeros(n)
    i = ACT.index("left_knee_flexion")
    q[i] = sv.config.hard_hi_rad[i] + 0.01
    sv.check_state(1.25, q, np.zeros(n))
    assert sv.state == SupervisorState.STOPPING
    (ev,) = sv.events
    assert ev.code == "joint_limit" and ev.joint == "left_knee_flexion" and ev.t_s == 1.25
    assert ev.value == pytest.approx(q[i]) and ev.limit == pytest.approx(sv.config.hard_hi_rad[i])


def test_soft_limit_pushes_back_beyond_the_range_only() -> None:
    sv = SafetySupervisor(_config())
    n = len(ACT)
    i = ACT.index("right_hip_flexion")
    inside = np.zeros(n)
    inside[i] = sv.config.rom_hi_rad[i] - 0.01
    tau = sv.filter_torque(0.0, np.zeros(n), inside, np.zeros(n), 1.0)  # dt large: no rate limit
    assert np.all(tau == 0.0)
    beyond = inside.copy()
    beyond[i] = sv.config.rom_hi_rad[i] + 0.02
    tau = sv.filter_torque(0.0, np.zeros(n), beyond, np.zeros(n), 1.0)
    assert tau[i] < 0.0 and np.count_nonzero(tau) == 1  # pushes back into the range


def test_speed_limit_fault_and_torque_saturation_and_rate_limit() -> None:
    cfg = _config()
    sv = SafetySupervisor(cfg)
    n = len(ACT)
    tau = sv.filter_torque(0.0, np.full(n, 1e6), np.zeros(n), np.zeros(n), DT)
    assert np.all(tau <= cfg.tau_limit_nm + 1e-12)
    assert np.allclose(tau, cfg.tau_rate_nm_s * DT)  # one tick: at most rate × dt from 0
    for _ in range(200):
        tau = sv.filter_torque(0.0, np.full(n, 1e6), np.zeros(n), np.zeros(n), DT)
    assert np.allclose(tau, cfg.tau_limit_nm)
    # above the fault speed: a stop once it lasts speed_fault_ticks ticks (an impact's spike of
    # a tick or two is the governor's), at once above the hard fault speed
    qd = np.zeros(n)
    qd[2] = cfg.max_speed_rad_s[2] * 0.5 * (cfg.speed_fault_factor + cfg.speed_fault_hard_factor)
    for k in range(cfg.speed_fault_ticks):
        assert not sv.events, k
        sv.check_state(0.5 + k * DT, np.zeros(n), qd)
    assert sv.events[-1].code == "joint_speed" and sv.events[-1].joint == ACT[2]
    assert sv.events[-1].t_s == pytest.approx(0.5 + (cfg.speed_fault_ticks - 1) * DT)
    spike = SafetySupervisor(cfg)  # a spike below the hard fault speed, then back: no stop
    for k in range(3 * cfg.speed_fault_ticks):
        spike.check_state(k * DT, np.zeros(n), qd if k % cfg.speed_fault_ticks else np.zeros(n))
    assert not spike.events and spike.active
    at_once = SafetySupervisor(cfg)
    qd[2] = cfg.max_speed_rad_s[2] * cfg.speed_fault_hard_factor * 1.01
    at_once.check_state(0.5, np.zeros(n), qd)
    assert at_once.events[-1].code == "joint_speed" and at_once.events[-1].t_s == 0.5


def test_speed_governor_slows_a_joint_above_its_rated_speed_before_it_faults() -> None:
    """Above the governor's speed (a fraction over the drive's rated speed) a damping torque
    opposes the motion, in proportion to the excess (none at or below it); a steady push that would run a free joint past the speed
    fault is held below it, with no fault and a torque that changes within its rate bound."""
    cfg = _config()
    n = len(ACT)
    i = ACT.index("right_ankle_dorsiflexion")
    v_gov = float(cfg.max_speed_rad_s[i]) * cfg.speed_governor_factor
    v_fault = float(cfg.max_speed_rad_s[i]) * cfg.speed_fault_factor
    q = np.zeros(n)
    sv = SafetySupervisor(cfg)
    for v, expect_push in ((0.9 * v_gov, False), (v_gov, False), (1.05 * v_gov, True)):
        qd = np.zeros(n)
        qd[i] = v
        sv.check_state(0.0 + v, q, qd)
        tau = sv.filter_torque(0.0, np.zeros(n), q, qd, 1.0).copy()
        assert bool(tau[i] < 0.0) is expect_push, (v, tau[i])
        assert np.all(np.delete(tau, i) == 0.0)
    for sign in (1.0, -1.0):  # proportional to the excess, against the motion
        taus = []
        for excess in (0.05, 0.10):
            sv = SafetySupervisor(cfg)
            qd = np.zeros(n)
            qd[i] = sign * (v_gov + excess)
            sv.check_state(0.0, q, qd)
            taus.append(sv.filter_torque(0.0, np.zeros(n), q, qd, 1.0)[i])
        assert np.sign(taus[0]) == -sign and taus[1] == pytest.approx(2.0 * taus[0])

    # closed loop: a joint of 0.05 kg·m² pushed by a steady 1 N·m from rest
    inertia, push_nm = 0.05, 1.0

    def run(governed: bool) -> tuple[float, list[str], float]:
        sv = SafetySupervisor(cfg)
        q, qd = np.zeros(n), np.zeros(n)
        peak, prev, worst_step = 0.0, np.zeros(n), 0.0
        for k in range(3000):
            t = k * DT
            sv.check_state(t, q, qd)
            if not sv.active:
                break
            tau = sv.filter_torque(t, np.zeros(n), q, qd, DT).copy()
            if not governed:
                tau[:] = 0.0
            worst_step = max(worst_step, float(np.max(np.abs(tau - prev))))
            prev = tau
            qd[i] += (push_nm + tau[i]) / inertia * DT
            q[i] = 0.0  # speed only: the range of motion is not what this test is about
            peak = max(peak, abs(qd[i]))
        return peak, [e.code for e in sv.events], worst_step

    free_peak, free_faults, _ = run(False)
    assert free_faults == ["joint_speed"] and free_peak > v_fault
    peak, faults, worst_step = run(True)
    assert faults == [], faults
    assert v_gov < peak < v_fault, (v_gov, peak, v_fault)
    assert worst_step <= float(cfg.tau_rate_nm_s[i]) * DT + 1e-9


def test_the_governor_changes_torque_faster_than_the_rate_bound_to_act_within_the_fault_ticks(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A patient's strong push (near the drive's peak torque) takes a joint through the
    governor's band within a few ticks; at the torque-rate bound (full torque in 20 ms) the
    push-back would come after the speed fault. A governed joint changes its torque at
    `GOVERNOR_RATE_FACTOR` × the bound (the others at the bound), and the joint is held."""
    import therapy.safety as safety

    cfg = _config()
    n = len(ACT)
    i = ACT.index("right_ankle_dorsiflexion")
    push_nm = 0.3 * float(cfg.tau_limit_nm[i])
    v_gov = float(cfg.max_speed_rad_s[i]) * cfg.speed_governor_factor
    v_fault = float(cfg.max_speed_rad_s[i]) * cfg.speed_fault_factor
    inertia = push_nm * 0.002 / (v_fault - v_gov)  # through the band in 2 ticks at full push

    def run() -> tuple[float, list[str], float]:
        sv = SafetySupervisor(cfg)
        q, qd = np.zeros(n), np.zeros(n)
        peak, prev, worst_step = 0.0, np.zeros(n), 0.0
        for k in range(2000):
            t = k * DT
            sv.check_state(t, q, qd)
            if not sv.active:
                break
            tau = sv.filter_torque(t, np.zeros(n), q, qd, DT).copy()
            worst_step = max(worst_step, float(np.max(np.abs(tau - prev))))
            prev = tau
            qd[i] += (push_nm + tau[i]) / inertia * DT
            peak = max(peak, abs(qd[i]))
        return peak, [e.code for e in sv.events], worst_step

    peak, faults, worst_step = run()
    assert faults == [] and v_gov < peak < v_fault, (faults, peak)
    rate_step = float(cfg.tau_rate_nm_s[i]) * DT
    assert rate_step < worst_step <= safety.GOVERNOR_RATE_FACTOR * rate_step + 1e-9
    # below the governor's speed the bound holds as before
    sv = SafetySupervisor(cfg)
    sv.check_state(0.0, np.zeros(n), np.zeros(n))
    step = sv.filter_torque(0.0, np.full(n, 1e3), np.zeros(n), np.zeros(n), DT)
    assert np.allclose(step, cfg.tau_rate_nm_s * DT)
    monkeypatch.setattr(safety, "GOVERNOR_RATE_FACTOR", 1.0)  # without it: the speed fault
    _, faults, _ = run()
    assert faults == ["joint_speed"]


def test_watchdog_nan_and_frozen_state_turn_torque_off() -> None:
    n = len(ACT)
    sv = SafetySupervisor(_config())
    q = np.zeros(n)
    q[1] = np.nan
    sv.check_state(0.1, q, np.zeros(n))
    assert sv.state == SupervisorState.TORQUE_OFF and sv.events[-1].code == "nan_state"
    assert np.all(sv.filter_torque(0.1, np.ones(n), np.zeros(n), np.zeros(n), DT) == 0.0)
    sv2 = SafetySupervisor(_config())
    for _ in range(sv2.config.stale_ticks + 1):
        sv2.check_state(0.2, np.zeros(n), np.zeros(n))  # the same time stamp every tick
    assert sv2.state == SupervisorState.TORQUE_OFF and sv2.events[-1].code == "stale_state"
    sv3 = SafetySupervisor(_config())
    sv3.check_state(0.3, np.zeros(n), np.zeros(n), lateness_s=0.05)
    assert sv3.events[-1].code == "missed_ticks" and sv3.events[-1].value == pytest.approx(0.05)


def test_no_restart_after_estop_without_an_explicit_reset_at_rest() -> None:
    n = len(ACT)
    sv = SafetySupervisor(_config())
    sv.estop(1.0, np.zeros(n), np.zeros(n))
    assert not sv.active
    sv.estop(1.1, np.zeros(n), np.zeros(n))  # a second request changes nothing
    assert len(sv.events) == 1
    moving = np.full(n, 0.2)
    with pytest.raises(SafetyError):
        sv.reset(moving)
    assert not sv.active
    sv.reset(np.zeros(n))
    assert sv.active and sv.fault_code == 0


def test_category_1_stop_decelerates_a_moving_joint_and_holds() -> None:
    """Double-integrator joints moving at speed: at rest within the stop time, then held."""
    cfg = _config(stop_time_s=0.8)
    sv = SafetySupervisor(cfg)
    n = len(ACT)
    inertia = 0.05  # what the supervisor assumes without a model
    q = np.full(n, 0.3)
    qd = np.clip(np.full(n, 1.5), None, 0.9 * cfg.max_speed_rad_s)
    sv.estop(0.0, q, qd)
    t = 0.0
    speeds = []
    for _ in range(int(2.0 / DT)):
        tau = sv.filter_torque(t, np.zeros(n), q, qd, DT)
        qd = qd + DT * tau / inertia
        q = q + DT * qd
        t += DT
        speeds.append(np.max(np.abs(qd)))
    speeds_arr = np.array(speeds)
    assert np.all(speeds_arr[int(cfg.stop_time_s / DT) :] < 0.01)
    assert sv.state == SupervisorState.HOLDING


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
wild = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64), st.sampled_from([1e300, -1e300])
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    refs=st.lists(st.lists(wild, min_size=3 * 6, max_size=3 * 6), min_size=1, max_size=25),
    taus=st.lists(st.lists(wild, min_size=6, max_size=6), min_size=1, max_size=25),
    q=st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6),
)
def test_fuzz_reference_and_torque_never_leave_the_limits(
    refs: list[list[float]], taus: list[list[float]], q: list[float]
) -> None:
    cfg = _config()
    sv = SafetySupervisor(cfg)
    qa = np.array(q)
    for k, (r, tau_in) in enumerate(zip(refs, taus * len(refs), strict=False)):
        arr = np.array(r).reshape(3, 6)
        q_ref, qd_ref, qdd_ref = arr[0].copy(), arr[1].copy(), arr[2].copy()
        sv.check_state(k * DT, qa, np.zeros(6))
        sv.limit_reference(k * DT, q_ref, qd_ref, qdd_ref, DT, qa)
        assert np.all(np.isfinite(q_ref)) and np.all(np.isfinite(qd_ref))
        assert np.all(q_ref >= cfg.rom_lo_rad) and np.all(q_ref <= cfg.rom_hi_rad)
        assert np.all(np.abs(qd_ref) <= cfg.max_speed_rad_s)
        out = sv.filter_torque(k * DT, np.array(tau_in), qa, np.zeros(6), DT)
        assert np.all(np.isfinite(out)) and np.all(np.abs(out) <= cfg.tau_limit_nm + 1e-9)


def test_bad_config_is_refused() -> None:
    with pytest.raises(ValueError, match="stop_time_s"):
        _config(stop_time_s=0.0)
    with pytest.raises(ValueError, match="tau_limit_nm"):
        SafetyConfig(
            joint_names=("a",),
            rom_lo_rad=np.array([0.0]),
            rom_hi_rad=np.array([1.0]),
            mech_lo_rad=np.array([-0.1]),
            mech_hi_rad=np.array([1.1]),
            max_speed_rad_s=np.array([1.0]),
            tau_limit_nm=np.array([math.nan]),
            tau_rate_nm_s=np.array([1.0]),
        )
