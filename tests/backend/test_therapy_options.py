"""GET /therapy/options and the device views: the lists the dashboard builds its form, sliders
and labels from are therapy's own (one source), and the dashboard's scripts repeat none."""

from __future__ import annotations

import re
from pathlib import Path
from typing import get_args

import pytest

from backend.schemas.common import Mode
from tests.backend.conftest import Api
from therapy import modes, trajectories
from therapy.devices import load_device

V1 = "/api/v1"
JS = Path(__file__).resolve().parents[2] / "frontend_static" / "js"


def test_the_options_are_therapys_lists(api: Api) -> None:
    assert api.client.get(f"{V1}/therapy/options").status_code == 401
    r = api.get(f"{V1}/therapy/options", "res")
    assert r.status_code == 200, r.text
    opts = r.json()
    assert sorted(m["name"] for m in opts["modes"]) == sorted(modes.MODES)
    assert set(get_args(Mode)) == set(modes.MODES)  # the request schema accepts the same
    assert opts["gait_speeds"] == list(trajectories.GAIT_SPEEDS)
    assert opts["default_gait_speed"] in trajectories.GAIT_SPEEDS
    assert [t["name"] for t in opts["trajectories"]] == list(trajectories.TRAJECTORY_KINDS)
    assert [t["name"] for t in opts["trajectories"] if t["uses_speed"]] == ["gait"]
    assert opts["gait_joints"] == list(trajectories.GAIT_JOINTS)
    sim = pytest.importorskip("sim")
    assert sorted(s["name"] for s in opts["scenarios"]) == sorted(sim.SCENARIOS)
    assert opts["default_scenario"] in sim.SCENARIOS
    # every label is a sentence, not the bare name (the dashboard shows them)
    assert all(c["label"] for key in ("modes", "trajectories", "scenarios") for c in opts[key])
    assert [m["name"] for m in opts["modes"] if m["needs_affected_side"]] == ["mirror"]


def test_parameter_ranges_and_units_are_therapys(api: Api) -> None:
    params = {p["name"]: p for p in api.get(f"{V1}/therapy/options", "ther1").json()["parameters"]}
    assert set(params) == set(modes.PARAMETER_RANGES) == set(modes.PARAMETER_UNITS)
    for name, (lo, hi) in modes.PARAMETER_RANGES.items():
        p = params[name]
        assert (p["min"], p["max"]) == (lo, hi), name
        assert p["unit"] == modes.PARAMETER_UNITS[name] and p["unit"], name
        assert p["modes"] and set(p["modes"]) <= set(modes.MODES), name
        assert lo <= p["default"] <= hi, name
        # the range is the one the modes enforce: its ends pass, just outside is refused
        modes.mode_parameters("passive", {name: lo})
        modes.mode_parameters("passive", {name: hi})
        with pytest.raises(ValueError, match=name):
            modes.mode_parameters("passive", {name: hi + 1.0})
    assert params["guidance_pct"]["unit"] == "%" and params["guidance_pct"]["default"] == 100.0
    assert params["resistance"]["unit"] == "N·m·s/rad"
    assert params["guidance_pct"]["switches_mode"] == {"passive": "active-assist"}


def test_devices_name_their_joints_as_the_profiles_do(api: Api) -> None:
    for view in api.get(f"{V1}/devices", "ther1").json():
        profile = load_device(view["name"])
        assert [j["name"] for j in view["joints"]] == [j.name for j in profile.joints]
        one = api.get(f"{V1}/devices/{view['name']}", "ther1").json()
        assert one == view
    assert api.get(f"{V1}/devices/no-such-device", "ther1").status_code == 404


def test_the_dashboard_scripts_repeat_no_list() -> None:
    """Mode, speed, scenario and gait-joint names reach the dashboard from the API only."""
    names = {
        *modes.MODES,
        *trajectories.GAIT_SPEEDS,
        *trajectories.GAIT_JOINTS,
        "treadmill",
        "suspended",
        "overground",
        "hemiplegic",
        "seated",
        "supine",
        "sit-to-stand",
    }
    for script in ("app.js", "live.js"):
        text = (JS / script).read_text()
        literals = set(re.findall(r"""["'`]([A-Za-z_-]+)["'`]""", text))
        assert not literals & names, (script, sorted(literals & names))
