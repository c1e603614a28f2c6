"""Session/plan parameter names (therapy.parameters' registry) at every API entry, on SQLite and
PostgreSQL: an unknown key is a 422 naming it; every name the product itself sends is
accepted (the dashboard's form and sliders, with_gait_defaults, the schemas' examples, the
README's batch grid, the benchmarks' sessions)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

from backend.api.devices import device_names, with_gait_defaults
from backend.main import default_jobs
from tests.backend.conftest import Api, ApiFactory, patient_body
from therapy import parameters as reg

V1 = "/api/v1"
ROOT = Path(__file__).resolve().parents[2]
# legs in the air: a plain passive gait every device can follow (no feasibility refusal)
SUSPENDED = {"device": "treadmill-3dof", "mode": "passive", "trajectory": "gait"}


def _patient(api: Api) -> int:
    r = api.post(f"{V1}/patients", "ther1", json=patient_body(mrn="MRN-PRM"))
    assert r.status_code == 201, r.text
    pid: int = r.json()["id"]
    return pid


def _refused(r: Any, *needles: str) -> None:
    assert r.status_code == 422, r.text
    for needle in needles:
        assert needle in r.text, r.text


def test_an_unknown_key_is_422_naming_it_at_every_entry(api: Api) -> None:
    pid = _patient(api)
    ad_hoc = {**SUSPENDED, "patient_id": pid, "duration_s": 5}
    # ad-hoc session: the report's two examples
    r = api.post(f"{V1}/sessions", "ther1", json={**ad_hoc, "parameters": {"warp": 1}})
    _refused(r, "warp", "accepted: ", "guidance_pct", "CONTRACTS.md")
    r = api.post(
        f"{V1}/sessions",
        "ther1",
        json={**ad_hoc, "mode": "active-assist", "parameters": {"guidence_pct": 40}},
    )
    _refused(r, "guidence_pct", "did you mean 'guidance_pct'")
    # plans: create and update
    plan_body = {**SUSPENDED, "patient_id": pid, "name": "p", "duration_s": 5}
    r = api.post(
        f"{V1}/plans", "ther1", json={**plan_body, "parameters": {"scenario": "suspended", "x": 1}}
    )
    _refused(r, "'x'")
    r = api.post(
        f"{V1}/plans", "ther1", json={**plan_body, "parameters": {"scenario": "suspended"}}
    )
    assert r.status_code == 201, r.text
    plan_id = r.json()["id"]
    r = api.patch(f"{V1}/plans/{plan_id}", "ther1", json={"parameters": {"belt_adaptd": True}})
    _refused(r, "belt_adaptd", "did you mean 'belt_adapted'")
    # session from the plan, with extra parameters
    r = api.post(
        f"{V1}/sessions", "ther1", json={"plan_id": plan_id, "parameters": {"estop_at": 2}}
    )
    _refused(r, "estop_at", "estop_at_s")
    r = api.post(f"{V1}/sessions", "ther1", json={"plan_id": plan_id})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    # parameter change of a scheduled session (stored for its start)
    patch = f"{V1}/sessions/{sid}/parameters"
    _refused(api.patch(patch, "ther1", json={"parameters": {"warp": 1}}), "warp")
    # mode (and the modes' own live spellings) change only live
    _refused(api.patch(patch, "ther1", json={"parameters": {"mode": "active"}}), "'mode'", "live")
    _refused(api.patch(patch, "ther1", json={"parameters": {"band_rad": 0.1}}), "band_rad")
    r = api.patch(patch, "ther1", json={"parameters": {"estop_at_s": 2.0}})
    assert r.status_code == 200, r.text
    assert r.json()["parameters"]["estop_at_s"] == 2.0
    # nothing refused was stored
    assert "warp" not in api.get(f"{V1}/sessions/{sid}", "ther1").json()["parameters"]


def test_values_keep_their_own_checks(api: Api) -> None:
    pid = _patient(api)
    body = {**SUSPENDED, "patient_id": pid, "duration_s": 5, "mode": "active-assist"}
    r = api.post(f"{V1}/sessions", "ther1", json={**body, "parameters": {"guidance_pct": 180}})
    _refused(r, "guidance_pct must be within")


def _simulations(make_api: ApiFactory) -> Api:
    # accepted or refused, nothing runs
    return make_api(jobs_factory=lambda s: default_jobs(s, execute=False))


def test_simulations_refuse_unknown_and_nested_sim_keys(make_api: ApiFactory) -> None:
    api = _simulations(make_api)
    plan = {"device": "treadmill-3dof", "scenario": "suspended", "mode": "passive", "seed": 1}
    post = lambda body: api.post(f"{V1}/simulations", "res", json=body)  # noqa: E731
    _refused(post({"plan": {**plan, "parameters": {"warp": 1}}}), "warp", "accepted")
    _refused(
        post({"plan": {**plan, "sim": {"body_weight_suport_pct": 20}}}),
        "body_weight_suport_pct",
        "did you mean 'body_weight_support_pct'",
    )
    _refused(
        post({"grid": {"base": plan, "grid": {"sim.spastisity": [0.1, 0.2]}}}),
        "spastisity",
        "spasticity",
    )
    _refused(
        post({"grid": {"base": plan, "grid": {"parameters.guidence_pct": [40, 60]}}}),
        "guidence_pct",
    )
    ok = post({"plan": {**plan, "sim": {"spasticity": 0.2}, "parameters": {"blend_s": 1.0}}})
    assert ok.status_code == 202, ok.text
    assert api.get(f"{V1}/simulations", "res").json()  # only the accepted one was queued
    api.app.state.simulations.close()


# ---- every parameter the product itself sends ---------------------------------------------


def _dashboard_parameters() -> dict[str, set[str]]:
    """The names the dashboard sends: the session form (``parameters.X = ``) and the live
    sliders (``slider("X", ...)``, plus ``mode`` when guidance is lowered in passive)."""
    app = (ROOT / "frontend_static/js/app.js").read_text(encoding="utf-8")
    live = (ROOT / "frontend_static/js/live.js").read_text(encoding="utf-8")
    form = set(re.findall(r"\bparameters\.([a-z_]+) = ", app))
    sliders = set(re.findall(r"""\bslider\("([a-z_]+)",""", live))
    if "change.mode = " in live:
        sliders.add("mode")
    return {"form": form, "live": sliders}


def _readme_grid() -> dict[str, Any]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    block = re.search(r"```toml\n(\[base\].*?)```", text, re.S)
    assert block, "README's batch grid example"
    return tomllib.loads(block.group(1))


def test_every_parameter_the_product_sends_is_accepted(make_api: ApiFactory) -> None:
    from backend.schemas.plans import _EXAMPLE
    from backend.schemas.sessions import ParameterChange, SessionCreate
    from backend.services import simulations as sims

    dash = _dashboard_parameters()
    # the collection found what the dashboard is known to send (a changed file fails here)
    assert {"guidance_pct", "speed", "belt_adapted", "scenario", "resistance"} <= dash["form"]
    assert {"guidance_pct", "resistance", "speed", "mode"} <= dash["live"]
    reg.check_parameter_names(dict.fromkeys(dash["form"], 1))
    reg.check_parameter_names(dict.fromkeys(dash["live"], 1), accepted=reg.LIVE_PARAMETERS)
    # with_gait_defaults: every device, both treadmill-setting spellings
    for device in device_names():
        for prm in ({}, {"scenario": "treadmill"}, {"trajectory_options": {"belt_adapted": 0}}):
            reg.check_parameter_names(with_gait_defaults(device, "passive", "gait", prm))
    # the schemas' own examples
    reg.check_parameter_names(_EXAMPLE["parameters"])
    for ex in SessionCreate.model_config["json_schema_extra"]["examples"]:  # type: ignore[index]
        reg.check_parameter_names(ex.get("parameters"))
    for ex in ParameterChange.model_config["json_schema_extra"]["examples"]:  # type: ignore[index]
        reg.check_parameter_names(ex["parameters"], accepted=reg.LIVE_PARAMETERS)
    # shorthands of the batch grids and the README's grid (its cases normalised as exo batch)
    reg.check_parameter_names(dict.fromkeys(sims.PARAMETER_SHORTHANDS, 1))
    assert len(sims.grid_from_mapping(_readme_grid()).cases) == 9
    # the benchmarks' API sessions
    bench = (ROOT / "benchmarks/bench_api.py").read_text(encoding="utf-8")
    for keys in re.findall(r'"(?:treadmill|suspended)": (\{[^}]*\})', bench):
        reg.check_parameter_names(dict.fromkeys(re.findall(r'"([a-z_]+)":', keys), 1))

    # and through the API: the dashboard's form body for each scenario it offers
    api = make_api()
    pid = _patient(api)
    for mode, prm in (
        ("passive", {"speed": "Free", "scenario": "suspended"}),
        ("active-assist", {"guidance_pct": 60, "speed": "Free", "scenario": "suspended"}),
        ("active-resist", {"resistance": 10, "speed": "Free", "scenario": "suspended"}),
    ):
        body = {**SUSPENDED, "patient_id": pid, "mode": mode, "duration_s": 5, "parameters": prm}
        r = api.post(f"{V1}/sessions", "ther1", json=body)
        assert r.status_code == 201, (mode, r.text)
    # an API client's passive treadmill gait: with_gait_defaults fills speed / belt_adapted
    body = {"patient_id": pid, "device": "full-7dof", "mode": "passive", "trajectory": "gait"}
    r = api.post(f"{V1}/sessions", "ther1", json={**body, "duration_s": 20, "parameters": {}})
    assert r.status_code == 201, r.text
    assert set(r.json()["parameters"]) <= reg.API_PARAMETERS
