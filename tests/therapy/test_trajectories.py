"""Trajectories: C² continuity, start at the current pose, end at rest, minimum durations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from therapy import trajectories as T

NAMES = tuple(f"{s}_{j}" for s in ("left", "right") for j in ("hip_abduction", *T.GAIT_JOINTS))
DT = 1e-3


def _check_c2(traj: T.Trajectory, t: np.ndarray, tol_v: float = 2e-3, tol_a: float = 0.05) -> None:
    """Analytic derivatives agree with finite differences of the samples everywhere; no jump."""
    q, qd, qdd = traj.sample_many(t)
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))
    num_v = np.gradient(q, t, axis=0)[1:-1]
    num_a = np.gradient(qd, t, axis=0)[1:-1]
    assert np.max(np.abs(num_v - qd[1:-1])) < tol_v
    assert np.max(np.abs(num_a - qdd[1:-1])) < tol_a
    # no jump: consecutive samples differ by at most the speed times dt (+ margin)
    step = np.abs(np.diff(q, axis=0))
    dt = np.diff(t)[:, None]
    bound = dt * np.maximum(np.abs(qd[:-1]), np.abs(qd[1:]))
    bound += dt * dt * (np.abs(qdd[:-1]) + np.abs(qdd[1:])) + 1e-9
    assert np.all(step <= bound)


def test_fourier_fit_matches_the_normative_samples() -> None:
    data = T.load_normative_gait()
    assert set(data) == set(T.GAIT_SPEEDS)
    peaks: list[float] = []
    for speed in T.GAIT_SPEEDS:
        g = T.PeriodicGait(("right_hip_flexion", "right_knee_flexion"), speed=speed)
        t = np.linspace(0.0, g.period_s or 1.0, 51)
        q, _, _ = g.sample_many(t)
        for i, joint in enumerate(("hip_flexion", "knee_flexion")):
            err = np.rad2deg(np.abs(q[:, i] - data[speed][joint]))
            assert err.max() < 0.6, (speed, joint, err.max())
        # the swing-phase knee peak grows with walking speed (Schwartz 2008: ≈45° → ≈62°)
        peaks.append(np.rad2deg(q[:, 1].max()))
    assert np.all(np.diff(peaks) > 0) and peaks[0] > 40.0 and peaks[-1] < 70.0


def test_gait_is_c2_with_analytic_derivatives_and_legs_half_a_cycle_apart() -> None:
    g = T.PeriodicGait(NAMES, speed="Free")
    period = g.period_s or 1.0
    t = np.arange(0.0, 2 * period, DT)
    _check_c2(g, t, tol_v=1e-3, tol_a=0.1)
    q, _, _ = g.sample_many(t)
    n = len(t) // 2
    left = q[:, NAMES.index("left_knee_flexion")]
    right = q[:, NAMES.index("right_knee_flexion")]
    shift = int(round(0.5 * period / DT))
    assert np.max(np.abs(left[:n] - right[shift : shift + n])) < 1e-9
    # periodic: value and slope match one period later
    q1, qd1, _ = g.sample(0.123)
    q2, qd2, _ = g.sample(0.123 + period)
    assert np.allclose(q1, q2, atol=1e-12) and np.allclose(qd1, qd2, atol=1e-9)
    # joints outside the sagittal gait hold still
    assert np.all(q[:, NAMES.index("left_hip_abduction")] == 0.0)


def test_gait_scaled_into_a_narrow_range_of_motion_and_by_cadence() -> None:
    rom = {"right_knee_flexion": (math.radians(0.0), math.radians(30.0))}
    g = T.PeriodicGait(("right_knee_flexion",), speed="Free", rom_rad=rom)
    q, _, _ = g.sample_many(np.arange(0.0, g.period_s or 1.0, DT))
    # inside the range with (about) the 2° margin, and using most of it
    assert q.min() >= math.radians(1.99) and q.max() <= math.radians(28.01)
    assert q.max() - q.min() > math.radians(25.0)
    slow = T.PeriodicGait(("right_knee_flexion",), speed="Free", period_s=2.0)
    fast = T.PeriodicGait(("right_knee_flexion",), speed="Free", period_s=1.0)
    _, qd_s, _ = slow.sample_many(np.arange(0.0, 2.0, DT))
    _, qd_f, _ = fast.sample_many(np.arange(0.0, 1.0, DT))
    assert np.abs(qd_f).max() == pytest.approx(2.0 * np.abs(qd_s).max(), rel=1e-3)


def test_gait_respects_a_slow_drive() -> None:
    g = T.PeriodicGait(
        ("right_ankle_dorsiflexion",), max_speed_rad_s={"right_ankle_dorsiflexion": 1.0}
    )
    _, qd, _ = g.sample_many(np.arange(0.0, g.period_s or 1.0, DT))
    assert np.abs(qd).max() <= 0.8 + 1e-6


@pytest.mark.parametrize("kind", T.TRAJECTORY_KINDS)
def test_every_trajectory_starts_at_the_current_pose_and_ends_at_rest(kind: str) -> None:
    rng = np.random.default_rng(3)
    q0 = rng.uniform(-0.1, 0.3, len(NAMES))
    qd0 = rng.uniform(-0.2, 0.2, len(NAMES))
    traj = T.build_trajectory(kind, NAMES, q0, qd0, duration_s=8.0)
    q, qd, _ = traj.sample(0.0)
    assert np.allclose(q, q0, atol=1e-12)
    assert np.allclose(qd, qd0, atol=1e-9)
    t = np.arange(0.0, traj.duration_s + 0.5, DT)
    _check_c2(traj, t, tol_v=5e-3, tol_a=0.5)
    q_end, qd_end, qdd_end = traj.sample(traj.duration_s + 0.25)
    assert np.all(qd_end == 0.0) and np.all(qdd_end == 0.0)
    assert np.all(np.isfinite(q_end))


def test_block_sampling_equals_sampling_one_at_a_time() -> None:
    traj = T.build_trajectory("gait", NAMES, np.full(len(NAMES), 0.1), duration_s=6.0)
    t = np.arange(-0.01, 7.0, 0.0137)
    a = traj.sample_many(t)
    b = tuple(np.zeros((t.size, len(NAMES))) for _ in range(3))
    traj.sample_block(t, *b)
    for x, y in zip(a, b, strict=True):
        assert np.allclose(x, y, atol=1e-10)


def test_ankle_excursion_takes_at_least_six_seconds_and_keeps_to_the_speed_limit() -> None:
    names = ("right_ankle_dorsiflexion", "right_knee_flexion")
    ex = T.exercise(
        names, np.zeros(2), [{"right_ankle_dorsiflexion": math.radians(15.0)}], repetitions=2
    )
    moves = [
        d
        for d, a, b in zip(ex._dur, ex.waypoints[:-1], ex.waypoints[1:], strict=True)
        if np.any(a != b)
    ]
    assert len(moves) == 4 and min(moves) >= T.ANKLE_MIN_EXCURSION_S
    knee = T.exercise(
        names, np.zeros(2), [{"right_knee_flexion": math.radians(90.0)}], max_speed_rad_s=0.5
    )
    _, qd, _ = knee.sample_many(np.arange(0.0, knee.duration_s, DT))
    assert np.abs(qd).max() <= 0.5 + 1e-6


def test_exercise_targets_are_kept_inside_the_range_of_motion() -> None:
    names = ("right_knee_flexion",)
    rom = {"right_knee_flexion": (0.0, math.radians(60.0))}
    ex = T.exercise(names, np.zeros(1), [{"right_knee_flexion": math.radians(120.0)}], rom_rad=rom)
    q, _, _ = ex.sample_many(np.arange(0.0, ex.duration_s, 0.01))
    assert q.max() <= math.radians(60.0) + 1e-12 and q.min() >= -1e-12


def test_step_up_peaks_change_from_one_repetition_to_the_next() -> None:
    names = ("right_hip_flexion", "right_knee_flexion")
    peaks = [{"hip_flexion": math.radians(40), "knee_flexion": math.radians(60)}] * 3
    su = T.step_up(names, np.zeros(2), peaks)
    t_mid = su._t0[su._rep_starts[1]] + 0.1  # inside repetition 2
    q_before, qd_before, _ = su.sample(t_mid)
    su.set_peaks(t_mid, [{"hip_flexion": math.radians(70), "knee_flexion": math.radians(100)}])
    q_after, qd_after, _ = su.sample(t_mid)
    assert np.allclose(q_before, q_after) and np.allclose(qd_before, qd_after)  # no jump now
    q, _, _ = su.sample_many(np.arange(0.0, su.duration_s, 0.005))
    assert np.rad2deg(q[:, 1].max()) == pytest.approx(100.0, abs=1e-6)  # the new kerb height
    assert su.stride_index(su.duration_s - 0.01) == 2
    _check_c2(su, np.arange(0.0, su.duration_s, DT), tol_v=5e-3, tol_a=0.5)


def test_stop_request_blends_to_rest_without_a_jump() -> None:
    traj = T.build_trajectory("gait", NAMES, np.zeros(len(NAMES)), duration_s=30.0)
    q_a, qd_a, _ = traj.sample(5.0)
    traj.request_end(5.0)
    q_b, qd_b, _ = traj.sample(5.0)
    assert np.allclose(q_a, q_b) and np.allclose(qd_a, qd_b)
    assert traj.duration_s == pytest.approx(5.0 + traj.blend_out_s)
    _check_c2(traj, np.arange(4.0, traj.duration_s + 0.2, DT), tol_v=5e-3, tol_a=0.5)


def test_playback_clock_pauses_smoothly() -> None:
    clock = T.PlaybackClock(ramp_s=0.5)
    g = T.PeriodicGait(("right_knee_flexion",))
    qd_prev = None
    for i in range(1500):
        if i == 300:
            clock.set_rate(0.0)
        clock.advance(DT)
        _, qd, qdd = g.sample(clock.tau_s)
        clock.apply(qd, qdd)
        if qd_prev is not None:
            assert abs(qd[0] - qd_prev) < 0.05  # bounded change of speed per tick
        qd_prev = qd[0]
    assert clock.rate == 0.0 and qd_prev == 0.0


def test_bad_inputs_are_refused_with_the_field_named() -> None:
    with pytest.raises(ValueError, match="speed"):
        T.PeriodicGait(NAMES, speed="Jogging")
    with pytest.raises(ValueError, match="period_s"):
        T.PeriodicGait(NAMES, period_s=float("nan"))
    with pytest.raises(ValueError, match="trajectory"):
        T.build_trajectory("dance", NAMES, np.zeros(len(NAMES)))
    with pytest.raises(ValueError, match="finite"):
        T.exercise(NAMES, np.zeros(len(NAMES)), [{"right_knee_flexion": float("inf")}])
