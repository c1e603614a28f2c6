"""The treadmill belt synchronised to the gait (Lokomat-style) and ramped up with the blend-in."""

from __future__ import annotations

import json
from types import SimpleNamespace
from typing import Any

import mujoco
import numpy as np
import pytest

import sim
from therapy.device import TAXEL_NAMES

PATIENT = {"height_m": 1.70, "mass_kg": 70.0}


def _lowest_taxel_x_m(exo: sim.SimulatedExo, side: str) -> float:
    """x (world) of a foot's lowest taxel: its contact point on the belt."""
    m, d = exo.model, exo.data
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{side}_{k}") for k in TAXEL_NAMES]
    z = [d.geom_xpos[g, 2] - m.geom_size[g, 0] for g in ids]
    return float(d.geom_xpos[ids[int(np.argmin(z))], 0])


@pytest.mark.parametrize(("device", "speed"), [("treadmill-3dof", "Free"), ("full-7dof", "Slow")])
def test_synchronised_belt_matches_the_step_length(device: str, speed: str) -> None:
    """Second method: with the pelvis held, the stance foot travels back one step length in
    half a stride, so the belt speed is 2·step/T; step = distance between the contact points
    at right heel strike (phase 0 of the normative gait). The stance foot's speed is not
    uniform (fastest in mid-stance) and the two methods average over different windows (first
    half vs the 60 % stance), hence 30 % (it catches a factor 2, a sign, a wrong period)."""
    exo = sim.SimulatedExo(device, PATIENT, "treadmill", gait_speed=speed)
    ref = exo.gait_reference()
    n = len(exo.joint_names)
    q, qd, qdd = np.zeros(n), np.zeros(n), np.zeros(n)
    ref.sample_into(0.0, q, qd, qdd)
    exo.set_state(q)
    step_m = _lowest_taxel_x_m(exo, "right") - _lowest_taxel_x_m(exo, "left")
    assert ref.period_s is not None
    estimate = 2.0 * step_m / ref.period_s
    assert exo.spec.belt_speed_m_s == pytest.approx(estimate, rel=0.30)
    # a slower cadence gives a slower belt; an explicit speed or no known pace is kept
    slow = sim.SimulatedExo(device, PATIENT, "treadmill", gait_speed="VerySlow")
    assert slow.spec.belt_speed_m_s < exo.spec.belt_speed_m_s
    fixed = sim.SimulatedExo(
        device, PATIENT, "treadmill", gait_speed=speed, treadmill_speed_m_s=0.5
    )
    assert fixed.spec.belt_speed_m_s == 0.5
    assert sim.SimulatedExo(device, PATIENT, "treadmill").spec.belt_speed_m_s == 0.6


def test_synchronised_belt_ramps_up_from_rest() -> None:
    exo = sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill", gait_period_s=1.3)
    v = exo.spec.belt_speed_m_s
    belt = exo.model.joint("belt_x").dofadr[0]
    exo.start()
    seen: dict[int, float] = {}
    for i in range(2600):
        exo.advance()
        if i in (0, 999, 2599):
            seen[i] = -float(exo.data.qvel[belt])
    assert seen[0] == pytest.approx(0.0, abs=1e-6)  # starts at rest
    assert seen[999] == pytest.approx(0.5 * v, rel=0.01)  # quintic midpoint at 1 s of 2 s
    assert seen[2599] == pytest.approx(v, rel=1e-3)
    with pytest.raises(ValueError, match="gait_blend_in_s"):
        sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill", gait_blend_in_s=-1.0)


#: Passive (strength-0) gait on the treadmill is trained slowly: robot-assisted treadmill
#: training of non-ambulatory patients starts at 1–2 km/h with 30–60 % body-weight support
#: (Lokomat-class practice). The "VerySlow" class (1.6 s stride) puts the belt-adapted stance
#: at 0.35 m/s (treadmill-3dof) / 0.46 m/s (full-7dof) = 1.3 / 1.7 km/h. At the Free cadence
#: (1.14 s) and at Slow (1.3 s) the swing needs more than the drives have (measured: the swing
#: knee overshoots its speed limit → joint-speed e-stop at 2.6–3.3 s on both devices; with
#: critically damped gains, kd = 45, treadmill-3dof at Free e-stops at 6.2 s after 6–7.5° rms,
#: its hips at their 120 N·m peak in most 0.1 s windows): a drive limit.
TRACKING_SPEED = "VerySlow"


def _passive_treadmill_plan(device: str, adapted: bool) -> dict[str, Any]:
    return {
        "device": device,
        "scenario": "treadmill",
        "mode": "passive",
        "trajectory": "gait",
        "speed": TRACKING_SPEED,
        "duration_s": 10.0,
        "patient": {"height_m": 1.70, "mass_kg": 70.0},
        "friction": True,
        "seed": 0,
        "parameters": {"trajectory_options": {"belt_adapted": adapted}},
    }


@pytest.mark.parametrize("device", ["treadmill-3dof", "full-7dof"])
def test_passive_gait_on_the_treadmill_tracks(device: str) -> None:
    """Passive gait on the treadmill with the belt-adapted gait: the relaxed patient is
    moved into the start pose with the belt at rest, gait clock and belt speed up together,
    walk, slow down together and are moved back to standing (therapy.treadmill_gait.BeltStart;
    belt_start_s / belt_stop_at_s). The session completes without a fault and tracks every
    driven sagittal joint within 5° rms and 15° max, on the real contacts (30 % BWS, the
    default), the same patient and the drives' torque limits (the suspended case tracks < 1°;
    the body weight on the belt is what the controller must now carry)."""
    from backend.services.device_factory import make_session_device
    from backend.services.headless import normalise_plan, run_plan
    from therapy.treadmill_gait import stance_speed_m_s

    spec = normalise_plan(_passive_treadmill_plan(device, True))
    exo = make_session_device(spec)
    v = stance_speed_m_s(device, PATIENT, speed=TRACKING_SPEED)
    assert exo.spec.belt_speed_m_s == pytest.approx(v) and v > 0.3  # the stance's belt
    _cols, report, res = run_plan(spec, device=exo)
    assert report["run"]["status"] == "completed", json.dumps(report["faults"])[:300]
    assert not [e for e in res.events if e.code != "torque_limit"]
    assert exo.belt_speed_m_s(exo.t_s) == 0.0  # the belt stopped with the gait
    checked = 0
    for name, joint in report["joints"].items():
        if name.endswith(("hip_flexion", "knee_flexion", "ankle_dorsiflexion")):
            assert joint["tracking_rms_deg"] < 5.0, name
            assert joint["tracking_max_deg"] < 15.0, name
            checked += 1
    assert checked == 6


@pytest.mark.parametrize("device", ["treadmill-3dof", "full-7dof"])
def test_the_normative_gait_does_not_track_on_the_belt(device: str) -> None:
    """The same plan with the plain normative curves (no belt adaptation): the stance foot
    slips on the belt and the drives saturate (measured: treadmill-3dof e-stops on a joint
    speed at 2.2 s, full-7dof completes at 29/11/11° rms hip/knee/ankle): why belt_adapted
    exists."""
    from backend.services.headless import run_plan

    # refused at plan time (therapy.feasibility); run anyway to show why
    _cols, report, _res = run_plan(_passive_treadmill_plan(device, False), check_feasibility=False)
    rms = [
        j["tracking_rms_deg"]
        for n, j in report["joints"].items()
        if n.endswith(("hip_flexion", "knee_flexion", "ankle_dorsiflexion"))
    ]
    assert report["run"]["status"] != "completed" or max(rms) > 10.0


def test_belt_rests_for_the_start_pose_and_stops_with_the_gait() -> None:
    """``belt_start_s``: at rest that long, then the quintic ramp over ``gait_blend_in_s``;
    ``belt_stop_at_s``: back to rest on the same ramp (the servo follows)."""
    exo = sim.SimulatedExo(
        "treadmill-3dof",
        PATIENT,
        "treadmill",
        gait_period_s=1.3,
        treadmill_speed_m_s=0.4,
        belt_start_s=1.0,
        belt_stop_at_s=4.0,
    )
    v = exo.spec.belt_speed_m_s
    assert v == 0.4
    for t, want in ((0.5, 0.0), (1.0, 0.0), (2.0, 0.5 * v), (3.0, v), (4.0, v), (5.0, 0.5 * v)):
        assert exo.belt_speed_m_s(t) == pytest.approx(want, abs=1e-12), t
    assert exo.belt_speed_m_s(6.0) == 0.0 and exo.belt_speed_m_s(9.0) == 0.0
    exo.start()
    seen: dict[int, float] = {}
    for i in range(6100):
        exo.advance()
        if i in (499, 1999, 3499, 4999, 6099):
            seen[i] = _belt_speed(exo)
    assert seen[499] == pytest.approx(0.0, abs=1e-4)  # the servo under the standing feet
    assert seen[1999] == pytest.approx(0.5 * v, rel=0.01)
    assert seen[3499] == pytest.approx(v, rel=1e-3)
    assert seen[4999] == pytest.approx(0.5 * v, rel=0.01)
    assert seen[6099] == pytest.approx(0.0, abs=1e-3)
    with pytest.raises(ValueError, match="belt_start_s"):
        sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill", belt_start_s=-1.0)


def test_walker_with_a_known_pace_starts_from_standing() -> None:
    """With a gait pace the walker's intent blends in from the initial pose with the belt (a
    patient does not start mid-stride at full speed); without one it starts at once."""
    exo = sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill", gait_speed="Free")
    p, ref = exo.patient, exo.gait_reference()
    n = len(exo.joint_names)
    q, qd, qdd = np.zeros(n), np.zeros(n), np.zeros(n)
    q0, qd0 = (a.copy() for a in p.reference(0.0))
    assert np.allclose(q0, exo.initial_q()) and np.allclose(qd0, 0.0)
    mid, _ = p.reference(1.0)
    ref.sample_into(1.0, q, qd, qdd)
    assert np.allclose(mid, 0.5 * (exo.initial_q() + q), atol=1e-3)  # quintic midpoint
    late, _ = p.reference(2.5)
    ref.sample_into(2.5, q, qd, qdd)
    assert np.allclose(late, q, atol=2e-3)  # the tabulated intent itself (±dt/2 in phase)
    plain = sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill").patient
    ref.sample_into(0.0, q, qd, qdd)
    assert np.allclose(plain.reference(0.0)[0], q, atol=2e-3)


def _belt_speed(exo: sim.SimulatedExo) -> float:
    return -float(exo.data.qvel[exo.model.joint("belt_x").dofadr[0]])


def test_estop_brakes_the_belt_within_its_stop_time() -> None:
    """A treadmill's e-stop stops the belt: `estop()` ramps it from its speed to rest within
    `ESTOP_BELT_STOP_S` (quintic, monotone); `stop_belt(t)` brakes within ``t``; a later,
    longer stop does not slow an earlier one down; `reset` runs the belt again."""
    from sim._exo import ESTOP_BELT_STOP_S

    exo = sim.SimulatedExo("treadmill-3dof", PATIENT, "treadmill", gait_period_s=1.3)
    v = exo.spec.belt_speed_m_s
    exo.start()
    for _ in range(2500):  # past the 2 s ramp-up: full speed
        exo.advance()
    assert _belt_speed(exo) == pytest.approx(v, rel=1e-3)
    exo.estop()
    assert exo.belt_stopping
    t_stop = exo.t_s
    seen = []
    while exo.t_s < t_stop + ESTOP_BELT_STOP_S + 0.2:
        exo.advance()
        seen.append((exo.t_s, _belt_speed(exo), exo.belt_speed_m_s(exo.t_s)))
    measured = np.array([m for _, m, _ in seen])
    commanded = np.array([c for _, _, c in seen])
    assert np.all(np.diff(commanded) <= 0.0)  # braking only
    assert np.abs(measured - commanded).max() < 2e-3  # the belt servo follows it
    assert exo.belt_speed_m_s(t_stop + 0.5 * ESTOP_BELT_STOP_S) == pytest.approx(0.5 * v)
    assert exo.belt_speed_m_s(t_stop + ESTOP_BELT_STOP_S) == 0.0  # at rest within the time
    assert np.abs(measured[-100:]).max() < 1e-3
    exo.reset()
    assert not exo.belt_stopping and exo.belt_speed_m_s(10.0) == pytest.approx(v)
    exo.start()
    for _ in range(2500):
        exo.advance()
    exo.stop_belt(0.3)
    exo.stop_belt(5.0)  # ends later: the 0.3 s stop is kept
    t_stop = exo.t_s
    for _ in range(350):
        exo.advance()
    assert abs(_belt_speed(exo)) < 1e-3 and exo.t_s > t_stop + 0.3
    assert exo.belt_speed_m_s(t_stop + 0.3) == 0.0
    with pytest.raises(ValueError, match="stop_time_s"):
        exo.stop_belt(0.0)


STOP_TIME_S = 1.0  # the plans' configured category-1 stop time
#: Each device's e-stop case: full-7dof walks the plain normative gait at Free (it completes on
#: the belt) and is stopped at 3 s mid-stride, double support into the left toe-off; treadmill-
#: 3dof's normative gait e-stops itself on an ankle speed at ≈ 1.1 s, so it walks the
#: belt-adapted VerySlow plan (belt at full speed from 3 s) and is stopped at 5 s.
ESTOP_CASES: dict[str, tuple[float, dict[str, Any]]] = {
    "full-7dof": (3.0, {"speed": "Free"}),
    "treadmill-3dof": (
        5.0,
        {"speed": TRACKING_SPEED, "parameters": {"trajectory_options": {"belt_adapted": True}}},
    ),
}


def _estop_session(device: str) -> tuple[Any, Any, Any, Any]:
    from backend.services.device_factory import make_session_device
    from backend.services.headless import normalise_plan, run_plan

    estop_at, extra = ESTOP_CASES[device]
    plan: dict[str, Any] = {
        "device": device,
        "scenario": "treadmill",
        "mode": "passive",
        "trajectory": "gait",
        "duration_s": 20.0,
        "patient": PATIENT,
        "friction": True,
        "seed": 0,
        "speed": extra["speed"],
        "parameters": {
            "estop_at_s": estop_at,
            "estop_category": 1,
            "stop_time_s": STOP_TIME_S,
            **extra.get("parameters", {}),
        },
    }
    spec = normalise_plan(plan)
    exo = make_session_device(spec)
    # full-7dof's case walks the normative gait (refused at plan time: the loaded stance
    # foot is dragged); what is tested here is the e-stop, not the tracking
    cols, report, res = run_plan(spec, device=exo, check_feasibility=False)
    return exo, cols, report, res


def _max_joint_speed(cols: Any) -> Any:
    return np.abs(np.stack([cols[c] for c in cols if c.startswith("qd_rad_s.")], axis=1)).max(1)


@pytest.mark.parametrize("device", list(ESTOP_CASES))
def test_estop_on_a_moving_treadmill_stops_the_belt_and_reaches_rest(device: str) -> None:
    """A category 1 e-stop mid-gait on the treadmill, every joint slower than 0.01 rad/s
    within the configured stop time and held there. The supervisor's stop reaches the device
    (`therapy.engine.connect_device`): the belt brakes on the joints' own deceleration ramp
    (0.4 × stop time, the same quintic), so the stance foot stops with the legs; the hold keeps
    the joints where they came to a standstill, at least as stiff as the drive's peak torque
    per `hold_yield_rad` (therapy.safety). The session ends ``estopped`` after its 3 s hold.
    Measured (rest after the e-stop): full-7dof 0.54 s, treadmill-3dof 0.51 s; before (belt
    braking over the whole stop time, hold at the ramp's aim, m_diag·wn² stiffness) 2.53 s and
    3.64 s: the belt dragged the held stance leg (hip at its 150 N·m peak), which then settled
    over seconds through the soft sole contacts, the standing foot rolling on its weak
    pronation hold. Without any belt brake the stance foot is dragged on for good."""
    from therapy.safety import STOP_DECEL_FRACTION

    estop_at, _ = ESTOP_CASES[device]
    exo, cols, report, res = _estop_session(device)
    assert res.status == "estopped" and [e.code for e in res.events] == ["estop"]
    assert res.estop_requested_at_s == pytest.approx(estop_at, abs=2e-3)
    # the belt: braked within the joints' deceleration time, and at rest since
    decel = STOP_DECEL_FRACTION * STOP_TIME_S
    assert exo.belt_stopping and abs(_belt_speed(exo)) < 1e-3
    assert exo.belt_speed_m_s(estop_at + 0.5 * decel) > 0.0  # a ramp, not a jolt
    assert exo.belt_speed_m_s(estop_at + decel + 2e-3) == 0.0
    # every joint at rest within the stop time, and held to the end of the record
    t, speed = cols["t_s"], _max_joint_speed(cols)
    assert speed[(t > estop_at - 0.1) & (t < estop_at)].max() > 0.5  # it was walking
    after = t >= estop_at + STOP_TIME_S + 1e-3  # (one tick: the e-stop tick's own time stamp)
    assert t[-1] - (estop_at + STOP_TIME_S) > 2.5  # a record that shows the hold
    assert speed[after].max() < 0.01, float(t[after][np.argmax(speed[after])])
    stopped = report["estop_stop_time_s"]
    assert stopped is not None and stopped <= STOP_TIME_S
    # ends after the kernel's hold (3 s at rest), not at duration_s
    assert res.duration_s < estop_at + STOP_TIME_S + 3.0 + 0.1


def test_estop_on_a_moving_treadmill_without_the_belt_brake_keeps_dragging_the_leg(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The same e-stop on full-7dof with and without the belt brake (the supervisor's stop not
    connected to the device): with it the held legs settle to standstill; without it the
    running belt keeps dragging the held stance leg, which creeps at a steady speed to the end
    of the record instead of settling."""
    import therapy.engine

    device = "full-7dof"
    estop_at, _ = ESTOP_CASES[device]
    _exo, braked, _rep, _res = _estop_session(device)
    monkeypatch.setattr(therapy.engine, "connect_device", lambda kernel, device: None)
    _exo2, dragged, _rep2, _res2 = _estop_session(device)

    def late_speed(cols: Any) -> Any:
        t = cols["t_s"]
        return _max_joint_speed(cols)[(t > estop_at + 2.0) & (t < estop_at + 3.0)].max()

    assert late_speed(braked) < 1e-3  # at rest
    assert late_speed(dragged) > 10 * late_speed(braked)  # still moving, 10× faster or more
    t, v = dragged["t_s"], _max_joint_speed(dragged)
    first, last = (v[(t > a) & (t < a + 0.5)].max() for a in (estop_at + 1.5, t[-1] - 0.5))
    assert last > 0.8 * first  # not settling: the belt sets the pace


PAUSE_AT_S, RESUME_AT_S = 5.0, 7.5


def _paused_session(device: str, belt_pause: bool = True) -> tuple[Any, Any, dict[str, Any]]:
    """The belt-adapted passive session, paused at `PAUSE_AT_S` and resumed at `RESUME_AT_S`;
    per 10 ms: t, the belt's speed and travel, each foot's lowest taxel (x, height)."""
    from backend.services.device_factory import make_session_device
    from backend.services.headless import normalise_plan
    from sim._exo import _BELT_WRAP_M
    from therapy.devices import load_device
    from therapy.engine import SessionEngine
    from therapy.loop import build_kernel

    plan = _passive_treadmill_plan(device, True)
    plan["duration_s"] = 14.0
    spec = normalise_plan(plan)
    exo = make_session_device(spec)
    kernel = build_kernel(
        spec,
        load_device(spec.device),
        joint_names=exo.joint_names,
        actuated_joint_names=exo.actuated_joint_names,
    )
    engine = SessionEngine(kernel, exo)
    if not belt_pause:  # without the belt hook: pause reaches only the legs
        engine.kernel.rate_listeners.clear()
    belt_q = exo.model.joint("belt_x").qposadr[0]
    keys = ("t", "v", "belt", "xl", "zl", "il", "xr", "zr", "ir")
    seen: dict[str, list[float]] = {k: [] for k in keys}
    sent: set[str] = set()

    def taxel(side: str) -> tuple[float, float, int]:
        m, d = exo.model, exo.data
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{side}_{k}") for k in TAXEL_NAMES]
        z = [d.geom_xpos[g, 2] - m.geom_size[g, 0] for g in ids]
        i = int(np.argmin(z))
        return float(d.geom_xpos[ids[i], 0]), float(z[i]), i

    # stepped here, 10 ticks at a time: the pause and the resume apply between two stretches
    # (the first after the device time reached them), each stretch ends with one sample
    rows = np.empty((10, len(engine.columns)))
    lateness = np.zeros(10)
    ticks = 0
    engine.start()
    try:
        while not engine.finished and ticks < spec.tick_limit:
            done = 0
            while done < 10 and not engine.finished:
                done += engine.step_many(rows[done:], lateness[done:])
            ticks += done
            t = exo.t_s
            if t >= PAUSE_AT_S and "pause" not in sent:
                sent.add("pause")
                engine.pause()
            if t >= RESUME_AT_S and "resume" not in sent:
                sent.add("resume")
                engine.resume()
            belt = -float(exo.data.qpos[belt_q])
            if seen["belt"] and belt < seen["belt"][-1] - 0.5 * _BELT_WRAP_M:
                belt += _BELT_WRAP_M * round((seen["belt"][-1] - belt) / _BELT_WRAP_M)
            row = (t, _belt_speed(exo), belt, *taxel("left"), *taxel("right"))
            for k, val in zip(seen, row, strict=True):
                seen[k].append(val)
    finally:
        exo.close()
    res = SimpleNamespace(
        status=engine.outcome if engine.finished else "completed",
        events=engine.faults(),
        ticks=ticks,
    )
    return exo, res, {k: np.array(v) for k, v in seen.items()}


def _stance_slip_m(seen: dict[str, Any], t0: float, t1: float) -> float:
    """How far the contact point slides on the belt surface between t0 and t1: summed over
    10 ms steps, the change of the lower foot's lowest taxel x plus the belt's travel (zero
    for a foot carried by the belt), over steps where the same taxel of the same foot is the
    lowest one and touches (a heel strike or a roll onto the toes changes the contact point)."""
    t = seen["t"]
    i0, i1 = int(np.searchsorted(t, t0)), int(np.searchsorted(t, t1))
    left = seen["zl"] < seen["zr"]
    x = np.where(left, seen["xl"], seen["xr"]) + seen["belt"]
    z = np.where(left, seen["zl"], seen["zr"])
    taxel = np.where(left, seen["il"], seen["ir"] + 100)
    dx = np.abs(np.diff(x[i0:i1]))
    same = (np.diff(taxel[i0:i1]) == 0) & (z[i0 + 1 : i1] < 0.0)
    return float(dx[same].sum())


PAUSE_RAMP_S = 0.5  # the playback clock's ramp (therapy.trajectories.PlaybackClock)


def test_pause_brakes_the_belt_with_the_gait_and_resume_walks_on() -> None:
    """Pause mid-walk in a belt-adapted treadmill session (treadmill-3dof, VerySlow): the belt
    brakes to rest within the pause's deceleration time (the playback clock's 0.5 s ramp; the
    belt follows the same rate, `SimulatedExo.set_belt_rate`) and the stance foot's contact
    point stays on the belt (measured: 1.3 cm slide while braking, 1.9 cm creep over the 2 s
    held at rest as the loaded legs settle; walking slides 0.7–2 cm a second); resume ramps
    both back up and the session walks on (1 cm slide in its first second) and completes
    without a fault. Without the belt pause the
    held stance foot is dragged on the running belt (measured 25 cm over the pause)."""
    exo, res, seen = _paused_session("treadmill-3dof")
    assert res.status == "completed", res.status
    assert not [e for e in res.events if e.code != "torque_limit"], res.events[:3]
    t, v = seen["t"], seen["v"]
    v_walk = float(exo.spec.belt_speed_m_s)
    assert v[(t > PAUSE_AT_S - 0.5) & (t < PAUSE_AT_S)].min() > 0.9 * v_walk  # walking
    held = (t > PAUSE_AT_S + PAUSE_RAMP_S + 0.02) & (t < RESUME_AT_S)
    assert np.abs(v[held]).max() < 0.01 * v_walk  # at rest within the ramp, and held
    slip = _stance_slip_m(seen, PAUSE_AT_S, RESUME_AT_S)
    assert slip < 0.05, slip
    for side in ("l", "r"):  # the legs hold (nearly) still while paused
        assert np.ptp(seen[f"x{side}"][held]) < 0.03, side
    after = (t > RESUME_AT_S + PAUSE_RAMP_S + 0.05) & (t < RESUME_AT_S + 2.0)
    assert v[after].min() > 0.9 * v_walk  # running again
    assert _stance_slip_m(seen, RESUME_AT_S, RESUME_AT_S + 1.0) < 0.03
    # without the belt hook (pause reaches the legs only): the stance foot is dragged
    _exo2, _res2, seen2 = _paused_session("treadmill-3dof", belt_pause=False)
    assert _stance_slip_m(seen2, PAUSE_AT_S, RESUME_AT_S) > 0.15


def test_set_belt_rate_pauses_the_belt_schedule() -> None:
    """`set_belt_rate(0, r)`: from the speed now to rest along the quintic over ``r`` (half at
    r/2); `set_belt_rate(1, r)` back up; the schedule's planned stop comes later by the time
    the belt's clock lost (here ½·r braking + the rest + ½·r ramping = the 1 s held + r)."""
    exo = sim.SimulatedExo(
        "treadmill-3dof",
        PATIENT,
        "treadmill",
        gait_period_s=1.3,
        treadmill_speed_m_s=0.4,
        belt_start_s=0.0,
        belt_stop_at_s=6.0,
    )
    v = exo.spec.belt_speed_m_s
    exo.start()
    for _ in range(3000):
        exo.advance()
    t0 = exo.t_s
    exo.set_belt_rate(0.0, 0.5)
    assert exo.belt_speed_m_s(t0) == pytest.approx(v)
    assert exo.belt_speed_m_s(t0 + 0.25) == pytest.approx(0.5 * v)
    assert exo.belt_speed_m_s(t0 + 0.5) == 0.0 and exo.belt_speed_m_s(t0 + 1.2) == 0.0
    while exo.t_s < t0 + 1.5:
        exo.advance()
    assert abs(_belt_speed(exo)) < 1e-3  # the servo holds it at rest
    t1 = exo.t_s
    exo.set_belt_rate(1.0, 0.5)
    assert exo.belt_speed_m_s(t1 + 0.25) == pytest.approx(0.5 * v)
    assert exo.belt_speed_m_s(t1 + 0.5) == pytest.approx(v)
    lost = t1 - t0  # the clock lost ½·0.5 braking, (t1 − t0 − 0.5) held, ½·0.5 ramping
    assert exo.belt_speed_m_s(6.0 + lost - 1e-6) == pytest.approx(v)  # the stop, later
    assert exo.belt_speed_m_s(6.0 + lost + 1.0) == pytest.approx(0.5 * v)  # its 2 s ramp
    exo.reset()
    assert exo.belt_speed_m_s(t0 + 1.0) == pytest.approx(v)  # reset: no pause
    with pytest.raises(ValueError, match="ramp_s"):
        exo.set_belt_rate(0.0, 0.0)
