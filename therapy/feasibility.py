"""Plan-time feasibility: can this device play this reference on this patient without a fault?

A plan is checked before a session is built (`therapy.loop.build_kernel`, the backend's plan
and session creation, ``exo simulate``). `assess_plan` returns a `Feasibility` (problems, the
figures behind them, the fastest feasible speed class); `require_feasible` raises
`InfeasiblePlanError` (a ValueError) with one message naming the joint, what is needed and
what is allowed, and what would work.

Checks where the patient walks and the device follows (active, active-assist, active-resist,
mirror on loaded feet): **patient speed**: the patient's own gait (the normative curves of the
speed class) against the speed at which the supervisor's governor starts slowing the drive.

Checks (tracking modes: passive, active-assist):

- **speed**: the reference the loop will play (the same trajectory `build_kernel` plans, from
  the standing pose: blend-in, the first strides and the end), per joint, against what the
  safety supervisor lets the joint reach before it stops: the drive's ``max_speed_rad_s`` ×
  `SafetyConfig.speed_fault_factor`, divided by the tracking overshoot the passive
  controller's gains allow (second-order step overshoot ``1 + exp(−πζ/√(1−ζ²))`` at the
  damping ratio ζ of the gains: computed torque ζ = kd / (2√kp); PD/PID ζ = kd / (2√(kp·I))
  with I the joint's inertia at standing; other controllers `UNKNOWN_OVERSHOOT`).
- **range of motion**: the reference inside the patient's range of motion.
- **ankle moment** (passive, the normative gait with the feet loaded: treadmill, hemiplegic,
  overground): the normative plantarflexor moment of that speed class (Schwartz 2008, N·m/kg)
  × the weight the feet carry (body mass × (1 − body-weight support)) against the ankle drive's
  ``peak_torque_nm``. A passive patient does not push off, so the device must. The
  belt-adapted gait keeps the foot flat under load (heel-off as the other leg takes the weight)
  and is not held to it.
- **loaded stance** (passive, the normative gait with the feet loaded): the normative curves
  do not move the stance foot with the ground, so the hip must drag the loaded foot: sole
  friction × the weight the feet carry × the leg's length, against the hip drive's
  ``peak_torque_nm`` (`_stance_drag_problems`). The belt-adapted gait is not held to it.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cache
from importlib import resources
from typing import Any

import numpy as np
from numpy.typing import NDArray

from therapy.safety import SafetyConfig
from therapy.trajectories import GAIT_SPEEDS

FloatArray = NDArray[np.float64]

__all__ = [
    "Feasibility",
    "InfeasiblePlanError",
    "JointProblem",
    "assess_plan",
    "fastest_feasible_speed",
    "overshoot_factor",
    "require_feasible",
]

#: Modes in which a position controller tracks the planned reference.
TRACKING_MODES: tuple[str, ...] = ("passive", "active-assist")
#: Modes in which the patient walks and the device follows, assists, resists or mirrors.
PATIENT_LED_MODES: tuple[str, ...] = ("active", "active-assist", "active-resist", "mirror")
#: Modes in which the device never guides the limbs (it follows or resists), and the settings
#: in which nothing else holds the patient up: together, the patient must balance alone.
UNGUIDED_MODES: tuple[str, ...] = ("active", "active-resist")
UNSUPPORTED_SCENARIOS: tuple[str, ...] = ("overground",)
#: Scenarios in which the feet carry the body (mirrors sim's defaults for body-weight support).
LOADED_FEET_BWS_PCT: dict[str, float] = {"treadmill": 30.0, "hemiplegic": 30.0, "overground": 0.0}
#: Sole-to-ground sliding friction of the simulator's contacts (sim._mjcf.BELT_FRICTION[0]).
SOLE_FRICTION = 1.0
STANDARD_GRAVITY_M_S2 = 9.81
#: Overshoot assumed for a controller whose damping is not computed here.
UNKNOWN_OVERSHOOT = 1.5
#: Sampling step of the reference (s) and how much of it is checked.
_STEP_S = 0.002
_HEAD_S = 30.0  # the start: blend-in / belt ramp and the first strides
_TAIL_S = 10.0  # the end: the last strides and the blend-out
#: Sessions this long or longer have their full blends (2 s) and are checked with them; shorter
#: ones (tests, demos) only on the gait's steady cycle.
_FULL_CHECK_S = 8.0


class InfeasiblePlanError(ValueError):
    """The plan is known to fault on this device (message: joint, needed, allowed, fix)."""

    def __init__(self, result: Feasibility) -> None:
        super().__init__(result.message)
        self.result = result

    def __reduce__(self) -> tuple[Any, ...]:  # picklable: it crosses process pools
        return (type(self), (self.result,))


@dataclass(frozen=True)
class JointProblem:
    kind: str  # speed | patient_speed | balance | range_of_motion | ankle_moment | loaded_stance
    joint: str
    required: float
    allowed: float
    unit: str
    detail: str = ""

    def describe(self) -> str:
        if self.kind == "balance":
            return f"{self.kind}: {self.detail}"
        return (
            f"{self.joint} {self.kind.replace('_', ' ')}: needs {self.required:.2f} {self.unit}, "
            f"allowed {self.allowed:.2f} {self.unit}" + (f" ({self.detail})" if self.detail else "")
        )


@dataclass(frozen=True)
class Feasibility:
    device: str
    speed: str
    period_s: float
    belt_adapted: bool
    problems: tuple[JointProblem, ...] = ()
    #: per actuated joint: peak |q̇_ref| of the checked reference and the allowed speed (rad/s)
    peak_speed_rad_s: dict[str, float] = field(default_factory=dict)
    allowed_speed_rad_s: dict[str, float] = field(default_factory=dict)
    #: what would work instead (filled by `require_feasible` / `assess_plan(suggest=True)`)
    fastest_feasible: str | None = None
    fastest_feasible_belt_adapted: bool = False
    min_period_s: float | None = None
    #: no speed class fits the loaded feet, but the same plan is feasible with the legs free
    suspended_feasible: bool = False
    #: normative gait: joint → (the speed the normative curve asks, rad/s; the fraction of its
    #: excursion the gait keeps to fit the drive's speed), where the drive shrinks it
    shaped: dict[str, tuple[float, float]] = field(default_factory=dict)

    @property
    def feasible(self) -> bool:
        return not self.problems

    @property
    def message(self) -> str:
        """The problems and what would work (`require_feasible` fills the latter in)."""
        return self._text(with_suggestions=True)

    @property
    def problem_text(self) -> str:
        """The problems alone: joint, needed vs allowed, and why (no suggestions)."""
        return self._text(with_suggestions=False)

    def _text(self, *, with_suggestions: bool) -> str:
        if self.feasible:
            return f"plan feasible on {self.device}"
        gait = "belt-adapted gait" if self.belt_adapted else "gait"
        worst = max(self.problems, key=lambda p: p.required / max(p.allowed, 1e-9))
        text = (
            f"plan not feasible on {self.device} ({gait}, speed {self.speed}, "
            f"cycle {self.period_s:.2f} s): {worst.describe()}"
        )
        if not with_suggestions:
            pass
        elif self.fastest_feasible is not None:
            extra = ' with trajectory_options {"belt_adapted": true}'
            text += f". Fastest feasible speed class: {self.fastest_feasible}" + (
                extra if self.fastest_feasible_belt_adapted and not self.belt_adapted else ""
            )
        else:
            text += ". No speed class is feasible for this plan on this device"
            if self.suspended_feasible:
                text += " in this scenario, or run it with the legs free: scenario suspended"
        if with_suggestions and self.min_period_s is not None:
            text += f"; or a cycle period of at least {self.min_period_s:.2f} s (period_s)"
        # one line per kind of problem and joint: the other leg's twin is not repeated
        seen = {(worst.kind, worst.joint.partition("_")[2])}
        others = []
        for p in self.problems:
            key = (p.kind, p.joint.partition("_")[2])
            if p is not worst and key not in seen:
                seen.add(key)
                others.append(p)
        if others:
            text += ". Also " + "; ".join(p.describe() for p in others[:2])
        for p in (worst, *others):
            if p.joint in self.shaped:
                want, kept = self.shaped[p.joint]
                text += (
                    f". The normative {p.joint} asks {want:.2f} rad/s at this cadence; to fit "
                    f"its drive the gait keeps only {kept:.0%} of its excursion"
                )
                break
        return text


# --------------------------------------------------------------------------------------------
# pieces
# --------------------------------------------------------------------------------------------


def overshoot_factor(zeta: float) -> float:
    """Peak of a second-order system's step response over its final value at damping ``zeta``."""
    if not math.isfinite(zeta) or zeta <= 0.0:
        return 2.0
    if zeta >= 1.0:
        return 1.0
    return 1.0 + math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta * zeta))


def _gain(values: Any, n: int) -> FloatArray:
    arr = np.atleast_1d(np.asarray(values, dtype=np.float64)).ravel()
    if arr.size == 1:
        return np.full(n, float(arr[0]))
    if arr.size != n and n % arr.size == 0:
        arr = np.tile(arr, n // arr.size)
    if arr.size != n:
        raise ValueError(f"gain of {arr.size} values for {n} joints")
    return arr


def _damping_ratios(spec: Any, profile: Any, act: Sequence[str], model: Any) -> FloatArray | None:
    """ζ per actuated joint of the passive controller's gains (None: not computed here)."""
    from therapy.plan import DEFAULT_CONTROLLER, GAIN_ALIASES

    name = spec.controller or DEFAULT_CONTROLLER[spec.mode]
    gains_all = getattr(profile, "gains", {}) or {}
    gains: dict[str, Any] = {}
    for alias in GAIN_ALIASES.get(name, (name,)):
        if alias in gains_all:
            gains = dict(gains_all[alias])
            break
    gains.update(spec.parameters.get("gains", {}) or {})
    n = len(act)
    if name == "computed_torque":
        kp = _gain(gains.get("kp", 500.0), n)
        kd = _gain(gains.get("kd", 10.0), n)
        return np.asarray(kd / (2.0 * np.sqrt(np.maximum(kp, 1e-12))))
    if name in ("pd_gravity", "pid") and "kp" in gains and "kd" in gains and model is not None:
        kp = _gain(gains["kp"], n)
        kd = _gain(gains["kd"], n)
        inertia = np.diag(np.atleast_2d(model.mass_matrix(np.zeros(n))))
        return np.asarray(kd / (2.0 * np.sqrt(np.maximum(kp * inertia, 1e-12))))
    return None


@cache
def normative_moment_nm_per_kg() -> dict[str, dict[str, float]]:
    """Peak |sagittal joint moment| per speed class (Schwartz 2008), N·m/kg."""
    path = resources.files("therapy") / "data" / "normative_gait" / "schwartz2008_sagittal.csv"
    cols = {
        "hip_flexion": "hip_extensor_moment_Nmm_per_kg_mean",
        "knee_flexion": "knee_extensor_moment_Nmm_per_kg_mean",
        "ankle_dorsiflexion": "ankle_plantarflexor_moment_Nmm_per_kg_mean",
    }
    out: dict[str, dict[str, float]] = {s: dict.fromkeys(cols, 0.0) for s in GAIT_SPEEDS}
    with path.open("r", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            for joint, col in cols.items():
                v = abs(float(row[col])) / 1000.0
                out[row["speed"]][joint] = max(out[row["speed"]][joint], v)
    return out


def _sample(traj: Any, n: int) -> tuple[FloatArray, FloatArray]:
    """(q, q̇) of ``traj`` at its start and end, `_STEP_S` apart."""
    dur = float(traj.duration_s)
    head = np.arange(0.0, min(dur, _HEAD_S), _STEP_S)
    parts = [head]
    if dur > _HEAD_S:
        parts.append(np.arange(max(_HEAD_S, dur - _TAIL_S), dur, _STEP_S))
    t = np.concatenate(parts + [np.array([dur])])
    q = np.empty((t.size, n))
    qd = np.empty_like(q)
    qdd = np.empty_like(q)
    traj.sample_block(t, q, qd, qdd)
    return q, qd


def _sample_cycle(inner: Any, n: int) -> tuple[FloatArray, FloatArray]:
    """(q, q̇) over two steady cycles of a gait (after a belt-adapted gait's start)."""
    period = float(inner.period_s or 1.0)
    t = np.arange(0.0, 2.0 * period, _STEP_S)
    q = np.empty((t.size, n))
    qd = np.empty_like(q)
    qdd = np.empty_like(q)
    inner.sample_block(t, q, qd, qdd)
    return q, qd


# --------------------------------------------------------------------------------------------
# the check
# --------------------------------------------------------------------------------------------


def assess_plan(
    spec: Any,
    profile: Any,
    *,
    actuated_joint_names: Sequence[str] | None = None,
    model: Any = None,
    suggest: bool = False,
) -> Feasibility:
    """Check a `therapy.plan.SessionPlan` on a `therapy.devices` profile (pure: no device)."""
    from therapy.control import device_model
    from therapy.treadmill_gait import uses_treadmill_gait

    patient = dict(spec.patient)
    side = patient.get("affected_side", "right")
    act = (
        tuple(actuated_joint_names)
        if actuated_joint_names is not None
        else tuple(profile.actuated_joint_names(side if side != "none" else "right"))
    )
    prm = spec.parameters
    belt = uses_treadmill_gait(spec.trajectory, spec.scenario, prm.get("trajectory_options"))
    base = Feasibility(profile.name, spec.speed, spec.period_s, belt)
    led = patient_led_speed_problems(spec, profile, act, patient)
    if spec.mode not in TRACKING_MODES:
        return replace(base, problems=tuple(led))
    rom_patient = {k: tuple(v) for k, v in profile.rom_rad(patient).items()}
    cfg = SafetyConfig.from_profile(profile, act, rom_patient)
    problems: list[JointProblem] = list(led)

    # speed and range of motion of the reference the loop will play, from standing
    q0 = np.clip(np.zeros(len(act)), cfg.rom_lo_rad, cfg.rom_hi_rad)
    traj = _reference(spec, profile, act, cfg, q0)
    if spec.duration_s >= _FULL_CHECK_S or spec.trajectory != "gait":
        q, qd = _sample(traj, len(act))
    else:  # a short session squeezes its blends (duration / 4): the gait's own cycle only
        q, qd = _sample_cycle(traj.inner, len(act))
    peak = np.max(np.abs(qd), axis=0)
    if model is None and (spec.controller or "") in ("pd_gravity", "pid"):
        model = device_model(profile, patient, friction=False)
    zeta = _damping_ratios(spec, profile, act, model)
    over = (
        np.array([overshoot_factor(float(z)) for z in zeta])
        if zeta is not None
        else np.full(len(act), UNKNOWN_OVERSHOOT)
    )
    allowed = cfg.max_speed_rad_s * cfg.speed_fault_factor / over
    for j, name in enumerate(act):
        if peak[j] > allowed[j]:
            zs = f", damping ratio {zeta[j]:.2f}" if zeta is not None else ""
            problems.append(
                JointProblem(
                    "speed", name, float(peak[j]), float(allowed[j]), "rad/s",
                    f"drive {cfg.max_speed_rad_s[j]:.2f} rad/s × e-stop factor "
                    f"{cfg.speed_fault_factor:g} / tracking overshoot {over[j]:.2f}{zs}",
                )
            )  # fmt: skip
    tol = 1e-6
    lo_q, hi_q = q.min(axis=0), q.max(axis=0)
    for j, name in enumerate(act):
        if lo_q[j] < cfg.rom_lo_rad[j] - tol:
            problems.append(
                JointProblem(
                    "range_of_motion", name, math.degrees(-lo_q[j]),
                    math.degrees(-cfg.rom_lo_rad[j]), "deg", "extension / negative side",
                )
            )  # fmt: skip
        if hi_q[j] > cfg.rom_hi_rad[j] + tol:
            problems.append(
                JointProblem(
                    "range_of_motion", name, math.degrees(hi_q[j]),
                    math.degrees(cfg.rom_hi_rad[j]), "deg", "flexion / positive side",
                )
            )  # fmt: skip

    # push-off: a passive patient on loaded feet needs the ankle drive to give the moment
    bws_default = LOADED_FEET_BWS_PCT.get(spec.scenario)
    if (
        spec.mode == "passive"
        and spec.trajectory == "gait"
        and not belt
        and bws_default is not None
    ):
        bws = (spec.sim or {}).get("body_weight_support_pct")
        bws_pct = float(bws_default if bws is None else bws)
        carried_kg = float(patient["mass_kg"]) * (1.0 - bws_pct / 100.0)
        moments = normative_moment_nm_per_kg()[spec.speed]
        for j, name in enumerate(act):
            joint = name.partition("_")[2]
            if joint != "ankle_dorsiflexion":
                continue
            need = moments[joint] * carried_kg * float(prm.get("amplitude_scale", 1.0))
            if need > cfg.tau_limit_nm[j]:
                problems.append(
                    JointProblem(
                        "ankle_moment", name, need, float(cfg.tau_limit_nm[j]), "N·m",
                        f"push-off {moments[joint]:.2f} N·m/kg × {carried_kg:.0f} kg carried "
                        f"({bws_pct:g} % body-weight support) against the drive's peak torque",
                    )
                )  # fmt: skip

    # loaded stance: the normative curves do not follow the ground under the loaded foot
    if (
        spec.mode == "passive"
        and spec.trajectory == "gait"
        and not belt
        and bws_default is not None
    ):
        problems.extend(_stance_drag_problems(spec, profile, act, cfg, patient, bws_default))

    shaped: dict[str, tuple[float, float]] = {}
    if spec.trajectory == "gait" and not belt and problems:
        # what the normative curves ask before the gait shrinks them to the drives' speed
        from therapy.trajectories import PeriodicGait

        raw = PeriodicGait(
            act, speed=spec.speed, period_s=prm.get("period_s"), rom_rad=cfg.rom_mapping(),
            amplitude_scale=float(prm.get("amplitude_scale", 1.0)),
        )  # fmt: skip
        t = np.arange(0.0, raw.period_s, _STEP_S)
        qr = np.empty((t.size, len(act)))
        qdr, qddr = np.empty_like(qr), np.empty_like(qr)
        raw.sample_block(t, qr, qdr, qddr)
        want = np.max(np.abs(qdr), axis=0)
        for j, name in enumerate(act):
            if want[j] > peak[j] * 1.05:
                shaped[name] = (float(want[j]), float(peak[j] / want[j]))
    result = replace(
        base,
        shaped=shaped,
        problems=tuple(problems),
        peak_speed_rad_s={n: float(v) for n, v in zip(act, peak, strict=True)},
        allowed_speed_rad_s={n: float(v) for n, v in zip(act, allowed, strict=True)},
    )
    if suggest and problems:
        result = _with_suggestions(result, spec, profile, act)
    return result


#: References already planned, by what they depend on (a plan checked in passive and in
#: active-assist plays the same one; the treadmill pattern's synthesis takes ~0.5 s).
_REFERENCES: dict[str, Any] = {}
_REFERENCES_KEPT = 32


def _reference(
    spec: Any, profile: Any, act: Sequence[str], cfg: SafetyConfig, q0: FloatArray
) -> Any:
    """`therapy.reference.session_trajectory` from rest at ``q0``, kept for the same inputs
    (the mode's own live parameters do not shape the reference)."""
    from therapy.modes import PARAMETER_RANGES
    from therapy.reference import session_trajectory

    prm = {k: v for k, v in spec.parameters.items() if k not in PARAMETER_RANGES}
    key = repr((profile.name, tuple(act), spec.trajectory, spec.speed, spec.scenario,
                spec.duration_s, spec.dt_s, spec.patient, prm, spec.sim, q0.tobytes(),
                cfg.rom_lo_rad.tobytes(), cfg.rom_hi_rad.tobytes()))  # fmt: skip
    traj = _REFERENCES.get(key)
    if traj is None:
        traj = session_trajectory(spec, profile, act, cfg, q0, np.zeros(len(act)))
        if len(_REFERENCES) >= _REFERENCES_KEPT:
            _REFERENCES.pop(next(iter(_REFERENCES)))
        _REFERENCES[key] = traj
    return traj


def patient_led_speed_problems(
    spec: Any, profile: Any, act: Sequence[str], patient: dict[str, Any]
) -> list[JointProblem]:
    """Where the patient walks and the device follows (`PATIENT_LED_MODES` on loaded feet), the
    joints move at the patient's own gait: the normative curves of the speed class in the
    patient's range, which the drives must follow below the speed at which the supervisor's
    governor starts slowing them (``speed_governor_factor`` × rated). A faster gait fights
    the governor at every stride and ends at the speed fault (measured: treadmill-3dof's
    ankle at Free, 2.9 × its rated speed, faulted at 1.8 s)."""
    if spec.mode in UNGUIDED_MODES and spec.scenario in UNSUPPORTED_SCENARIOS:
        # the device follows or resists but never holds the patient up, and nothing else does
        return [
            JointProblem(
                "balance", act[0], 1.0, 0.0, "",
                f"{spec.mode} on {spec.scenario}: no body-weight support and no guidance; the "
                "simulated patient fell (hip abduction / ankle speed stops 7-11 s into 60 s)",
            )
        ]  # fmt: skip
    if (
        spec.mode not in PATIENT_LED_MODES
        or spec.trajectory != "gait"
        or spec.scenario not in LOADED_FEET_BWS_PCT
    ):
        return []
    from therapy.trajectories import PeriodicGait

    rom = {k: tuple(v) for k, v in profile.rom_rad(patient).items()}
    cfg = SafetyConfig.from_profile(profile, act, rom)
    gait = PeriodicGait(act, speed=spec.speed, period_s=spec.parameters.get("period_s"),
                        rom_rad=cfg.rom_mapping())  # fmt: skip
    t = np.arange(0.0, gait.period_s, _STEP_S)
    q = np.empty((t.size, len(act)))
    qd, qdd = np.empty_like(q), np.empty_like(q)
    gait.sample_block(t, q, qd, qdd)
    peak = np.max(np.abs(qd), axis=0)
    # mirror: the device drives the affected leg along the healthy leg's path and its tracking
    # overshoots, so the path itself stays within the rated speed (measured: hemiplegic-2dof's
    # knee at Slow, 1.07 × rated, stopped 3-8 s into 60 s sessions; at Very slow none did)
    factor = 1.0 if spec.mode == "mirror" else cfg.speed_governor_factor
    allowed = cfg.max_speed_rad_s * factor
    return [
        JointProblem(
            "patient_speed", name, float(peak[j]), float(allowed[j]), "rad/s",
            f"the patient's own gait at {spec.speed} against the drive's "
            f"{cfg.max_speed_rad_s[j]:.2f} rad/s × {factor:g}",
        )
        for j, name in enumerate(act)
        if peak[j] > allowed[j]
    ]  # fmt: skip


def _stance_drag_problems(
    spec: Any,
    profile: Any,
    act: Sequence[str],
    cfg: SafetyConfig,
    patient: dict[str, Any],
    bws_default: float,
) -> list[JointProblem]:
    """The hip moment the normative gait needs on loaded feet, against the hip drive's peak.

    The normative curves are a free walker's joint angles: they do not move the stance foot
    with the ground under it (a belt at its speed, a floor the pelvis is not carried over), so
    a passive patient's loaded foot sticks and the hip must drag it: sole friction ``μ`` ×
    the weight the feet carry × the leg's length (hip to sole). Why this estimate and not the
    normative hip moment (Schwartz 2008, ~1 N·m/kg, ~50 N·m here): a walker's own stance
    moves the body over a foot at rest; here the body is held and the foot must slide.
    Measured (8 s, 1.75 m / 74 kg, every device and speed class): the normative gait never tracks on loaded feet (hip 30-46° rms, the hip drive
    at its peak, or an e-stop); the belt-adapted gait moves the stance foot at the belt's
    speed and is not held to it."""
    bws = (spec.sim or {}).get("body_weight_support_pct")
    bws_pct = float(bws_default if bws is None else bws)
    carried_n = float(patient["mass_kg"]) * (1.0 - bws_pct / 100.0) * STANDARD_GRAVITY_M_S2
    seg = profile.segment_lengths_m(patient)
    leg_m = float(seg["thigh"] + seg["shank"] + seg.get("ankle_height", 0.0))
    need = SOLE_FRICTION * carried_n * leg_m
    out: list[JointProblem] = []
    for j, name in enumerate(act):
        if name.partition("_")[2] != "hip_flexion" or need <= cfg.tau_limit_nm[j]:
            continue
        out.append(
            JointProblem(
                "loaded_stance", name, need, float(cfg.tau_limit_nm[j]), "N·m",
                f"the normative stance drags the loaded foot: friction {SOLE_FRICTION:g} × "
                f"{carried_n:.0f} N carried ({bws_pct:g} % body-weight support) × {leg_m:.2f} m "
                f"leg",
            )
        )  # fmt: skip
    return out


def _variant(spec: Any, speed: str, belt: bool | None, period_s: float | None = None) -> Any:
    prm = dict(spec.parameters)
    prm["period_s"] = period_s
    if belt is not None:
        opts = dict(prm.get("trajectory_options") or {})
        opts["belt_adapted"] = belt
        prm["trajectory_options"] = opts
    return replace(spec, speed=speed, parameters=prm)


def fastest_feasible_speed(
    spec: Any, profile: Any, *, actuated_joint_names: Sequence[str] | None = None
) -> tuple[str, bool] | None:
    """(speed class, belt-adapted) of the fastest feasible variant of ``spec`` no faster than
    its own class: the classes from its own down, the plan's own gait first, then (on the
    treadmill) the belt-adapted gait; None if none is feasible.
    ``period_s`` is dropped (each class's own)."""
    from therapy.treadmill_gait import uses_treadmill_gait

    if spec.trajectory != "gait":
        return None
    own = uses_treadmill_gait("gait", spec.scenario, spec.parameters.get("trajectory_options"))
    variants = [own]
    # the belt is the treadmill scenario's (the simulator's), so any device may walk on it
    if spec.scenario == "treadmill" and not own:
        variants.append(True)
    classes = list(reversed(GAIT_SPEEDS[: GAIT_SPEEDS.index(spec.speed) + 1]))
    for belt in variants:
        for speed in classes:
            cand = _variant(spec, speed, belt)
            if assess_plan(cand, profile, actuated_joint_names=actuated_joint_names).feasible:
                return speed, belt
    return None


def _with_suggestions(
    result: Feasibility, spec: Any, profile: Any, act: Sequence[str] | None
) -> Feasibility:
    best = fastest_feasible_speed(spec, profile, actuated_joint_names=act)
    min_period: float | None = None
    if spec.trajectory == "gait" and all(p.kind == "speed" for p in result.problems):
        # the periodic part's speed scales as 1/period: the period at which every joint fits,
        # confirmed by a check (up to a few 5 % steps: the blend-in does not scale exactly)
        ratio = max(p.required / p.allowed for p in result.problems)
        period = math.ceil(spec.period_s * ratio * 20.0) / 20.0
        for _ in range(6):
            if period > 10.0:
                break
            cand = _variant(spec, spec.speed, None, period)
            if assess_plan(cand, profile, actuated_joint_names=act).feasible:
                min_period = period
                break
            period = math.ceil(period * 1.05 * 20.0) / 20.0
    return replace(
        result,
        fastest_feasible=best[0] if best else None,
        fastest_feasible_belt_adapted=bool(best and best[1]),
        min_period_s=min_period,
        suspended_feasible=best is None and _feasible_suspended(spec, profile, act),
    )


def _feasible_suspended(spec: Any, profile: Any, act: Sequence[str] | None) -> bool:
    """The plan (on loaded feet) is feasible as it is with the legs free (scenario suspended):
    how a device is checked before a patient stands."""
    if spec.scenario not in LOADED_FEET_BWS_PCT or spec.trajectory != "gait":
        return False
    sim = {
        k: v
        for k, v in (spec.sim or {}).items()
        if k not in ("body_weight_support_pct", "treadmill_speed_m_s")
    }
    cand = replace(spec, scenario="suspended", sim=sim)
    return assess_plan(cand, profile, actuated_joint_names=act).feasible


def require_feasible(
    spec: Any,
    profile: Any,
    *,
    actuated_joint_names: Sequence[str] | None = None,
    model: Any = None,
) -> Feasibility:
    """`assess_plan`, raising `InfeasiblePlanError` (with what would work) when infeasible."""
    result = assess_plan(spec, profile, actuated_joint_names=actuated_joint_names, model=model)
    if result.feasible:
        return result
    # the joints the check used (a mode that plays no reference has no peak speeds: all joints)
    act = tuple(result.peak_speed_rad_s) or tuple(actuated_joint_names or ()) or None
    raise InfeasiblePlanError(_with_suggestions(result, spec, profile, act))
