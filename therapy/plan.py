"""The session plan: what to run, typed, validated once, immutable.

`SessionPlan` is the one plan type. The API, ``exo simulate``, the session worker, ``exo
resimulate``, ``exo batch`` and the simulations API all build one (`SessionPlan.from_dict` for a
plan as JSON, `SessionPlan.from_record` for a session as the records store it) and hand it to
`therapy.engine.compile_session`. A bad field is a ValueError naming it.

Units are SI, angles in radians, except where a name says otherwise (``band_deg``,
``gait_offsets_deg``: the therapist's units, converted once when the session is compiled).
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from therapy.control import CONTROLLERS
from therapy.modes import MODES, mode_parameters
from therapy.parameters import (
    PLAN_PARAMETERS,
    SPEC_KEYS_IN_PARAMETERS,
    check_parameter_names,
    check_sim_options,
)
from therapy.trajectories import DEFAULT_STRIDE_PERIOD_S, GAIT_SPEEDS, TRAJECTORY_KINDS

#: Default controller per mode (when the plan names none).
DEFAULT_CONTROLLER: dict[str, str] = {
    "passive": "computed_torque",
    "active": "pd_gravity",
    "active-assist": "pd_gravity",
    "active-resist": "pd_gravity",
    "mirror": "computed_torque",
}
#: The names a controller's gain table may have in a device profile.
GAIN_ALIASES: dict[str, tuple[str, ...]] = {
    "pd_gravity": ("pd_gravity", "pd"),
    "pid": ("pid",),
    "computed_torque": ("computed_torque", "ctc"),
    "smc_super_twisting": ("smc_super_twisting", "smc"),
    "double_pi": ("double_pi",),
    "impedance": ("impedance",),
}
#: Longest pause before the session ends by itself the way a therapist's stop does.
MAX_PAUSED_S = 600.0
#: Fields of a session record that are not part of the plan (the records' own bookkeeping).
RECORD_ONLY_FIELDS: frozenset[str] = frozenset({"session_id", "telemetry_dir", "strides"})


def session_tick_limit(duration_s: float, dt_s: float) -> int:
    """The most ticks a session of ``duration_s`` can take: its pauses (`MAX_PAUSED_S`) and
    the slow-down after the last are added to it. Loops that step a session bound it so."""
    return int(math.ceil((duration_s + MAX_PAUSED_S + 60.0) / dt_s)) + 10


def _num(name: str, value: Any, lo: float, hi: float) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or not lo <= v <= hi:
        raise ValueError(f"{name} must be within {lo:g}..{hi:g}, got {value!r}")
    return v


def _default_patient() -> dict[str, Any]:
    return {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "right"}


@dataclass(frozen=True)
class SessionPlan:
    """One therapy session as planned. Immutable: a live change is the engine's state, never
    the plan's (the plan a report names is the one the session started with).

    ``parameters`` are the mode's and the session's (`therapy.parameters`), ``sim`` the
    simulator's options; both are copied on construction, so the caller's dicts stay theirs.
    """

    device: str = "full-7dof"
    mode: str = "passive"
    trajectory: str = "gait"
    speed: str = "Free"
    controller: str | None = None
    duration_s: float = 20.0
    scenario: str = "treadmill"
    friction: bool = True
    seed: int = 0
    dt_s: float = 0.001
    patient: dict[str, Any] = field(default_factory=_default_patient)
    parameters: dict[str, Any] = field(default_factory=dict)
    sim: dict[str, Any] = field(default_factory=dict)  # simulator options (`sim.SimOptions`)

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.trajectory not in TRAJECTORY_KINDS:
            raise ValueError(
                f"trajectory must be one of {', '.join(TRAJECTORY_KINDS)}, got {self.trajectory!r}"
            )
        if self.speed not in GAIT_SPEEDS:
            raise ValueError(f"speed must be one of {', '.join(GAIT_SPEEDS)}, got {self.speed!r}")
        if self.controller is not None and self.controller not in CONTROLLERS:
            raise ValueError(
                f"controller must be one of {', '.join(CONTROLLERS)}, got {self.controller!r}"
            )
        put("duration_s", _num("duration_s", self.duration_s, 0.01, 24 * 3600.0))
        put("dt_s", _num("dt_s", self.dt_s, 1e-4, 0.02))
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        if not isinstance(self.friction, bool):
            raise ValueError(f"friction must be true or false, got {self.friction!r}")
        if not isinstance(self.patient, Mapping):
            raise ValueError("patient must be a mapping")
        p = copy.deepcopy(dict(self.patient))
        p["height_m"] = _num("patient.height_m", p.get("height_m", 1.70), 1.0, 2.3)
        p["mass_kg"] = _num("patient.mass_kg", p.get("mass_kg", 70.0), 20.0, 250.0)
        side = p.get("affected_side", "right")
        if side not in ("left", "right", "none"):
            raise ValueError(f"patient.affected_side must be left, right or none, got {side!r}")
        p["affected_side"] = side
        if "strength_pct" in p and p["strength_pct"] is not None:
            p["strength_pct"] = _num("patient.strength_pct", p["strength_pct"], 0.0, 100.0)
        put("patient", p)
        if not isinstance(self.parameters, Mapping):
            raise ValueError("parameters must be a mapping")
        # a misspelt name would be ignored (the default used instead): refuse it, naming it
        check_parameter_names(self.parameters, accepted=PLAN_PARAMETERS)
        prm = mode_parameters(self.mode, copy.deepcopy(dict(self.parameters)))
        if "belt_adapted" in prm:  # flat form of trajectory_options.belt_adapted (API, form)
            flag = prm.pop("belt_adapted")
            if not isinstance(flag, bool):
                raise ValueError(f"belt_adapted must be true or false, got {flag!r}")
            prm["trajectory_options"] = dict(prm.get("trajectory_options") or {}) | {
                "belt_adapted": flag
            }
        for key, lo, hi in (
            ("estop_at_s", 0.0, 24 * 3600.0),
            ("stop_time_s", 0.05, 10.0),
            ("period_s", 0.3, 10.0),
            ("amplitude_scale", 0.0, 1.5),
            ("blend_s", 0.1, 10.0),
        ):
            if prm.get(key) is not None:
                prm[key] = _num(key, prm[key], lo, hi)
        if prm.get("estop_category", 1) not in (0, 1):
            raise ValueError(f"estop_category must be 0 or 1, got {prm['estop_category']!r}")
        put("parameters", prm)
        if not isinstance(self.sim, Mapping):
            raise ValueError("sim must be a mapping of simulator options")
        check_sim_options(self.sim)
        put("sim", copy.deepcopy(dict(self.sim)))

    # ---------------------------------------------------------------- building one

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SessionPlan:
        """From a plan (dict / parsed JSON). Unknown keys are refused, naming them; a record's
        own fields (``session_id``, ``telemetry_dir``, ``strides``) are ignored, and a field
        given as None means its default."""
        if not isinstance(data, Mapping):
            raise ValueError("plan must be a JSON object")
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known - RECORD_ONLY_FIELDS
        if unknown:
            raise ValueError(f"plan: unknown field(s) {sorted(unknown)}; known: {sorted(known)}")
        kwargs = {k: v for k, v in data.items() if k in known and v is not None}
        return cls(**kwargs)

    @classmethod
    def from_json(cls, path: str | Path) -> SessionPlan:
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
        except OSError as exc:
            raise ValueError(f"plan: cannot read {path}: {exc.strerror}") from None
        except json.JSONDecodeError as exc:
            raise ValueError(
                f"plan: {path} is not valid JSON ({exc.msg}, line {exc.lineno})"
            ) from None
        return cls.from_dict(data)

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> SessionPlan:
        """From a session as the records keep it: ``device``, ``mode``, ``trajectory``,
        ``duration_s``, ``patient`` and ``parameters``, where the parameters also carry the
        plan fields ``speed``, ``controller``, ``seed``, ``scenario``, ``friction``, ``sim``,
        ``dt_s`` (`therapy.parameters.SPEC_KEYS_IN_PARAMETERS`). ValueError naming a field."""
        parameters = dict(record.get("parameters") or {})
        plan: dict[str, Any] = {
            k: record[k]
            for k in ("device", "mode", "trajectory", "duration_s")
            if record.get(k) is not None
        }
        for key in SPEC_KEYS_IN_PARAMETERS:
            if key in parameters:
                plan[key] = parameters.pop(key)
        # a live mode change recorded in the session's parameters (the dashboard shows it):
        # the session starts in its prescribed mode
        parameters.pop("mode", None)
        patient = dict(record.get("patient") or {})
        if not patient.get("rom_rad"):
            patient.pop("rom_rad", None)
        plan["patient"] = patient
        plan["parameters"] = parameters
        return cls.from_dict(plan)

    def with_changes(self, **changes: Any) -> SessionPlan:
        """A new plan with ``changes`` (validated like any plan)."""
        return replace(self, **changes)

    # ---------------------------------------------------------------- reading one

    def to_dict(self) -> dict[str, Any]:
        """The plan as JSON-able data (``SessionPlan.from_dict`` of it is an equal plan)."""
        return {f.name: copy.deepcopy(getattr(self, f.name)) for f in fields(self)}

    @property
    def period_s(self) -> float:
        """The stride (or exercise cycle) period, s."""
        p = self.parameters.get("period_s")
        return float(p) if p is not None else DEFAULT_STRIDE_PERIOD_S[self.speed]

    @property
    def affected_side(self) -> str:
        """The patient's affected side, ``right`` when the patient has none."""
        side = str(self.patient.get("affected_side", "right"))
        return side if side != "none" else "right"

    def controller_for(self, mode: str) -> str:
        """The controller of ``mode`` in this session: the plan's, else the mode's default."""
        return self.controller or DEFAULT_CONTROLLER[mode]

    @property
    def tick_limit(self) -> int:
        """The most ticks this session can take (`session_tick_limit`)."""
        return session_tick_limit(self.duration_s, self.dt_s)
