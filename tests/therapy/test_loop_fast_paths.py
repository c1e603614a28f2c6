"""The control loop's fast paths give what the plain computations give.

Each fast path (fused state check, cycle table and planned blend segments, one-product CTC
feedback, in-place friction, restarted plan, block mass matrices) is checked against the
straightforward computation it replaces, on random inputs or a real session.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.therapy.test_loop_plant import ChainPlant
from therapy.control import ComputedTorque, ControlState, Reference, device_model
from therapy.control.model import DecimatedModel
from therapy.devices import load_device
from therapy.friction import FrictionParams, StribeckFriction
from therapy.loop import build_kernel, control_tick
from therapy.modes import Transparency
from therapy.plan import SessionPlan
from therapy.safety import SafetyConfig, SafetySupervisor, SupervisorState
from therapy.telemetry import Telemetry

PATIENT = {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "right"}
PROFILE = load_device("treadmill-3dof")
ACT = PROFILE.actuated_joint_names()


def _exact_state_ok(sv: SafetySupervisor, q: np.ndarray, qd: np.ndarray) -> bool:
    """The plain test the fast path must agree with: inside the range, at most the speed at
    which the governor acts (above it the full path slows the joint or faults)."""
    c = sv.config
    v_gov = c.max_speed_rad_s * c.speed_governor_factor
    return bool(
        np.all(np.isfinite(q))
        and np.all(np.isfinite(qd))
        and np.all(q >= c.rom_lo_rad)
        and np.all(q <= c.rom_hi_rad)
        and np.all(np.abs(qd) <= v_gov)
    )


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    frac=st.lists(st.floats(0.0, 1.0), min_size=12, max_size=12),
    special=st.one_of(st.none(), st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300])),
    where=st.integers(0, 11),
    edge=st.integers(0, 5),
    side=st.sampled_from(["q_lo", "q_hi", "qd_lo", "qd_hi"]),
    offset=st.one_of(st.integers(-3, 3), st.sampled_from([-1e-6, 1e-6, -1e-10, 1e-10])),
)
def test_fused_state_check_never_accepts_what_the_exact_test_refuses(
    frac: list[float],
    special: float | None,
    where: int,
    edge: int,
    side: str,
    offset: float,
) -> None:
    sv = SafetySupervisor(SafetyConfig.from_profile(PROFILE, ACT))
    c = sv.config
    v_gov = c.max_speed_rad_s * c.speed_governor_factor
    f = np.array(frac)
    q = c.rom_lo_rad + f[:6] * (c.rom_hi_rad - c.rom_lo_rad)  # inside the range ...
    qd = (2.0 * f[6:] - 1.0) * v_gov  # ... and below the governor's speed
    # one value at (ulps or a hair around) its limit: the fused test's rounding must not admit it
    x, lim = {
        "q_lo": (q, c.rom_lo_rad[edge]),
        "q_hi": (q, c.rom_hi_rad[edge]),
        "qd_lo": (qd, -v_gov[edge]),
        "qd_hi": (qd, v_gov[edge]),
    }[side]
    x[edge] = lim
    if isinstance(offset, int):
        for _ in range(abs(offset)):
            x[edge] = np.nextafter(x[edge], math.inf if offset > 0 else -math.inf)
    else:
        x[edge] = lim + offset
    if special is not None:
        (q if where < 6 else qd)[where % 6] = special
    exact = _exact_state_ok(sv, q, qd)
    sv.check_state(0.001, q, qd)
    if exact:  # accepted as inside: no fault, no soft limit
        assert sv.state == SupervisorState.RUNNING and not sv.events and not sv._outside
    else:  # refused: a fault, or the full path saw it outside the range or above the
        # governor's speed (the soft limits act)
        assert sv.events or sv._outside or sv.state != SupervisorState.RUNNING


def test_fused_state_check_on_the_stacked_layout_checks_the_extra_joints() -> None:
    sv = SafetySupervisor(SafetyConfig.from_profile(PROFILE, ACT))
    n = len(ACT)
    w = np.zeros((2, n + 2))  # [q, 2 extra; q̇, 2 extra]
    sv.check_state(0.001, w[0, :n], w[1, :n], 0.0, w[0], w[1], stacked=w.reshape(-1))
    assert sv.state == SupervisorState.RUNNING and not sv._outside
    w[1, n + 1] = math.nan  # an unactuated joint's speed
    sv.check_state(0.002, w[0, :n], w[1, :n], 0.0, w[0], w[1], stacked=w.reshape(-1))
    assert sv.state == SupervisorState.TORQUE_OFF and sv.events[-1].code == "nan_state"
    with pytest.raises(ValueError, match="stacked"):
        SafetySupervisor(sv.config).check_state(
            0.0, w[0, :n], w[1, :n], stacked=np.zeros(2 * n + 1)
        )


def test_fused_state_check_with_the_extra_joints_last_agrees_with_the_default_layout() -> None:
    """``extra_last`` ([q, q̇, q_extra, q̇_extra], the kernel's layout: its actuated part is one
    contiguous (2, n) block) accepts and refuses exactly what the default layout does."""
    rng = np.random.default_rng(5)
    cfg = SafetyConfig.from_profile(PROFILE, ACT)
    n = len(ACT)
    v_fault = cfg.max_speed_rad_s * cfg.speed_fault_factor
    for k in range(300):
        q = rng.uniform(cfg.rom_lo_rad - 0.05, cfg.rom_hi_rad + 0.05)
        qd = rng.uniform(-1.1, 1.1, n) * v_fault
        extra = rng.normal(size=(2, 2))
        if k % 7 == 0:
            extra[rng.integers(2), rng.integers(2)] = rng.choice([math.nan, math.inf])
        if k % 3 == 0:  # mostly inside: the fast path's accept
            q = np.clip(q, cfg.rom_lo_rad, cfg.rom_hi_rad)
            qd = np.clip(qd, -v_fault, v_fault)
        default = np.concatenate([q, extra[0], qd, extra[1]])
        last = np.concatenate([q, qd, extra[0], extra[1]])
        a, b = SafetySupervisor(cfg), SafetySupervisor(cfg)
        qa, qda = np.concatenate([q, extra[0]]), np.concatenate([qd, extra[1]])
        a.check_state(0.001, q, qd, 0.0, qa, qda, stacked=default)
        b.check_state(0.001, q, qd, 0.0, qa, qda, stacked=last, extra_last=True)
        assert (a.state, a._outside, [e.code for e in a.events]) == (
            b.state,
            b._outside,
            [e.code for e in b.events],
        )


def test_stacked_state_and_reference_errors_equal_the_separate_ones() -> None:
    rng = np.random.default_rng(3)
    m = device_model(load_device("full-7dof"), PATIENT)
    lim = np.full(m.n, 1e4)
    a, b = ComputedTorque(lim, m, kp=500.0, kd=10.0), ComputedTorque(lim, m, kp=500.0, kd=10.0)
    q_ref = rng.normal(size=(5, m.n)) * 0.2
    a.prepare_block(q_ref, q_ref * 0.5, q_ref * 0.1)
    b.prepare_block(q_ref, q_ref * 0.5, q_ref * 0.1)
    for i in range(5):
        s_st = ControlState.zeros(m.n)
        s_st.stacked[...] = rng.normal(size=(2, m.n)) * 0.2  # type: ignore[index]
        plain = ControlState(s_st.q_rad.copy(), s_st.qd_rad_s.copy())
        r_st = Reference.on(np.stack([q_ref[i], q_ref[i] * 0.5, q_ref[i] * 0.1]))
        r_plain = Reference(q_ref[i].copy(), q_ref[i] * 0.5, q_ref[i] * 0.1)
        ta, tb = a.compute(s_st, r_st, 1e-3), b.compute(plain, r_plain, 1e-3)
        # [M·Kp | M·Kd]·[e; ė] + τ_ff equals M·(Kp e + Kd ė) + τ_ff
        v = 500.0 * (r_plain.q_rad - plain.q_rad) + 10.0 * (r_plain.qd_rad_s - plain.qd_rad_s)
        textbook = m.mass_matrix(q_ref[0]) @ v + m.inverse_dynamics(
            q_ref[i], q_ref[i] * 0.5, q_ref[i] * 0.1
        )
        assert np.allclose(ta, tb, rtol=1e-12, atol=1e-9)
        assert np.allclose(ta, textbook, rtol=1e-9, atol=1e-8)


def test_block_mass_matrices_equal_one_at_a_time() -> None:
    for name in ("full-7dof", "treadmill-3dof", "hemiplegic-2dof"):
        m = device_model(load_device(name), PATIENT)
        q = np.random.default_rng(1).normal(size=(7, m.n)) * 0.3
        block = m.mass_matrix(q)
        assert block.shape == (7, m.n, m.n)
        for i in range(7):
            assert np.allclose(block[i], m.mass_matrix(q[i]), rtol=1e-12, atol=1e-12)


def test_transparency_in_place_friction_equals_the_friction_model() -> None:
    rng = np.random.default_rng(0)
    n = 5
    fr = StribeckFriction(
        [FrictionParams(2.0 + i, 1.0 + 0.5 * i, 0.3 * i, 0.05 + 0.02 * i) for i in range(n)]
    )
    arm = rng.uniform(0.0, 1.0, n)
    fast = Transparency(n, None, friction=fr.torque_nm, armature_kgm2=arm)
    plain = Transparency(n, None, friction=lambda w: fr.torque_nm(w), armature_kgm2=arm)
    assert fast._stribeck is not None and plain._stribeck is None
    sf, sp = ControlState.zeros(n), ControlState.zeros(n)
    for _ in range(500):
        qd = rng.normal(size=n)
        sf.qd_rad_s[:] = qd
        sp.qd_rad_s[:] = qd
        tf, tp = fast.compute(sf, 1e-3).copy(), plain.compute(sp, 1e-3).copy()
        assert np.allclose(tf, tp, rtol=1e-11, atol=1e-9)
    fast.reset()
    plain.reset()
    sf.qd_rad_s[:] = 0.3
    sp.qd_rad_s[:] = 0.3
    assert np.allclose(fast.compute(sf, 1e-3), plain.compute(sp, 1e-3), rtol=1e-12)


def test_decimated_models_with_a_phase_evaluate_in_different_ticks() -> None:
    calls: list[tuple[str, int]] = []

    class Counting:
        n = 2
        friction = None
        armature_kgm2 = np.zeros(2)

        def __init__(self, name: str) -> None:
            self.name, self.tick = name, 0

        def gravity_torque(self, q: np.ndarray) -> np.ndarray:
            calls.append((self.name, self.tick))
            return np.asarray(q, dtype=float) * 2.0

    a, b = Counting("a"), Counting("b")
    da, db = DecimatedModel(a, 10), DecimatedModel(b, 10, phase=5)  # type: ignore[arg-type]
    for t in range(40):
        a.tick = b.tick = t
        q = np.array([0.01 * t, -0.02 * t])
        ga, gb = da.gravity_torque(q), db.gravity_torque(q)
        # both follow a linear G exactly once two evaluations are known (extrapolation)
        if t >= 16:
            assert np.allclose(ga, 2.0 * q) and np.allclose(gb, 2.0 * q)
    ta = {t for n, t in calls if n == "a"}
    tb = {t for n, t in calls if n == "b"}
    assert ta == {0, 10, 20, 30} and tb == {0, 5, 15, 25, 35}
    with pytest.raises(ValueError, match="phase"):
        DecimatedModel(a, 10, phase=10)  # type: ignore[arg-type]


def _kernel(device: str, **kw: object) -> tuple[Any, ChainPlant]:
    plant = ChainPlant(device)
    spec = SessionPlan(device=device, scenario="suspended", patient=PATIENT, **kw)  # type: ignore[arg-type]
    k = build_kernel(
        spec,
        load_device(device),
        joint_names=plant.joint_names,
        actuated_joint_names=plant.actuated_joint_names,
    )
    return k, plant


def test_warm_kernel_restarts_the_gait_plan_exactly_as_a_fresh_plan() -> None:
    k, plant = _kernel("treadmill-3dof", duration_s=8.0)
    assert k.warm and k._table is not None
    q0 = np.linspace(-0.1, 0.2, len(plant.actuated_joint_names))
    qd0 = np.linspace(0.3, -0.2, len(plant.actuated_joint_names))
    restarted = k._plan(q0, qd0)
    fresh = k._trajectory_factory(q0.copy(), qd0.copy())
    t = np.linspace(-0.001, 8.0, 3001)
    n = len(q0)
    a = [np.empty((t.size, n)) for _ in range(3)]
    b = [np.empty((t.size, n)) for _ in range(3)]
    restarted.sample_block(t, *a)
    fresh.sample_block(t, *b)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y)
    assert (restarted.end_s, restarted.blend_out_s) == (fresh.end_s, fresh.blend_out_s)


@pytest.mark.parametrize("device", ["treadmill-3dof", "full-7dof"])
def test_table_and_planned_segments_give_the_references_a_sampled_block_gives(
    device: str,
) -> None:
    """A session with cycle table and blend segments vs the same session with neither (every
    block sampled and its feed-forward computed on the spot): same references, same torque."""
    fast, plant_a = _kernel(device, duration_s=6.0)
    slow, plant_b = _kernel(device, duration_s=6.0)
    slow._plan_segments = lambda traj: None
    slow._period_table = lambda *a: None
    ta, tb = Telemetry(fast.columns), Telemetry(slow.columns)
    for _ in range(6000):
        cmd_a, info = control_tick(fast, plant_a.read(), 0.0, ta.next_row())
        cmd_b, _ = control_tick(slow, plant_b.read(), 0.0, tb.next_row())
        assert np.allclose(cmd_a, cmd_b, rtol=1e-8, atol=1e-7)
        plant_a.command(cmd_a)
        plant_b.command(cmd_b)
        plant_a.advance()
        plant_b.advance()
        if info.finished:
            break
    # (full-7dof on this plant e-stops at 1.3 s on an ankle speed fault; the blocks filled while
    # held count too, so the number depends on how soon the hold settles: ≥ 10)
    assert fast.blocks_from_table > 5 and fast.blocks_from_segments >= 10
    assert slow.blocks_from_table == 0 and slow.blocks_from_segments == 0
    ca, cb = ta.as_columns(), tb.as_columns()
    for j in plant_a.actuated_joint_names:
        assert np.allclose(ca[f"q_ref_rad.{j}"], cb[f"q_ref_rad.{j}"], rtol=0, atol=1e-9)
        assert np.allclose(ca[f"qd_ref_rad_s.{j}"], cb[f"qd_ref_rad_s.{j}"], rtol=0, atol=1e-6)


def test_first_tick_of_a_warm_kernel_plans_no_table() -> None:
    k, plant = _kernel("full-7dof", duration_s=30.0)
    table = k._table
    control_tick(k, plant.read(), 0.0, Telemetry(k.columns).next_row())
    assert k._table is table and k.trajectory.inner is table.inner
    assert len(k._segments) == 2


def test_telemetry_made_ahead_is_all_nan_and_keeps_every_row() -> None:
    tel = Telemetry(("a", "b"), block_rows=8)
    for i in range(20):
        if i % 3 == 0:
            tel.prepare(3)
        row = tel.next_row()
        assert np.all(np.isnan(row))
        row[0] = i
    a = tel.array()
    assert (
        a.shape == (20, 2) and np.array_equal(a[:, 0], np.arange(20)) and np.all(np.isnan(a[:, 1]))
    )


def test_deferred_reference_acceptance_hands_the_supervisor_every_last_reference() -> None:
    """`control_tick` hands a clean block's reference to the supervisor only when it is read
    (the next block's check, a limited reference, a command): at each of those points the
    supervisor holds exactly the reference of the tick before, as with one call a tick."""
    k, plant = _kernel("treadmill-3dof", duration_s=6.0)
    sv = k.supervisor
    tel = Telemetry(k.columns)
    seen_fills = 0
    fill = k._fill_block

    def checked_fill(q: np.ndarray) -> None:
        nonlocal seen_fills
        if k.tick_index:  # the block's check reads the last tick's reference
            assert np.array_equal(sv._ref_prev, last_ref)
            seen_fills += 1
        fill(q)

    k._fill_block = checked_fill  # type: ignore[method-assign]
    last_ref = np.full(len(k.actuated_joint_names), np.nan)
    for i in range(1500):
        if i == 700:  # a command reads it too (pause: the clock slows, blocks refill)
            k.apply_command("pause", plant.read().t_s, {})
            assert np.array_equal(sv._ref_prev, last_ref)
        if i == 1100:
            k.apply_command("resume", plant.read().t_s, {})
            assert np.array_equal(sv._ref_prev, last_ref)
        cmd, info = control_tick(k, plant.read(), 0.0, tel.next_row())
        last_ref = k.ref.q_rad.copy()
        plant.command(cmd)
        plant.advance()
        assert not info.finished
    k.flush_reference()
    assert np.array_equal(sv._ref_prev, last_ref)
    assert seen_fills >= 5 and k.blocks_filled > 5


def test_telemetry_columns_equal_the_rows_across_blocks() -> None:
    tel = Telemetry(("a", "b", "c"), block_rows=4)
    for i in range(10):  # two full blocks and a part
        tel.next_row()[:] = (i, -2.0 * i, np.nan if i == 5 else 3.0 * i)
    cols, rows = tel.as_columns(), tel.array()
    assert list(cols) == ["a", "b", "c"]
    for j, name in enumerate(("a", "b", "c")):
        assert cols[name].flags.c_contiguous and cols[name].shape == (10,)
        assert np.array_equal(cols[name], rows[:, j], equal_nan=True)
    assert Telemetry(("x",)).as_columns()["x"].shape == (0,)
