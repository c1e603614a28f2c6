"""The session engine on the simulator: e-stops, commands while running, live mode changes,
stepping for the backend worker, and the plan of a belt-adapted session's own slow-down."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from therapy.codes import MODE_CODES
from therapy.commands import Command
from therapy.devices import load_device
from therapy.engine import SessionEngine, compile_session, run_headless
from therapy.loop import build_kernel
from therapy.metrics import session_report
from therapy.plan import SessionPlan
from therapy.safety import FAULT_CODES, GOVERNOR_RATE_FACTOR

sim = pytest.importorskip("sim")
PATIENT = {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "right"}


def _sim_kernel(device: str = "treadmill-3dof", **spec_kw: Any) -> tuple[Any, Any]:
    spec = SessionPlan(device=device, scenario="suspended", patient=PATIENT, **spec_kw)
    exo = sim.SimulatedExo(device, patient=PATIENT, scenario="suspended", seed=0, intent="none")
    k = build_kernel(
        spec,
        load_device(device),
        joint_names=exo.joint_names,
        actuated_joint_names=exo.actuated_joint_names,
    )
    return k, exo


def test_estop_category_1_brings_every_joint_to_rest_within_the_stop_time_and_holds() -> None:
    stop_time = 0.8
    k, exo = _sim_kernel(duration_s=8.0, parameters={"estop_at_s": 2.5, "stop_time_s": stop_time})
    res = run_headless(SessionEngine(k, exo))
    assert res.estop_requested_at_s is not None
    t_stop = res.estop_requested_at_s
    assert res.status == "estopped" and t_stop == pytest.approx(2.5, abs=2e-3)
    cols = res.telemetry.as_columns()
    t = cols["t_s"]
    after = t >= t_stop + stop_time
    speeds = np.max([np.abs(cols[f"qd_rad_s.{j}"]) for j in exo.joint_names], axis=0)
    assert speeds[(t > 2.0) & (t < 2.5)].max() > 0.5  # it was walking
    assert np.all(speeds[after] < 0.01)  # at rest within the stop time ...
    assert t[-1] - (t_stop + stop_time) > 2.0  # ... and held for the rest of the record
    assert np.all(cols["mode"][after] == MODE_CODES["estop"])
    assert np.all(cols["fault"][after] == FAULT_CODES["estop"])
    rep = session_report(cols, estop_at_s=res.estop_requested_at_s)
    assert rep["estop_stop_time_s"] is not None and rep["estop_stop_time_s"] <= stop_time
    assert [e.code for e in res.events] == ["estop"]
    # the exo is rigidly bound to the limb: the interaction torque is the patient's own
    for j in exo.joint_names:
        ti = cols[f"tau_interaction_nm.{j}"]
        assert np.all(np.isfinite(ti)) and np.array_equal(ti, cols[f"tau_patient_nm.{j}"])
    for j in exo.actuated_joint_names:
        assert isinstance(rep["joints"][j]["interaction_torque_rms_nm"], float)


def test_estop_category_0_turns_the_torque_off_at_once() -> None:
    k, exo = _sim_kernel(duration_s=5.0, parameters={"estop_at_s": 1.0, "estop_category": 0})
    res = run_headless(SessionEngine(k, exo))
    cols = res.telemetry.as_columns()
    assert res.status == "estopped" and exo.estopped
    last = {j: cols[f"tau_device_nm.{j}"][-1] for j in exo.actuated_joint_names}
    assert all(v == 0.0 for v in last.values())
    assert cols["t_s"][-1] == pytest.approx(1.0, abs=2e-3)


def test_commands_while_running_pause_resume_stop_and_set() -> None:
    k, exo = _sim_kernel(
        duration_s=30.0, mode="active-assist", parameters={"guidance_pct": 80.0, "adaptive": False}
    )
    engine = SessionEngine(k, exo)
    # refused at once, naming the field or the command
    with pytest.raises(ValueError, match="guidance_pct"):
        engine.set_parameters({"guidance_pct": float("nan")})
    with pytest.raises(ValueError, match="command"):
        engine.command("jump")
    commands = [  # 1 ms ticks from t = 0: each applies before the tick at its time
        Command(2000, "pause"),
        Command(3500, "resume"),
        Command(3500, "set_parameters", {"guidance_pct": 30.0}),
        Command(4000, "set_parameters", {"guidance_pct": 500.0}),  # out of range: refused
        Command(4000, "set_parameters", {"phase_offset": 0.5}),  # valid value, wrong mode
        Command(5000, "stop"),
    ]
    res = run_headless(engine, commands=commands)
    assert res.status == "stopped" and res.duration_s < 9.0
    cols = res.telemetry.as_columns()
    t = cols["t_s"]
    qd_ref = np.array([cols[f"qd_ref_rad_s.{j}"] for j in exo.actuated_joint_names])
    paused = (t > 2.8) & (t < 3.5)
    assert np.abs(qd_ref[:, paused]).max() < 1e-9  # the reference stood still while paused
    assert np.abs(np.diff(qd_ref, axis=1)).max() < 0.15  # and never jumped (gait: q̈ ≲ 100)
    g = cols["guidance_pct"]
    assert g[t < 2.0].max() == pytest.approx(80.0) and g[(t > 4.9) & (t < 5.0)].max() < 80.0
    assert np.abs(np.diff(g)).max() <= 20.0 * 1e-3 + 1e-9  # ramps at ≤ 20 %/s
    errors = [err for _cmd, err in res.command_outcomes]
    assert [c for c, _err in res.command_outcomes] == commands
    assert errors[:3] == [None, None, None] and errors[5] is None, errors
    assert errors[3] is not None and "guidance_pct" in errors[3]
    assert errors[4] is not None and "phase_offset" in errors[4]
    assert np.abs(qd_ref[:, -1]).max() < 1e-3  # stopped: blended to rest


def test_mode_change_mid_session_is_smooth() -> None:
    """passive → active-resist → passive while walking: the torque never steps faster than
    the torque-rate limit, and the new mode takes over (crossfade of 1 s)."""
    exo = sim.SimulatedExo("treadmill-3dof", patient=PATIENT, scenario="suspended", intent="none")
    engine = compile_session(
        SessionPlan.from_dict(
            {
                "device": "treadmill-3dof",
                "duration_s": 6.0,
                "patient": PATIENT,
                "scenario": "suspended",
            }
        ),
        exo,
    )
    engine.start()
    cols = engine.columns
    act = [cols.index(f"tau_device_nm.{j}") for j in exo.actuated_joint_names]
    vel = [cols.index(f"qd_rad_s.{j}") for j in exo.actuated_joint_names]
    taus, modes, speeds = [], [], []
    for i in range(5000):
        if i == 2500:
            engine.set_parameters({"mode": "active-resist"})
        if i == 4000:
            engine.set_parameters({"mode": "passive"})
        row = engine.step()
        taus.append(row[act].copy())
        speeds.append(row[vel].copy())
        modes.append(row[3])
    tau = np.array(taus)
    cfg = engine.kernel.supervisor.config
    rate = cfg.tau_rate_nm_s * 1e-3
    # at the bound, except the speed governor's push-back on a joint above its speed (against
    # the motion, `GOVERNOR_RATE_FACTOR` × the bound: the governor must act within 5 ticks)
    qd = np.array(speeds)[1:]
    governed = np.abs(qd) > cfg.max_speed_rad_s * cfg.speed_governor_factor
    step = np.diff(tau, axis=0)
    against = np.sign(step) == -np.sign(qd)
    bound = np.where(governed & against, GOVERNOR_RATE_FACTOR * rate, rate)
    assert np.all(np.abs(step) <= bound + 1e-9)
    assert modes[2400] == MODE_CODES["passive"] and modes[3000] == MODE_CODES["active-resist"]
    assert modes[4500] == MODE_CODES["passive"] and engine.kernel.supervisor.active


def test_the_engine_steps_for_the_backend_worker() -> None:
    exo = sim.SimulatedExo("treadmill-3dof", patient=PATIENT, scenario="suspended", intent="none")
    engine = compile_session(
        SessionPlan.from_dict(
            {
                "device": "treadmill-3dof",
                "duration_s": 0.5,
                "patient": PATIENT,
                "scenario": "suspended",
            }
        ),
        exo,
    )
    engine.start()
    mode, fault = engine.columns.index("mode"), engine.columns.index("fault")
    row = engine.step()
    assert row.shape == (len(engine.columns),)
    assert engine.label("mode", row[mode]) == "passive" and row[fault] == 0
    for _ in range(100):
        engine.step()
    engine.set_parameters({"mode": "active"})
    engine.step()
    engine.estop(category=0)
    row = engine.step()
    assert exo.estopped  # category 0: torque off (in the same call: the test below)
    assert engine.label("mode", row[mode]) == "estop"
    assert engine.label("fault", row[fault]) == "estop"
    kinds = [e[0] for e in engine.pop_events()]
    assert "fault" in kinds and "mode_change" in kinds
    assert engine.finished and engine.outcome == "estopped"


def test_estop_category_0_makes_the_device_safe_in_the_same_call() -> None:
    exo = sim.SimulatedExo("treadmill-3dof", patient=PATIENT, scenario="suspended", intent="none")
    engine = compile_session(
        SessionPlan(device="treadmill-3dof", duration_s=0.5, patient=PATIENT, scenario="suspended"),
        exo,
    )
    engine.start()
    for _ in range(100):
        engine.step()
    engine.estop(category=0)
    assert exo.estopped


def test_a_belt_adapted_session_plans_its_own_slow_down_ahead() -> None:
    """The belt-adapted gait slows down by itself before its end: that stretch is planned in
    `warm_up` like the blend-out (a live block of references + feed-forward costs ~3 ms on
    full-7dof, i.e. late ticks at the end of every such session in the runner), with the
    references a live sampling gives."""
    from backend.services.device_factory import make_session_device

    spec = SessionPlan.from_record(
        {
            "device": "full-7dof", "mode": "passive", "trajectory": "gait", "duration_s": 12,
            "parameters": {"speed": "VerySlow", "belt_adapted": True},
            "patient": {"height_m": 1.75, "mass_kg": 72.0, "affected_side": "right",
                        "rom_rad": {}},
        }
    )  # fmt: skip
    engine = compile_session(spec, make_session_device(spec))
    k = engine.kernel
    engine.start()
    refs = []
    cols = [engine.columns.index(f"q_ref_rad.{j}") for j in k.actuated_joint_names]
    while not engine.finished:
        refs.append(engine.step(0.0)[cols].copy())
    engine.close()
    traj_stop_s = getattr(k.trajectory, "stop_s", None)
    assert traj_stop_s is not None and traj_stop_s < spec.duration_s - 1.0  # it slows down
    live = k.blocks_filled - k.blocks_from_table - k.blocks_from_segments
    assert live == 0 and k.blocks_from_segments >= 10, (live, k.blocks_from_segments)
    # the planned references are the trajectory's own samples
    traj = k.trajectory
    n = len(k.actuated_joint_names)
    ticks = np.arange(int(traj_stop_s / 1e-3), len(refs) - 10)
    q = np.empty((ticks.size, n))
    traj.sample_block(ticks * 1e-3, q, np.empty_like(q), np.empty_like(q))
    assert np.abs(np.array(refs)[ticks] - q).max() < 1e-9


def test_one_compiled_model_gives_independent_engines_with_the_same_session() -> None:
    """The Model / Data split: a `SessionModel` (checked and compiled once, frozen) makes any
    number of engines, each with its own state; two of them on two devices run the same
    session bit for bit, and stepping one does not move the other."""
    import dataclasses

    from therapy.devices import load_device
    from therapy.engine import SessionEngine, run_headless
    from therapy.loop import compile_model

    plan = SessionPlan(
        device="treadmill-3dof", duration_s=1.0, patient=PATIENT, scenario="suspended", seed=2
    )

    def exo() -> sim.SimulatedExo:
        return sim.SimulatedExo(
            "treadmill-3dof", patient=PATIENT, scenario="suspended", seed=2, intent="none"
        )

    first = exo()
    model = compile_model(
        plan,
        load_device(plan.device),
        joint_names=first.joint_names,
        actuated_joint_names=first.actuated_joint_names,
    )
    with pytest.raises(dataclasses.FrozenInstanceError):
        model.plan = plan  # type: ignore[misc]
    a = SessionEngine.from_model(model, first)
    b = SessionEngine.from_model(model, exo())
    assert a.kernel is not b.kernel and a.model is b.model is model
    a.start()
    for _ in range(300):
        a.step()
    assert b.kernel.tick_index == 0  # b's state did not move with a's
    run_a = run_headless(SessionEngine.from_model(model, exo()))
    run_b = run_headless(b)
    np.testing.assert_array_equal(run_a.telemetry.array(), run_b.telemetry.array())
    assert run_a.ticks == run_b.ticks > 900


def test_an_engine_refuses_a_device_whose_joints_are_not_the_models() -> None:
    from therapy.devices import load_device
    from therapy.engine import SessionEngine
    from therapy.loop import compile_model

    plan = SessionPlan(
        device="treadmill-3dof", duration_s=0.5, patient=PATIENT, scenario="suspended"
    )
    model = compile_model(plan, load_device(plan.device))
    other = sim.SimulatedExo("full-7dof", patient=PATIENT, scenario="suspended")
    with pytest.raises(ValueError, match="differ from the model"):
        SessionEngine.from_model(model, other)
