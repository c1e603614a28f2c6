"""THE registry of the names a session or plan accepts in ``parameters`` (and one level down in
``sim`` / ``trajectory_options``). Anything else is refused with a ValueError naming the key, so
a typo such as ``guidence_pct`` is an error instead of a silently ignored setting.

Who reads each name (keep in step with them; ``tests/therapy/test_parameters.py`` checks the
ones that can be checked):

- `MODE_PARAMETERS`: ``therapy.modes.mode_parameters`` (ranges) and ``therapy.loop.build_kernel``.
- `SESSION_PARAMETERS`: ``therapy.plan.SessionPlan``, ``session_trajectory``,
  ``build_kernel``, ``ControlKernel`` (e-stop), ``therapy.feasibility``, the reports'
  tracking warnings (``therapy.tracking_warning.config_from_parameters``).
- `SPEC_KEYS_IN_PARAMETERS`: plan fields that the backend carries in a session's parameters
  (``therapy.plan.SessionPlan.from_record`` moves them to the plan's fields).
- `LIVE_ONLY_PARAMETERS`: only in a live change of a running/paused session (``mode`` switches
  the mode; the rest are the modes' own spellings in ``Mode.set_parameter``).
- `SIM_OPTIONS`: ``sim.SimOptions`` fields (+ its short spellings ``noise``, ``quantisation``).
- `TRAJECTORY_OPTIONS`: ``therapy.trajectories.build_trajectory`` (exercise ``targets`` /
  ``repetitions``, sit-to-stand ``repetitions``, step-up ``peaks`` / ``leg``) and
  ``therapy.treadmill_gait.uses_treadmill_gait`` (``belt_adapted``).

No imports of ``sim`` here: the API process must not load MuJoCo to check a name.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Mapping
from typing import Any

#: Where the accepted names are documented (named in every refusal).
DOCS = "docs/CONTRACTS.md, 'Session parameters'"

MODE_PARAMETERS: frozenset[str] = frozenset(
    {
        "guidance_pct",  # active-assist, 0..100 %
        "band_deg",  # active-assist tolerance band, 0..30 deg
        "adaptive",  # active-assist: guidance adapts stride by stride
        "resistance",  # active-resist viscous resistance, N·m·s/rad
        "stiffness_nm_per_rad",  # active-resist
        "phase_offset",  # mirror, cycles 0..1
        "estimate_period",  # mirror: follow the healthy leg's cadence
    }
)

SESSION_PARAMETERS: frozenset[str] = frozenset(
    {
        "estop_at_s",
        "estop_category",
        "stop_time_s",
        "period_s",
        "amplitude_scale",
        "blend_s",
        "gait_offsets_deg",  # joint name → offset (deg)
        "gains",  # controller gains over the profile's
        "model_every_ticks",
        "trajectory_options",
        "belt_adapted",  # flat form of trajectory_options.belt_adapted
        # tracking warnings judged from the telemetry (therapy.tracking_warning)
        "tracking_warning_deg",
        "tracking_warning_hold_s",
    }
)

SPEC_KEYS_IN_PARAMETERS: tuple[str, ...] = (
    "speed",
    "controller",
    "seed",
    "scenario",
    "friction",
    "sim",
    "dt_s",
)

LIVE_ONLY_PARAMETERS: frozenset[str] = frozenset({"mode"})

#: Spellings no longer accepted → the one name each parameter has, and the factor from the old
#: value's unit to the kept one's. Refused in plans and live changes with a message naming
#: the kept name; sessions recorded with them are rewritten (`upgrade_spellings`: the
#: database by its migration, a recording's events when they are replayed).
RETIRED_SPELLINGS: dict[str, tuple[str, float]] = {
    "band_rad": ("band_deg", 180.0 / math.pi),
    "tolerance_rad": ("band_deg", 180.0 / math.pi),
    "viscous_nm_s_per_rad": ("resistance", 1.0),
    "stiffness": ("stiffness_nm_per_rad", 1.0),
}

SIM_OPTIONS: frozenset[str] = frozenset(
    {
        "noise_q_rad",
        "noise_qd_rad_s",
        "noise_force_n",
        "quantisation_counts_per_rev",
        "body_weight_support_pct",
        "back_load_kg",
        "treadmill_speed_m_s",
        "friction",
        "spring",
        "knee_spring_k_nm_per_rad",
        "harness_stiffness_n_per_m",
        "balance_assist",
        "patient_torque_noise_nm",
        "contacts",
        "visuals",
        "strength_pct",
        "spasticity",
        "fatigue_per_min",
        "intent",
        "intent_phase_lag_s",
        "intent_variability_rad",
        "gait_period_s",
        "gait_speed",
        "gait_blend_in_s",
        "belt_start_s",
        "belt_stop_at_s",
        "noise",
        "quantisation",
    }
)

TRAJECTORY_OPTIONS: frozenset[str] = frozenset(
    {"belt_adapted", "targets", "repetitions", "peaks", "leg"}
)

#: What a plan's (``SessionPlan``'s) ``parameters`` accept: the spec keys are its own fields.
PLAN_PARAMETERS: frozenset[str] = MODE_PARAMETERS | SESSION_PARAMETERS
#: What a session's or plan's ``parameters`` accept in the API (spec keys travel in them).
API_PARAMETERS: frozenset[str] = PLAN_PARAMETERS | frozenset(SPEC_KEYS_IN_PARAMETERS)
#: What a live change of a running or paused session accepts.
LIVE_PARAMETERS: frozenset[str] = API_PARAMETERS | LIVE_ONLY_PARAMETERS


class UnknownParameterError(ValueError):
    """A name the session does not know; the message names it and the accepted ones."""


def retired_spelling_error(key: str) -> str | None:
    """The refusal of a retired spelling, naming the kept name (None if ``key`` is not one)."""
    kept = RETIRED_SPELLINGS.get(key)
    if kept is None:
        return None
    return f"parameter {key!r} is no longer accepted: use {kept[0]!r} ({DOCS})"


def upgrade_spellings(parameters: Mapping[str, Any]) -> dict[str, Any]:
    """``parameters`` with each retired spelling replaced by its kept name, the value
    converted to the kept name's unit (a recorded session's, so that it replays)."""
    out: dict[str, Any] = {}
    for key, value in parameters.items():
        kept = RETIRED_SPELLINGS.get(key)
        if kept is None:
            out[key] = value
        elif kept[0] not in parameters:
            try:
                out[kept[0]] = float(value) * kept[1]
            except (TypeError, ValueError):
                out[kept[0]] = value
    return out


def _refusal(where: str, unknown: Iterable[str], accepted: frozenset[str], hint: str) -> str:
    for key in sorted(unknown):
        retired = retired_spelling_error(key)
        if retired is not None:
            return f"{where}: {retired}"
    parts = []
    for key in sorted(unknown):
        close = difflib.get_close_matches(key, sorted(accepted), n=1, cutoff=0.75)
        parts.append(f"{key!r} (did you mean {close[0]!r}?)" if close else repr(key))
    s = "s" if len(parts) > 1 else ""
    return (
        f"{where}: unknown key{s} {', '.join(parts)}{hint}; accepted: "
        f"{', '.join(sorted(accepted))} (see {DOCS})"
    )


def _check_nested(where: str, value: Any, accepted: frozenset[str]) -> None:
    if isinstance(value, Mapping):
        unknown = set(value) - accepted
        if unknown:
            raise UnknownParameterError(_refusal(where, unknown, accepted, ""))


def check_sim_options(sim: Mapping[str, Any] | None, where: str = "sim") -> None:
    """UnknownParameterError for a key ``sim.SimOptions`` does not have."""
    _check_nested(where, sim, SIM_OPTIONS)


def check_parameter_names(
    parameters: Mapping[str, Any] | None, *, accepted: frozenset[str] = API_PARAMETERS
) -> None:
    """UnknownParameterError naming each key of ``parameters`` (and of its ``sim`` and
    ``trajectory_options`` dicts) that is not in ``accepted``. Values are not checked here:
    they keep their own checks (``mode_parameters``, ``SessionPlan``, ``SimOptions``)."""
    prm = dict(parameters or {})
    unknown = set(prm) - accepted
    if unknown:
        hint = ""
        if accepted is PLAN_PARAMETERS and unknown & set(SPEC_KEYS_IN_PARAMETERS):
            hint = " (speed, scenario, sim, ... are plan fields: write them beside parameters)"
        elif "mode" in unknown:
            hint = " (mode changes live, while the session runs or is paused)"
        raise UnknownParameterError(_refusal("parameters", unknown, accepted, hint))
    if "sim" in accepted:
        check_sim_options(prm.get("sim"), "parameters.sim")
    _check_nested(
        "parameters.trajectory_options", prm.get("trajectory_options"), TRAJECTORY_OPTIONS
    )
