"""The golden cases: plans and seam specs whose outputs are recorded under ``data/``.

Each case is ``{"name", "kind": "simulate" | "server_session", "plan" | "seam_spec",
"commands", "sampled"}``; ``sampled`` cases run in the default test, all of them with
``EXO_GOLDEN_ALL=1``.
"""

from __future__ import annotations

from typing import Any

DEVICES = ("full-7dof", "hemiplegic-2dof", "hiprot-4dof", "loadcarry-2dof", "treadmill-3dof")
MODES = ("passive", "active", "active-assist", "active-resist", "mirror")
PATIENT = {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "left"}

SIMULATE_S = 2.0
SERVER_S = 3.5
#: Ticks of the in-session commands (1 kHz): pause, resume, a live change, an e-stop.
PAUSE_TICK, RESUME_TICK, CHANGE_TICK, ESTOP_TICK = 700, 1300, 1800, 3000

#: A live parameter change valid for each mode (passive and active have no parameters of their
#: own: their change switches mode, as a therapist lowering guidance does).
LIVE_CHANGE: dict[str, dict[str, Any]] = {
    "passive": {"mode": "active-assist", "guidance_pct": 60.0},
    "active": {"mode": "active-resist", "resistance": 5.0},
    "active-assist": {"guidance_pct": 40.0},
    "active-resist": {"resistance": 8.0},
    "mirror": {"phase_offset": 0.25},
}
#: A live change each mode refuses (the outcome is recorded; nothing is applied).
REFUSED_CHANGE: dict[str, dict[str, Any]] = {
    "passive": {"guidance_pct": 50.0},
    "active-resist": {"phase_offset": 0.3},
}


def _plan(device: str, mode: str, friction: bool, **extra: Any) -> dict[str, Any]:
    plan: dict[str, Any] = {
        "device": device,
        "mode": mode,
        "scenario": "suspended",
        "trajectory": "gait",
        "speed": "Free",
        "duration_s": SIMULATE_S,
        "friction": friction,
        "seed": 0,
        "patient": dict(PATIENT),
        "parameters": {},
    }
    plan.update(extra)
    return plan


def _seam(device: str, mode: str, session_id: int, **parameters: Any) -> dict[str, Any]:
    return {
        "session_id": session_id,
        "device": device,
        "mode": mode,
        "trajectory": "gait",
        "duration_s": SERVER_S,
        "strides": None,
        "patient": {**PATIENT, "rom_rad": {}},
        "parameters": {"scenario": "suspended", "seed": 0, **parameters},
    }


def _commands(mode: str) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = [
        {"tick": PAUSE_TICK, "kind": "pause"},
        {"tick": RESUME_TICK, "kind": "resume"},
    ]
    if mode in REFUSED_CHANGE:
        out.append(
            {
                "tick": CHANGE_TICK - 100,
                "kind": "set_parameters",
                "parameters": REFUSED_CHANGE[mode],
            }
        )
    out.append({"tick": CHANGE_TICK, "kind": "set_parameters", "parameters": LIVE_CHANGE[mode]})
    out.append({"tick": ESTOP_TICK, "kind": "estop"})
    return out


def _simulate_case(name: str, plan: dict[str, Any]) -> dict[str, Any]:
    return {"name": name, "kind": "simulate", "plan": plan}


def _server_case(name: str, seam: dict[str, Any], commands: list[dict[str, Any]]) -> dict[str, Any]:
    return {"name": name, "kind": "server_session", "seam_spec": seam, "commands": commands}


def _matrix() -> list[dict[str, Any]]:
    cases: list[dict[str, Any]] = []
    for device in DEVICES:
        for mode in MODES:
            for friction in (True, False):
                name = f"sim-{device}-{mode}-friction-{'on' if friction else 'off'}"
                cases.append(_simulate_case(name, _plan(device, mode, friction)))
    for i, device in enumerate(DEVICES):
        for j, mode in enumerate(MODES):
            seam = _seam(device, mode, 100 + 10 * i + j)
            cases.append(_server_case(f"server-{device}-{mode}", seam, _commands(mode)))
    return cases


def _options() -> list[dict[str, Any]]:
    """Non-default options."""
    return [
        _simulate_case(
            "sim-opt-estop-at-in-plan",
            _plan(
                "treadmill-3dof", "passive", True, duration_s=2.5, parameters={"estop_at_s": 1.5}
            ),
        ),
        _simulate_case("sim-opt-seed-7", _plan("full-7dof", "active-assist", True, seed=7)),
        _simulate_case(
            "sim-opt-treadmill-scenario",
            _plan("treadmill-3dof", "passive", True, scenario="treadmill"),
        ),
        _simulate_case(
            "sim-opt-treadmill-scenario-belt-adapted",
            _plan(
                "treadmill-3dof",
                "passive",
                True,
                scenario="treadmill",
                speed="VerySlow",
                parameters={"trajectory_options": {"belt_adapted": True}},
            ),
        ),
        _simulate_case(
            "sim-opt-treadmill-full-7dof-assist",
            _plan(
                "full-7dof",
                "active-assist",
                True,
                scenario="treadmill",
                speed="Slow",
                parameters={"guidance_pct": 70.0},
            ),
        ),
        _simulate_case(
            "sim-opt-hemiplegic-mirror",
            _plan(
                "hemiplegic-2dof",
                "mirror",
                True,
                scenario="hemiplegic",
                speed="VerySlow",  # the fastest the mirrored knee's drive follows
                duration_s=3.0,
                seed=3,
                patient={"height_m": 1.75, "mass_kg": 75.0, "affected_side": "right"},
                parameters={"phase_offset": 0.5},
            ),
        ),
        _simulate_case(
            "sim-opt-loadcarry-sit-to-stand",
            _plan(
                "loadcarry-2dof",
                "passive",
                True,
                scenario="sit-to-stand",
                trajectory="sit_to_stand",
            ),
        ),
        _simulate_case(
            "sim-opt-hiprot-fast-pd-gravity",
            _plan("hiprot-4dof", "passive", True, speed="VeryFast", controller="pd_gravity"),
        ),
        _server_case(
            "server-opt-treadmill-seed-5",
            _seam(
                "treadmill-3dof",
                "active-assist",
                900,
                seed=5,
                scenario="treadmill",
                speed="VerySlow",  # the patient's own gait within the ankle drive's speed
                guidance_pct=80.0,
            ),
            _commands("active-assist"),
        ),
        _server_case(
            "server-opt-hemiplegic-mirror",
            {
                **_seam(
                    "hemiplegic-2dof",
                    "mirror",
                    901,
                    scenario="hemiplegic",
                    seed=3,
                    speed="VerySlow",
                ),
                "patient": {
                    "height_m": 1.75,
                    "mass_kg": 75.0,
                    "affected_side": "right",
                    "rom_rad": {},
                },
            },
            _commands("mirror"),
        ),
        # the same plan as sim-treadmill-3dof-passive-friction-on, no commands: the two paths
        _server_case(
            "server-opt-no-commands-treadmill-3dof-passive",
            {**_seam("treadmill-3dof", "passive", 902, friction=True), "duration_s": SIMULATE_S},
            [],
        ),
    ]


#: The default test's deterministic sample: every device and every mode at least once
#: (a Latin square over device × mode, friction alternating), every server session, every
#: non-default option.
def _sampled(case: dict[str, Any]) -> bool:
    if case["kind"] == "server_session" or case["name"].startswith("sim-opt-"):
        return True
    plan = case["plan"]
    i, j = DEVICES.index(plan["device"]), MODES.index(plan["mode"])
    return (i + j) % len(MODES) in (0, 2) and plan["friction"] == bool(j % 2 == 0)


CASES: list[dict[str, Any]] = [{**c, "sampled": False} for c in _matrix() + _options()]
for _case in CASES:
    _case["sampled"] = _sampled(_case)
BY_NAME: dict[str, dict[str, Any]] = {c["name"]: c for c in CASES}
assert len(BY_NAME) == len(CASES), "case names must be unique"
