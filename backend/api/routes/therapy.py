"""GET /therapy/options: the therapy's shared lists (from ``therapy``, one source), with the
labels the dashboard shows. Read-only, any signed-in user."""

from __future__ import annotations

import inspect
from functools import cache

from fastapi import APIRouter

from backend.api.deps import CurrentUser
from backend.api.errors import error_responses
from backend.schemas.therapy import (
    Choice,
    ModeChoice,
    ParameterRange,
    TherapyOptionsOut,
    TrajectoryChoice,
)
from backend.services.sessions import DEFAULT_SCENARIO, SIM_SCENARIOS

router = APIRouter(prefix="/therapy", tags=["therapy"], responses=error_responses(401))

#: The dashboard's words for therapy's names (a name without one is shown as it is).
MODE_LABELS: dict[str, str] = {
    "passive": "Passive (device leads)",
    "active-assist": "Active-assist (assist as needed)",
    "active": "Active (transparent)",
    "active-resist": "Active-resist",
    "mirror": "Mirror (healthy leg leads)",
}
#: The order the dashboard offers the modes in (the most used first).
MODE_ORDER: tuple[str, ...] = ("passive", "active-assist", "active", "active-resist", "mirror")
TRAJECTORY_LABELS: dict[str, str] = {
    "gait": "Gait (treadmill walking)",
    "exercise": "Joint exercise",
    "sit_to_stand": "Sit to stand",
    "step_up": "Step up",
    "hold": "Hold pose",
}
SCENARIO_LABELS: dict[str, str] = {
    "treadmill": "Treadmill (belt, body-weight support)",
    "suspended": "Suspended (legs free: device check)",
    "overground": "Overground walking",
    "hemiplegic": "Hemiplegic (treadmill, one leg driven)",
    "seated": "Seated (exercise)",
    "supine": "Supine (lying, exercise)",
    "sit-to-stand": "Sit to stand (chair)",
}
SCENARIO_ORDER: tuple[str, ...] = tuple(SCENARIO_LABELS)
PARAMETER_LABELS: dict[str, str] = {
    "guidance_pct": "Guidance",
    "band_deg": "Tolerance band",
    "resistance": "Resistance",
    "stiffness_nm_per_rad": "Stiffness",
    "phase_offset": "Phase offset",
    "tracking_warning_deg": "Tracking warning",
    "tracking_warning_hold_s": "Tracking warning hold",
}
#: Where a parameter does not start at its range's lower end.
PARAMETER_DEFAULTS: dict[str, float] = {"guidance_pct": 100.0}
#: A live change of guidance in a passive session makes it assist-as-needed.
PARAMETER_SWITCHES: dict[str, dict[str, str]] = {"guidance_pct": {"passive": "active-assist"}}
#: The modes that follow the healthy leg (``therapy.modes.mirror_pairs``: a side is needed).
SIDED_MODES = frozenset({"mirror"})
#: The trajectories that walk (take a gait speed).
WALKING_TRAJECTORIES = frozenset({"gait"})


def _ordered(names: tuple[str, ...], order: tuple[str, ...]) -> list[str]:
    """``names`` in ``order``, the ones ``order`` does not list after, as they come."""
    return [n for n in order if n in names] + [n for n in names if n not in order]


@cache
def therapy_options() -> TherapyOptionsOut:
    from therapy.modes import MODES, PARAMETER_MODES, PARAMETER_RANGES, PARAMETER_UNITS
    from therapy.trajectories import GAIT_JOINTS, GAIT_SPEEDS, TRAJECTORY_KINDS, build_trajectory

    # the speed a trajectory walks at when the plan names none
    default_speed = str(inspect.signature(build_trajectory).parameters["speed"].default)

    return TherapyOptionsOut(
        modes=[
            ModeChoice(name=m, label=MODE_LABELS.get(m, m), needs_affected_side=m in SIDED_MODES)
            for m in _ordered(MODES, MODE_ORDER)
        ],
        trajectories=[
            TrajectoryChoice(
                name=t, label=TRAJECTORY_LABELS.get(t, t), uses_speed=t in WALKING_TRAJECTORIES
            )
            for t in TRAJECTORY_KINDS
        ],
        gait_speeds=list(GAIT_SPEEDS),
        default_gait_speed=default_speed,
        scenarios=[
            Choice(name=s, label=SCENARIO_LABELS.get(s, s))
            for s in _ordered(SIM_SCENARIOS, SCENARIO_ORDER)
        ],
        default_scenario=DEFAULT_SCENARIO,
        gait_joints=list(GAIT_JOINTS),
        parameters=[
            ParameterRange(
                name=name,
                label=PARAMETER_LABELS.get(name, name),
                min=lo,
                max=hi,
                unit=PARAMETER_UNITS.get(name, ""),
                modes=list(PARAMETER_MODES.get(name, ())),
                default=PARAMETER_DEFAULTS.get(name, lo),
                switches_mode=PARAMETER_SWITCHES.get(name, {}),
            )
            for name, (lo, hi) in PARAMETER_RANGES.items()
        ],
    )


@router.get("/options", response_model=TherapyOptionsOut)
def read_options(user: CurrentUser) -> TherapyOptionsOut:
    """The modes, trajectories, gait speeds, scenarios, gait joints and parameter ranges the
    sessions and plans accept (``therapy``'s own lists)."""
    return therapy_options()
