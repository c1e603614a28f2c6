"""``SimulatedExo.advance_many``: C-stepped chunks (``mujoco.rollout``) against the per-tick
path, and the per-tick path's own cheap checks (diverged state)."""

from __future__ import annotations

import numpy as np
import pytest

import sim

PATIENT = {"height_m": 1.70, "mass_kg": 70.0}


def _run(exo: sim.SimulatedExo, fast: bool, seconds: float, chunk: int = 10) -> np.ndarray:
    rows = []
    for _ in range(int(round(seconds / exo.dt_s / chunk))):
        if fast:
            exo.advance_many(chunk)
        else:
            for _ in range(chunk):
                exo.advance()
        s = exo.read()
        rows.append(np.concatenate([[s.t_s], s.q_rad, s.qd_rad_s, s.grf_n, s.tau_patient_nm]))
    return np.array(rows)


def _pair(device: str, scenario: str, seconds: float, tau: float = 0.0, **kw: object):
    out = []
    for fast in (False, True):
        exo = sim.SimulatedExo(device, PATIENT, scenario, visuals=False, **kw)
        exo.start()
        exo.command(np.full(len(exo.actuated_joint_names), tau))
        out.append(_run(exo, fast, seconds))
    return out[0], out[1], len(exo.joint_names)


@pytest.mark.parametrize(
    "kw",
    [{}, {"intent_variability_rad": 0.05}, {"intent": "gait"}, {"intent": "none"}],
    ids=["hold", "hold+variability", "gait", "none"],
)
def test_without_belt_or_couplings_it_is_the_per_tick_trajectory_exactly(kw: dict) -> None:
    """Suspended treadmill-3dof, a held device torque, the patient holding its pose (with
    seeded variability: the same draws in the same order), walking in the air or limp:
    nothing differs between the paths, so the states at the chunk ends are bit-identical."""
    tick, fast, _ = _pair("treadmill-3dof", "suspended", 0.5, tau=20.0, **kw)
    assert np.array_equal(tick, fast)
    assert np.ptp(tick[:, 1:4], axis=0).max() > 0.01  # it moved (20 N·m against the hold)


@pytest.mark.parametrize("pace", [False, True])
def test_walker_on_the_belt_follows_the_per_tick_path(pace: bool) -> None:
    """The transparent-device walker (patient's gait, belt, contacts) for 2 s: the belt servo
    is the only difference. Measured: ≤ 0.003° in the first 0.5 s, ≤ 0.1° over 2 s (a 1e-9 rad
    nudge of the per-tick path's initial state alone moves it 0.13° in 0.5 s)."""
    kw = {"gait_speed": "Free"} if pace else {}
    tick, fast, n = _pair("treadmill-3dof", "treadmill", 2.0, **kw)
    assert np.array_equal(tick[:, 0], fast[:, 0])  # same clock
    dq = np.degrees(np.abs(tick[:, 1 : 1 + n] - fast[:, 1 : 1 + n]))
    assert dq[:50].max() < 0.02
    assert dq.max() < 0.5
    grf_t, grf_f = tick[:, 1 + 2 * n : 3 + 2 * n], fast[:, 1 + 2 * n : 3 + 2 * n]
    assert grf_t.max() > 300.0 and grf_t[:, 0].min() < 20.0  # it walks: loads and unloads
    assert np.abs(grf_t[:50] - grf_f[:50]).max() < 10.0  # N, first 0.5 s


def test_hemiplegic_walker_follows_the_per_tick_path() -> None:
    """Measured 0.005° at 0.2 s, 0.27° at 1 s; this weak-legged walker is chaotic (a 1e-9 rad
    nudge of the per-tick path moves it 0.4° by 0.2 s, 20° by 1 s)."""
    tick, fast, n = _pair("hemiplegic-2dof", "hemiplegic", 1.0)
    dq = np.degrees(np.abs(tick[:, 1 : 1 + n] - fast[:, 1 : 1 + n]))
    assert dq[:20].max() < 0.05
    assert dq.max() < 2.0


def test_full_7dof_couplings_re_expanded_between_chunks() -> None:
    tick, fast, n = _pair("full-7dof", "treadmill", 1.0)
    dq = np.degrees(np.abs(tick[:, 1 : 1 + n] - fast[:, 1 : 1 + n]))
    assert dq.max() < 0.2


def test_advance_many_is_deterministic_and_matches_the_clock() -> None:
    a = sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill", seed=3, visuals=False)
    b = sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill", seed=3, visuals=False)
    for exo in (a, b):
        exo.advance_many(137)  # chunks of FAST_CHUNK_MAX_TICKS and a remainder
    assert a.t_s == b.t_s == a.data.time
    assert abs(a.t_s - 0.137) < 1e-12
    assert np.array_equal(a.read().q_rad, b.read().q_rad)


@pytest.mark.parametrize(
    ("scenario", "kw"),
    [
        ("treadmill", {"spasticity": 0.5}),
        ("treadmill", {"fatigue_per_min": 0.1}),
        ("overground", {}),
    ],
)
def test_advance_many_refuses_per_tick_python_effects(scenario: str, kw: dict) -> None:
    exo = sim.SimulatedExo("treadmill-3dof", PATIENT, scenario, **kw)
    with pytest.raises(ValueError, match="per-tick"):
        exo.advance_many(10)
    with pytest.raises(ValueError):
        sim.SimulatedExo("treadmill-3dof", PATIENT, "suspended").advance_many(0)


@pytest.mark.parametrize("first_tick", [True, False])
@pytest.mark.parametrize("fast", [False, True])
def test_a_diverged_state_is_a_nan_state_fault_and_an_estop(first_tick: bool, fast: bool) -> None:
    exo = sim.SimulatedExo("treadmill-3dof", PATIENT, "suspended")
    exo.start()
    if not first_tick:
        for _ in range(20):
            exo.advance()
        assert exo.read().faults == ()
    exo.data.qvel[0] = 1e12  # beyond MuJoCo's bound: it resets the state
    if fast:
        exo.advance_many(5)
    else:
        exo.advance()
    faults = exo.read().faults
    assert [f.code for f in faults] == ["nan_state"] and exo.estopped
    for _ in range(5):
        exo.advance()  # the clock is back in step: no second fault
    assert exo.read().faults == ()
