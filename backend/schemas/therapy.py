"""The therapy's shared lists as the API shows them (GET /therapy/options): the modes,
trajectories, gait speeds, simulator scenarios, gait joints and the numeric parameters with
their ranges and units. The dashboard builds its selects, sliders and labels from them."""

from __future__ import annotations

from pydantic import BaseModel


class Choice(BaseModel):
    name: str
    label: str


class ModeChoice(Choice):
    #: the mode follows the healthy leg: the patient needs an affected side (left or right)
    needs_affected_side: bool = False


class TrajectoryChoice(Choice):
    #: the trajectory walks: it takes a gait speed (``parameters.speed``)
    uses_speed: bool = False


class ParameterRange(BaseModel):
    name: str
    label: str
    min: float
    max: float
    unit: str
    #: the modes the parameter acts in
    modes: list[str]
    #: the value the parameter starts at when a plan names none
    default: float
    #: a live change of it in the key's mode switches the loop to the value's mode
    #: (guidance below 100 % in a passive session is assist-as-needed)
    switches_mode: dict[str, str] = {}


class TherapyOptionsOut(BaseModel):
    modes: list[ModeChoice]
    trajectories: list[TrajectoryChoice]
    gait_speeds: list[str]
    default_gait_speed: str
    scenarios: list[Choice]
    default_scenario: str
    #: the sagittal joints of the gait (reports' range-of-motion charts)
    gait_joints: list[str]
    parameters: list[ParameterRange]


class SessionChoiceOut(BaseModel):
    """A session the device offers the patient (``speed`` null: the trajectory does not walk;
    ``belt_adapted``: send it, the treadmill's own walking pattern)."""

    scenario: str
    trajectory: str
    mode: str
    speed: str | None = None
    belt_adapted: bool = False


class WithheldChoiceOut(BaseModel):
    """A session the device does not offer the patient: why, in a therapist's words, with the
    engineering detail behind it."""

    scenario: str
    trajectory: str
    mode: str
    speed: str | None = None
    reason: str
    details: str = ""


class SessionChoicesOut(BaseModel):
    device: str
    offered: list[SessionChoiceOut]
    withheld: list[WithheldChoiceOut]
    #: labels of the walking speeds, as the dashboard shows them
    speed_labels: dict[str, str]
