"""The treadmill walker (paper 000's robot): heel strike, double-hump stance, toe-off."""

from __future__ import annotations

import numpy as np
import pytest

import sim
from tests.sim._walk import Run, stances, track
from therapy.device import TAXEL_NAMES
from therapy.gait import gait_metrics

SETTLE = 2000  # samples (2 s) before the gait is periodic


@pytest.fixture(scope="module")
def walk() -> tuple[sim.SimulatedExo, Run]:
    # normal cadence (Schwartz "Free", 1.14 s stride), 30 % body-weight support, 0.6 m/s belt;
    # the simulated patient tracks the curve at full strength and the device helps (PD)
    exo = sim.SimulatedExo("treadmill-3dof", {"height_m": 1.70, "mass_kg": 70.0}, "treadmill")
    return exo, track(exo, 7.0)


def test_stance_is_55_to_65_pct_of_the_cycle(walk: tuple[sim.SimulatedExo, Run]) -> None:
    exo, run = walk
    m = gait_metrics(run.grf_n[SETTLE:, 0], run.grf_n[SETTLE:, 1], 1.0 / exo.dt_s)
    assert m["strides_left"] >= 3 and m["strides_right"] >= 3
    assert 55.0 <= m["stance_pct_left"] <= 65.0
    assert 55.0 <= m["stance_pct_right"] <= 65.0
    assert m["cadence_steps_per_min"] == pytest.approx(120.0 / 1.14, rel=0.03)
    assert m["double_support_pct"] > 0.0  # walking, not running


@pytest.mark.parametrize("foot", [0, 1])
def test_heel_strike_double_hump_toe_off(walk: tuple[sim.SimulatedExo, Run], foot: int) -> None:
    exo, run = walk
    weight_n = exo.spec.total_mass_kg * 9.81
    contacts = stances(run.grf_n[SETTLE:, foot])
    assert len(contacts) >= 3
    for a, b in contacts:
        a, b = a + SETTLE, b + SETTLE
        n = b - a
        plantar = run.plantar_n[a:b, foot]
        # heel strike: the heel takes the first 20 ms; toe-off: the hallux carries the last 20 ms
        assert TAXEL_NAMES[int(plantar[:20].sum(axis=0).argmax())] == "heel"
        assert TAXEL_NAMES[int(plantar[-20:].sum(axis=0).argmax())] == "hallux"
        # double hump: a loading peak, a mid-stance trough, a push-off peak (20 ms smoothing)
        f = np.convolve(run.grf_n[a:b, foot], np.ones(20) / 20.0, mode="same")
        first = f[: n // 2].max()
        second = f[n // 2 :].max()
        trough = f[int(np.argmax(f[: n // 2])) : n // 2 + int(np.argmax(f[n // 2 :]))].min()
        assert first > 0.6 * weight_n and second > 0.6 * weight_n
        assert trough < 0.8 * min(first, second)
        # the centre of pressure rolls from heel to toe
        cop_x = run.cop_m[a:b, foot, 0]
        assert cop_x[n // 10] < 0.0 < cop_x[-n // 10]
        assert cop_x[-n // 10] - cop_x[n // 10] > 0.5 * exo.spec.foot_length_m


def test_patient_and_device_torques_are_reported_apart(walk: tuple[sim.SimulatedExo, Run]) -> None:
    exo, run = walk
    act = [exo.joint_names.index(a) for a in exo.actuated_joint_names]
    dev = run.tau_device_nm[SETTLE:, act]
    pat = run.tau_patient_nm[SETTLE:, act]
    assert np.abs(dev).max() > 1.0 and np.abs(pat).max() > 1.0
    assert np.abs(dev - pat).max() > 1.0  # not the same signal twice
    # the harness carries about 30 % of the weight on average
    weight_n = exo.spec.total_mass_kg * 9.81
    assert run.harness_n[SETTLE:].mean() == pytest.approx(0.3 * weight_n, rel=0.25)


def test_overground_walker_moves_forward() -> None:
    """Overground, the walking patient (intent "gait") and the device PD carry the body
    forward by itself: ≈ 1 m/s at the normal cadence, both feet stepping."""
    exo = sim.SimulatedExo(
        "full-7dof", {"height_m": 1.70, "mass_kg": 70.0}, "overground", intent="gait"
    )
    run = track(exo, 6.0)
    assert exo.warnings() == {}
    x = float(exo.data.qpos[0])  # the free pelvis's forward position
    assert 0.6 * 5.0 < x < 1.6 * 6.0  # 0.6 … 1.6 m/s after the first second
    m = gait_metrics(run.grf_n[SETTLE:, 0], run.grf_n[SETTLE:, 1], 1.0 / exo.dt_s)
    assert m["strides_left"] >= 2 and m["strides_right"] >= 2
    assert 45.0 < m["stance_pct_left"] < 75.0 and 45.0 < m["stance_pct_right"] < 75.0
