"""The registry of session/plan parameter names (therapy.parameters): every name the code reads
is registered, every registered name is accepted, anything else is refused naming it."""

from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path
from typing import Any

import pytest

from therapy import parameters as reg
from therapy.plan import SessionPlan

ROOT = Path(__file__).resolve().parents[2]

#: A valid value for every name a plan's parameters accept (kept equal to the registry below).
PLAN_EXAMPLE: dict[str, Any] = {
    "guidance_pct": 60.0,
    "band_deg": 4.0,
    "adaptive": False,
    "resistance": 5.0,
    "stiffness_nm_per_rad": 2.0,
    "phase_offset": 0.5,
    "estimate_period": False,
    "estop_at_s": 3.0,
    "estop_category": 0,
    "stop_time_s": 0.5,
    "period_s": 1.2,
    "amplitude_scale": 0.8,
    "blend_s": 1.5,
    "gait_offsets_deg": {"right_knee_flexion": 2.0},
    "gains": {"kp": 100.0},
    "model_every_ticks": 5,
    "trajectory_options": {"repetitions": 2, "leg": "left"},
    "belt_adapted": False,
    "tracking_warning_deg": 5.0,
    "tracking_warning_hold_s": 0.5,
}


def _reads(paths: list[str], pattern: str) -> set[str]:
    out: set[str] = set()
    for p in paths:
        out |= set(re.findall(pattern, (ROOT / p).read_text(encoding="utf-8")))
    return out


def test_every_name_the_code_reads_is_registered() -> None:
    # prm.get("x") / prm["x"] / spec.parameters.get("x") / self.parameters.get("x")
    read = _reads(
        [
            "therapy/loop.py",
            "therapy/plan.py",
            "therapy/reference.py",
            "therapy/engine.py",
            "therapy/feasibility.py",
            "backend/services/runner.py",
        ],
        r"""(?:\bprm|parameters)(?:\.get\(|\[)"([a-z_]+)\"""",
    )
    assert {"guidance_pct", "estop_at_s", "estop_category", "gains", "period_s"} <= read
    assert read <= reg.PLAN_PARAMETERS, read - reg.PLAN_PARAMETERS
    # the trajectory options build_trajectory / uses_treadmill_gait read
    opts = _reads(
        ["therapy/trajectories.py", "therapy/treadmill_gait.py"],
        r"""(?:\bopts|\(options or \{\}\))\.get\("([a-z_]+)\"""",
    )
    assert {"targets", "repetitions", "peaks", "leg", "belt_adapted"} == opts
    assert opts <= reg.TRAJECTORY_OPTIONS
    # simulator options read from a spec's sim dict
    sim = _reads(
        [
            "therapy/loop.py",
            "therapy/reference.py",
            "therapy/feasibility.py",
            "therapy/treadmill_gait.py",
        ],
        r"""(?:\(spec\.sim or \{\}\)|\bo)\.get\("([a-z_]+)\"""",
    )
    assert {"treadmill_speed_m_s", "body_weight_support_pct", "belt_start_s"} <= sim
    assert sim <= reg.SIM_OPTIONS


def test_the_tracking_warning_settings_are_registered() -> None:
    tw = pytest.importorskip("therapy.tracking_warning")
    assert set(tw.PARAMETER_RANGES) <= reg.SESSION_PARAMETERS


def test_sim_options_are_exactly_the_simulators() -> None:
    pytest.importorskip("mujoco")
    from sim import SimOptions

    assert {f.name for f in fields(SimOptions)} | {"noise", "quantisation"} == reg.SIM_OPTIONS


def test_the_plan_moves_exactly_the_registrys_spec_keys() -> None:
    """A record's parameters carry the plan fields of `SPEC_KEYS_IN_PARAMETERS`: each is a
    plan field, and `SessionPlan.from_record` moves each one (and only those) out of them."""
    spec_fields = {f.name for f in fields(SessionPlan)}
    assert set(reg.SPEC_KEYS_IN_PARAMETERS) <= spec_fields
    values = {
        "speed": "Slow",
        "controller": "pid",
        "seed": 4,
        "scenario": "suspended",
        "friction": False,
        "sim": {"noise_q_rad": 1e-4},
        "dt_s": 0.002,
    }
    assert set(values) == set(reg.SPEC_KEYS_IN_PARAMETERS)
    plan = SessionPlan.from_record(
        {"device": "full-7dof", "mode": "passive", "parameters": {**values, "guidance_pct": 60.0}}
    )
    for key, value in values.items():
        assert getattr(plan, key) == value, key
        assert key not in plan.parameters, key
    assert plan.parameters["guidance_pct"] == 60.0


def test_every_registered_plan_parameter_is_accepted() -> None:
    assert set(PLAN_EXAMPLE) == reg.PLAN_PARAMETERS
    for mode in ("passive", "active-assist", "active-resist", "mirror"):
        spec = SessionPlan(mode=mode, scenario="suspended", parameters=dict(PLAN_EXAMPLE))
        assert spec.parameters["guidance_pct"] == 60.0
    SessionPlan(sim={"noise_q_rad": 1e-4, "spasticity": 0.2})


def test_every_api_parameter_reaches_the_spec() -> None:
    api = {
        **PLAN_EXAMPLE,
        "speed": "Slow",
        "controller": "pid",
        "seed": 4,
        "scenario": "suspended",
        "friction": False,
        "sim": {"noise_q_rad": 1e-4},
        "dt_s": 0.002,
        "mode": "active-assist",  # a live mode change recorded in a session's parameters
    }
    assert set(api) == reg.API_PARAMETERS | {"mode"}
    spec = SessionPlan.from_record({"device": "full-7dof", "mode": "passive", "parameters": api})
    assert (spec.speed, spec.controller, spec.seed, spec.dt_s) == ("Slow", "pid", 4, 0.002)
    assert spec.mode == "passive" and "mode" not in spec.parameters


@pytest.mark.parametrize(
    ("kwargs", "needles"),
    [
        ({"parameters": {"warp": 1}}, ["parameters", "'warp'", "accepted: ", "guidance_pct"]),
        ({"parameters": {"guidence_pct": 40}}, ["'guidence_pct'", "did you mean 'guidance_pct'"]),
        ({"parameters": {"warp": 1, "zap": 2}}, ["unknown keys 'warp', 'zap'"]),
        ({"parameters": {"speed": "Slow"}}, ["'speed'", "plan fields"]),
        ({"parameters": {"mode": "active"}}, ["'mode'", "live"]),
        (
            {"sim": {"body_weight_suport_pct": 30}},
            ["sim: unknown key 'body_weight_suport_pct'", "'body_weight_support_pct'"],
        ),
        (
            {"parameters": {"trajectory_options": {"reps": 2}}},
            ["parameters.trajectory_options: unknown key 'reps'", "repetitions"],
        ),
    ],
)
def test_an_unknown_name_is_refused_naming_it(kwargs: dict[str, Any], needles: list[str]) -> None:
    with pytest.raises(reg.UnknownParameterError) as err:
        SessionPlan(**kwargs)
    message = str(err.value)
    assert "\n" not in message and reg.DOCS in message
    for needle in needles:
        assert needle in message, message


def test_a_plan_file_with_a_typo_is_refused() -> None:
    with pytest.raises(ValueError, match="guidence_pct"):
        SessionPlan.from_dict({"mode": "active-assist", "parameters": {"guidence_pct": 40}})


def test_api_names_and_nested_sim_are_checked() -> None:
    reg.check_parameter_names({"speed": "Slow", "sim": {"spasticity": 0.1}, "belt_adapted": True})
    with pytest.raises(reg.UnknownParameterError, match="parameters.sim: unknown key 'spastic'"):
        reg.check_parameter_names({"sim": {"spastic": 0.1}})
    with pytest.raises(reg.UnknownParameterError, match="'mode'"):
        reg.check_parameter_names({"mode": "active"})
    reg.check_parameter_names({"mode": "active", "band_deg": 4.0}, accepted=reg.LIVE_PARAMETERS)
