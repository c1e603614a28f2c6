"""What a session may be on a device for a patient: the choices the dashboard offers, the ones
it withholds and why, and a refusal in a therapist's words with the nearest plan that runs.

`session_choices` enumerates every (setting, trajectory, mode, walking speed) a device offers
a patient, each checked by `therapy.feasibility` (the same check that refuses a plan at its
start); `advise` turns an infeasible plan into `Advice`: one sentence a therapist can act on,
the changes that would make it run (checked), and the engineering detail behind it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Any

from therapy.feasibility import Feasibility, assess_plan
from therapy.trajectories import GAIT_SPEEDS

Assess = Callable[[Any], Feasibility]

__all__ = [
    "SCENARIO_TRAJECTORIES",
    "SPEED_LABELS",
    "Advice",
    "Choice",
    "Withheld",
    "advise",
    "plan_for",
    "session_choices",
    "walking_speed_for",
]

#: The trajectories each setting offers (a walk needs something to walk on; exercises a seat,
#: a couch or free legs; sit-to-stand its chair).
SCENARIO_TRAJECTORIES: dict[str, tuple[str, ...]] = {
    "treadmill": ("gait",),
    "hemiplegic": ("gait",),
    "overground": ("gait", "step_up"),
    "suspended": ("gait", "exercise", "hold"),
    "seated": ("exercise", "hold"),
    "supine": ("exercise",),
    "sit-to-stand": ("sit_to_stand",),
}
#: Settings and modes that need a patient with an affected side (one leg leads the other).
SIDED_SCENARIOS = frozenset({"hemiplegic"})
SIDED_MODES = frozenset({"mirror"})
#: Walking speeds as a therapist reads them.
SPEED_LABELS: dict[str, str] = {
    "VerySlow": "Very slow",
    "Slow": "Slow",
    "Free": "Self-selected",
    "Fast": "Fast",
    "VeryFast": "Very fast",
}
#: The most body-weight support a suggestion may ask for (a harness's usual range, %).
MAX_SUGGESTED_BWS_PCT = 60.0

_SETTING_WORDS = {
    "treadmill": "the treadmill",
    "hemiplegic": "the hemiplegic treadmill setting",
    "overground": "overground walking",
    "suspended": "the suspended setting (legs free)",
    "seated": "the seated setting",
    "supine": "the supine setting",
    "sit-to-stand": "the sit-to-stand chair",
}


def joint_words(joint: str) -> str:
    """``left_knee_flexion`` → ``left knee``."""
    side, _, rest = joint.partition("_")
    return f"{side} {rest.split('_')[0]}"


@dataclass(frozen=True)
class Advice:
    """A refusal a therapist can act on."""

    message: str  # plain words: what cannot be done, and what to choose instead
    suggestion: dict[str, Any] = field(default_factory=dict)  # the plan's changes that run
    details: str = ""  # the engineering reason (the supervisor's limits, needed vs allowed)

    def as_dict(self) -> dict[str, Any]:
        return {"message": self.message, "suggestion": self.suggestion, "details": self.details}


def _why(result: Feasibility, mass_kg: float) -> str:
    worst = max(result.problems, key=lambda p: p.required / max(p.allowed, 1e-9))
    speed = SPEED_LABELS.get(result.speed, result.speed).lower()
    where = joint_words(worst.joint)
    if worst.kind == "speed":
        return f"the device's {where} drive cannot move fast enough for {speed} walking"
    if worst.kind == "balance":
        return (
            "in this mode the device does not hold the patient up, and overground nothing else "
            "does: the patient would have to balance alone"
        )
    if worst.kind == "patient_speed":
        return (
            f"the device's {where} drive cannot follow the patient's own {speed} walking "
            "(the patient's joints would outrun it)"
        )
    if worst.kind == "range_of_motion":
        return f"the movement goes beyond this patient's {where} range of motion"
    if worst.kind == "ankle_moment":
        return (
            f"the device's ankle drives are not strong enough to push off for a patient "
            f"of {mass_kg:.0f} kg at {speed} walking"
        )
    if worst.kind == "loaded_stance":
        return (
            "the device's hip drives cannot move the legs while the feet carry the patient's "
            "weight on this walking pattern"
        )
    return worst.describe()


def _bws_that_runs(spec: Any, assess: Assess, result: Feasibility) -> float | None:
    """The body-weight support (%, a multiple of 5) at which a plan refused for what the
    loaded feet need would run, if within `MAX_SUGGESTED_BWS_PCT`."""
    from therapy.feasibility import LOADED_FEET_BWS_PCT

    loads = [p for p in result.problems if p.kind in ("ankle_moment", "loaded_stance")]
    if not loads or len(loads) != len(result.problems) or spec.scenario not in LOADED_FEET_BWS_PCT:
        return None
    now = (spec.sim or {}).get("body_weight_support_pct", LOADED_FEET_BWS_PCT[spec.scenario])
    carried = 1.0 - float(now) / 100.0
    ratio = max(p.required / p.allowed for p in loads)
    want = math.ceil((1.0 - carried / ratio) * 100.0 / 5.0) * 5.0
    for pct in (want, want + 5.0):
        if pct > MAX_SUGGESTED_BWS_PCT:
            return None
        cand = replace(spec, sim={**(spec.sim or {}), "body_weight_support_pct": pct})
        if assess(cand).feasible:
            return pct
    return None


def _memo(profile: Any) -> Assess:
    """`assess_plan` on ``profile``, each distinct plan checked once."""
    seen: dict[str, Feasibility] = {}

    def assess(spec: Any) -> Feasibility:
        key = repr((spec.mode, spec.trajectory, spec.speed, spec.scenario, spec.controller,
                    spec.duration_s, spec.patient, spec.parameters, spec.sim))  # fmt: skip
        if key not in seen:
            seen[key] = assess_plan(spec, profile)
        return seen[key]

    return assess


def _with(spec: Any, speed: str, belt: bool) -> Any:
    prm = dict(spec.parameters)
    prm["trajectory_options"] = {**(prm.get("trajectory_options") or {}), "belt_adapted": belt}
    return replace(spec, speed=speed, parameters=prm)


def _slower_that_runs(spec: Any, profile: Any, assess: Assess) -> tuple[str, bool] | None:
    """(speed, treadmill pattern) of the fastest variant no faster than the plan's own that
    runs: its own walking pattern first, then (on the treadmill, for a device whose profile
    walks it: ``default_belt_adapted``) the treadmill's own."""
    if spec.trajectory != "gait":
        return None
    own = _belt(spec)
    belt_ok = bool(profile.features.get("default_belt_adapted", False))
    patterns = [own] + ([True] if spec.scenario == "treadmill" and belt_ok and not own else [])
    classes = list(reversed(GAIT_SPEEDS[: GAIT_SPEEDS.index(spec.speed) + 1]))
    for belt in patterns:
        for speed in classes:
            if (speed, belt) != (spec.speed, own) and assess(_with(spec, speed, belt)).feasible:
                return speed, belt
    return None


def advise(
    spec: Any, profile: Any, result: Feasibility | None = None, *, assess: Assess | None = None
) -> Advice | None:
    """None when the plan runs; else what a therapist reads, with checked alternatives: a
    slower walking speed, the treadmill's own walking pattern, more body-weight support, the
    legs free (each of them makes the same plan feasible). ``assess``: the feasibility check
    to use (a memo of `assess_plan` when many plans are advised on)."""
    check = assess or _memo(profile)
    if result is None:
        result = check(spec)
    if result.feasible:
        return None
    mass_kg = float(spec.patient.get("mass_kg", 70.0))
    options: list[tuple[str, dict[str, Any]]] = []
    best = _slower_that_runs(spec, profile, check)
    if best is not None:
        speed, belt = best
        change: dict[str, Any] = {"speed": speed}
        text = f"choose walking speed {SPEED_LABELS.get(speed, speed)}"
        if belt and not _belt(spec):
            change["belt_adapted"] = True
            text += " with the treadmill's walking pattern"
        options.append((text, change))
    if any(p.kind == "balance" for p in result.problems):
        from therapy.modes import PARAMETER_RANGES

        keep = {k: v for k, v in spec.parameters.items() if k not in PARAMETER_RANGES}
        for mode, text in (("active-assist", "choose Active-assist (the device guides the legs)"),):
            if check(replace(spec, mode=mode, parameters=keep)).feasible:
                options.append((text, {"mode": mode}))
    bws = _bws_that_runs(spec, check, result)
    if bws is not None:
        options.append(
            (f"raise body-weight support to {bws:.0f} %", {"body_weight_support_pct": bws})
        )
    if not options and spec.trajectory == "gait" and spec.scenario != "suspended":
        sim = {
            k: v
            for k, v in (spec.sim or {}).items()
            if k not in ("body_weight_support_pct", "treadmill_speed_m_s")
        }
        if check(replace(spec, scenario="suspended", sim=sim)).feasible:
            options.append(
                (
                    "check the device with the legs free (setting Suspended)",
                    {"scenario": "suspended"},
                )
            )
    setting = _SETTING_WORDS.get(spec.scenario, spec.scenario)
    message = f"This session cannot run on {setting}: {_why(result, mass_kg)}."
    if options:
        message += " Instead, " + ", or ".join(t for t, _ in options) + "."
    else:
        message += (
            " Nothing close to it runs on this device for this patient: choose another setting."
        )
    return Advice(
        message=message, suggestion=options[0][1] if options else {}, details=result.problem_text
    )


def _belt(spec: Any) -> bool:
    options = spec.parameters.get("trajectory_options") or {}
    return bool(options.get("belt_adapted", False))


@dataclass(frozen=True)
class Choice:
    """One session the device offers the patient (``speed`` None: the trajectory does not
    walk; ``belt_adapted``: the treadmill's own walking pattern, as the form sends it)."""

    scenario: str
    trajectory: str
    mode: str
    speed: str | None = None
    belt_adapted: bool = False


@dataclass(frozen=True)
class Withheld:
    """A session the device does not offer the patient, and why (plain words, then detail)."""

    scenario: str
    trajectory: str
    mode: str
    speed: str | None
    reason: str
    details: str = ""


def plan_for(
    profile: Any, patient: Mapping[str, Any], choice: Choice, duration_s: float = 60.0
) -> Any:
    """The `therapy.plan.SessionPlan` the dashboard's form sends for ``choice``."""
    from therapy.plan import SessionPlan

    parameters: dict[str, Any] = {}
    if choice.belt_adapted:
        parameters["belt_adapted"] = True
    return SessionPlan(
        device=profile.name,
        mode=choice.mode,
        trajectory=choice.trajectory,
        speed=choice.speed or "Free",
        scenario=choice.scenario,
        duration_s=duration_s,
        patient=dict(patient),
        parameters=parameters,
    )


def session_choices(
    profile: Any, patient: Mapping[str, Any], *, modes: tuple[str, ...] | None = None
) -> tuple[list[Choice], list[Withheld]]:
    """Every session ``profile`` offers ``patient`` (height_m, mass_kg, affected_side,
    optionally rom_rad) and the ones it withholds, with the reason. Walking sessions on the
    treadmill use the device's own walking pattern where its profile says so
    (``default_belt_adapted``), as the dashboard's form sends them."""
    from therapy.modes import MODES

    side = patient.get("affected_side", "none")
    belt_default = bool(profile.features.get("default_belt_adapted", False))
    offered: list[Choice] = []
    withheld: list[Withheld] = []
    assess = _memo(profile)
    for scenario, trajectories in SCENARIO_TRAJECTORIES.items():
        for trajectory in trajectories:
            for mode in modes or MODES:
                if side == "none" and (mode in SIDED_MODES or scenario in SIDED_SCENARIOS):
                    what = "Mirror therapy" if mode in SIDED_MODES else "The hemiplegic setting"
                    withheld.append(
                        Withheld(
                            scenario, trajectory, mode, None,
                            f"{what} needs a patient with an affected side (this patient has none).",
                        )
                    )  # fmt: skip
                    continue
                speeds: tuple[str | None, ...] = GAIT_SPEEDS if trajectory == "gait" else (None,)
                for speed in speeds:
                    choice = Choice(
                        scenario, trajectory, mode, speed,
                        belt_adapted=speed is not None and scenario == "treadmill" and belt_default,
                    )  # fmt: skip
                    spec = plan_for(profile, patient, choice)
                    result = assess(spec)
                    if result.feasible:
                        offered.append(choice)
                        continue
                    advice = advise(spec, profile, result, assess=assess)
                    assert advice is not None
                    withheld.append(
                        Withheld(scenario, trajectory, mode, speed, advice.message, advice.details)
                    )
    return offered, withheld


@lru_cache(maxsize=64)
def _cached_choices(
    device: str, body: tuple[tuple[str, Any], ...], rom: tuple[tuple[str, float, float], ...]
) -> tuple[tuple[Choice, ...], tuple[Withheld, ...]]:
    from therapy.devices import load_device

    patient: dict[str, Any] = dict(body)
    if rom:
        patient["rom_rad"] = {name: [lo, hi] for name, lo, hi in rom}
    offered, withheld = session_choices(load_device(device), patient)
    return tuple(offered), tuple(withheld)


def cached_session_choices(
    device: str, patient: Mapping[str, Any]
) -> tuple[tuple[Choice, ...], tuple[Withheld, ...]]:
    """`session_choices` by device name, kept for the same body (the form asks per device)."""
    body = tuple(
        sorted((k, patient[k]) for k in ("height_m", "mass_kg", "affected_side") if k in patient)
    )
    rom = tuple(
        sorted(
            (str(k), float(v[0]), float(v[1])) for k, v in (patient.get("rom_rad") or {}).items()
        )
    )
    return _cached_choices(device, body, rom)


def walking_speed_for(profile: Any, mode: str, scenario: str, patient: Mapping[str, Any]) -> str:
    """The fastest walking speed, up to the self-selected one, at which the patient's own gait
    stays within the drives (the default of a patient-led walk that names no speed)."""
    from therapy.feasibility import patient_led_speed_problems
    from therapy.plan import SessionPlan

    act = tuple(profile.actuated_joint_names(patient.get("affected_side", "right")
                                             if patient.get("affected_side") != "none" else "right"))  # fmt: skip
    classes = GAIT_SPEEDS[: GAIT_SPEEDS.index("Free") + 1]
    for speed in reversed(classes):
        spec = SessionPlan(device=profile.name, mode=mode, speed=speed, scenario=scenario,
                           patient=dict(patient))  # fmt: skip
        if not patient_led_speed_problems(spec, profile, act, dict(spec.patient)):
            return speed
    return classes[0]


class PlanRefusedError(ValueError):
    """A plan that cannot run, with what a therapist reads (str: the plain message)."""

    def __init__(self, advice: Advice) -> None:
        super().__init__(advice.message)
        self.advice = advice

    def __reduce__(self) -> tuple[Any, ...]:  # picklable: it crosses process pools
        return (type(self), (self.advice,))


def require_runnable(spec: Any, profile: Any) -> None:
    """`PlanRefusedError` (a ValueError) with `Advice` when ``spec`` cannot run on ``profile``."""
    check = _memo(profile)
    result = check(spec)
    if result.feasible:
        return
    advice = advise(spec, profile, result, assess=check)
    assert advice is not None
    raise PlanRefusedError(advice)
