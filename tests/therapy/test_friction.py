"""Friction: paper 002's Stribeck model (56)–(58) and the LuGre model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from therapy.devices import load_device
from therapy.friction import FrictionParams, LuGreFriction, StribeckFriction

P = FrictionParams(
    breakaway_torque_nm=10.0,
    coulomb_torque_nm=7.5,
    viscous_nm_s_per_rad=5.0,
    breakaway_speed_rad_s=0.01,
    lugre_sigma0_nm_per_rad=1.0e5,
    lugre_sigma1_nm_s_per_rad=300.0,
)


def test_static_friction_peaks_at_the_breakaway_speed() -> None:
    f = StribeckFriction(P)
    w = np.linspace(1e-5, 0.2, 200_001)
    t = f.torque_nm(w) - P.viscous_nm_s_per_rad * w  # the velocity-independent part
    i = int(np.argmax(t))
    assert w[i] == pytest.approx(P.breakaway_speed_rad_s, rel=0.01)
    assert t[i] == pytest.approx(P.breakaway_torque_nm, rel=1e-6)
    # full torque at breakaway = T_brk + f·ω_brk (tanh(10) = 1 - 4e-9)
    assert float(f.torque_nm(P.breakaway_speed_rad_s)) == pytest.approx(
        P.breakaway_torque_nm + P.viscous_nm_s_per_rad * P.breakaway_speed_rad_s, rel=1e-6
    )
    # far from breakaway: Coulomb + viscous
    assert float(f.torque_nm(2.0)) == pytest.approx(7.5 + 10.0, rel=1e-9)


def test_static_friction_is_continuous_through_zero() -> None:
    f = StribeckFriction(P)
    w = np.linspace(-0.05, 0.05, 100_001)
    t = f.torque_nm(w)
    assert float(f.torque_nm(0.0)) == 0.0
    # Lipschitz: the steepest slope is at 0: T_C/ω_Coul + √(2e)(T_brk−T_C)/ω_St + f
    slope = 7.5 / 0.001 + math.sqrt(2 * math.e) * 2.5 / (0.01 * math.sqrt(2)) + 5.0
    assert np.max(np.abs(np.diff(t))) <= slope * (w[1] - w[0]) * 1.0001


@settings(max_examples=60, deadline=None)
@given(w=st.floats(-50.0, 50.0, allow_nan=False))
def test_static_friction_is_odd_and_dissipative(w: float) -> None:
    f = StribeckFriction(P)
    tp, tn = float(f.torque_nm(w)), float(f.torque_nm(-w))
    assert tp == pytest.approx(-tn, abs=1e-12)
    assert tp * w >= 0.0  # always opposes motion: friction power ≥ 0


def test_vectorised_over_joints_equals_per_joint() -> None:
    params = [j.friction for j in load_device("full-7dof").joints]
    f = StribeckFriction(params)
    w = np.linspace(-1, 1, len(params))
    together = f.torque_nm(w)
    alone = [float(StribeckFriction(p).torque_nm(x)) for p, x in zip(params, w, strict=True)]
    assert np.allclose(together, alone)
    traj = np.tile(w, (5, 1))
    assert f.torque_nm(traj).shape == (5, len(params))


def test_lugre_steady_state_matches_its_formula_and_the_stribeck_model() -> None:
    lugre = LuGreFriction([P, P])
    stribeck = StribeckFriction([P, P])
    for v in (0.003, 0.01, 0.04, 0.2, 1.0, -0.02, -3.0):
        lugre.reset()
        w = np.array([v, -v])
        for _ in range(2000):
            t = lugre.step(w, 1e-3)
        assert np.allclose(t, lugre.steady_state_torque_nm(w), rtol=1e-9, atol=1e-9)
        if abs(v) >= 4 * P.breakaway_speed_rad_s:
            # same Coulomb and viscous levels; the Stribeck dips differ only at low speed
            assert np.allclose(t, stribeck.torque_nm(w), atol=0.005 * P.breakaway_torque_nm)
    # both start sliding at the breakaway torque
    assert np.allclose(lugre.g_nm(np.zeros(2)), P.breakaway_torque_nm)


def test_lugre_presliding_is_a_stiff_spring() -> None:
    lugre = LuGreFriction(P)
    dt = 1e-4
    v = 1e-4  # creep: 1e-6 rad moved in 100 steps
    for _ in range(100):
        t = lugre.step(v, dt)
    x = v * dt * 100
    # far below breakaway, z ≈ displacement, torque ≈ σ0·x + σ1·v + f·v
    expected = P.lugre_sigma0_nm_per_rad * x + (300.0 + 5.0) * v
    assert float(t) == pytest.approx(expected, rel=0.02)
    # holding still keeps the bristle torque (stiction), no drift
    held = lugre.step(0.0, 0.01)
    assert float(held) == pytest.approx(P.lugre_sigma0_nm_per_rad * float(lugre.z))


def test_lugre_is_stable_at_large_steps() -> None:
    lugre = LuGreFriction(P)
    rng = np.random.default_rng(0)
    for v in rng.uniform(-2, 2, 500):
        t = lugre.step(v, 0.01)
        assert abs(float(t)) <= P.breakaway_torque_nm + (300.0 + 5.0) * 2.0 + 1e-9
        assert abs(float(lugre.z)) <= P.breakaway_torque_nm / P.lugre_sigma0_nm_per_rad + 1e-12


def test_friction_params_are_validated() -> None:
    with pytest.raises(ValueError, match="coulomb_torque_nm"):
        FrictionParams(1.0, 2.0, 0.0, 0.01)
    with pytest.raises(ValueError, match="viscous_nm_s_per_rad"):
        FrictionParams(1.0, 0.5, -1.0, 0.01)
    with pytest.raises(ValueError, match="breakaway_speed_rad_s"):
        FrictionParams(1.0, 0.5, 0.0, 0.0)
    with pytest.raises(ValueError, match="dt_s"):
        LuGreFriction(P).step(0.1, 0.0)


def test_thesis_device_friction_peaks_at_ten_percent_of_peak_torque() -> None:
    for j in load_device("full-7dof").joints:
        if j.actuator is None:
            continue
        assert j.friction.breakaway_torque_nm == pytest.approx(0.1 * j.actuator.peak_torque_nm)
        assert j.friction.viscous_nm_s_per_rad == 5.0
        assert j.friction.breakaway_speed_rad_s == 0.01
