"""exo batch: grid validation, axis mapping, 1 worker = 2 workers, one-line errors."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from backend.cli import app
from backend.services import simulations as sims

#: A small, quick grid: 2 strengths × 2 guidance levels on the 3-DOF treadmill robot.
GRID_TOML = """
[study]
name = "assist-sweep"

[base]
device = "treadmill-3dof"
mode = "active-assist"
speed = "VerySlow"
duration_s = 0.25
seed = 3

[patients]
strength_pct = [10, 60]

[grid]
guidance_pct = [30, 80]
"""


def _identity(plan: Mapping[str, Any]) -> dict[str, Any]:
    return dict(plan)


def test_grid_expands_in_axis_order_and_maps_short_names() -> None:
    data = {
        "base": {"device": "full-7dof", "height_m": 1.7, "patient": {"mass_kg": 70}},
        "patients": {"height_m": [1.6, 1.8], "spasticity": [0.0, 0.5]},
        "grid": {"mode": ["passive", "active-assist"], "guidance_pct": [50]},
    }
    grid = sims.grid_from_mapping(data, normalise=_identity)
    assert len(grid.cases) == 2 * 2 * 2 * 1
    assert grid.axis_names == ("height_m", "spasticity", "mode", "guidance_pct")
    first, last = grid.cases[0], grid.cases[-1]
    assert first["patient"] == {"height_m": 1.6, "mass_kg": 70}
    assert first["sim"] == {"spasticity": 0.0}
    assert first["parameters"] == {"guidance_pct": 50}
    assert last["patient"]["height_m"] == 1.8 and last["mode"] == "active-assist"
    # the last axis varies fastest
    assert [c["mode"] for c in grid.cases[:2]] == ["passive", "active-assist"]
    assert grid.labels[1] == {
        "height_m": 1.6,
        "spasticity": 0.0,
        "mode": "active-assist",
        "guidance_pct": 50,
    }


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"bogus": {}}, "unknown section"),
        ({"grid": {"mode": "passive"}}, "must be a list"),
        ({"grid": {"mode": []}}, "empty list"),
        ({"grid": {"mode": ["passive", "passive"]}}, "duplicate values"),
        ({"patients": {"shoe_size": [40]}}, "unknown patient axis"),
        ({"patients": {"height_m": [1.7]}, "grid": {"height_m": [1.8]}}, "given twice"),
        ({"grid": {"seed": list(range(11))}}, "exceed the limit of 10"),
        ({"base": [1, 2]}, "[base] must be a table"),
    ],
)
def test_bad_grids_are_refused_naming_the_problem(data: dict[str, Any], message: str) -> None:
    with pytest.raises(sims.GridError, match=message.replace("[", r"\[").replace("]", r"\]")):
        sims.grid_from_mapping(data, max_cases=10, normalise=_identity)


def test_a_bad_plan_value_names_the_case_and_field() -> None:
    data = {"base": {"device": "treadmill-3dof"}, "grid": {"mode": ["passive", "flying"]}}
    with pytest.raises(sims.GridError, match=r"mode=flying.*mode must be one of"):
        sims.grid_from_mapping(data)


def test_cli_bad_grids_give_one_line_errors_and_exit_2(tmp_path: Path) -> None:
    runner = CliRunner()
    cases = {
        "missing.toml": None,
        "broken.toml": "[base\nmode = 1",
        "badmode.toml": '[base]\ndevice = "treadmill-3dof"\nmode = "flying"\n',
        "notlist.toml": '[grid]\nmode = "passive"\n',
        # names outside therapy.parameters' registry, refused before any case runs
        "typo.toml": '[base]\ndevice = "treadmill-3dof"\n[grid]\n"parameters.guidence_pct" = [1]\n',
        "simtypo.toml": '[base]\ndevice = "treadmill-3dof"\n[grid]\n"sim.spastisity" = [0.1]\n',
    }
    for name, text in cases.items():
        path = tmp_path / name
        if text is not None:
            path.write_text(text)
        result = runner.invoke(app, ["batch", str(path), "--out", str(tmp_path / "o")])
        assert result.exit_code == 2, (name, result.output)
        lines = [ln for ln in result.output.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), (name, result.output)
        if "typo" in name:
            assert "guidence_pct" in lines[0] or "spastisity" in lines[0], result.output
        assert "Traceback" not in result.output
    grid = tmp_path / "g.toml"
    grid.write_text(GRID_TOML)
    bad_workers = runner.invoke(app, ["batch", str(grid), "--workers", "0"])
    assert bad_workers.exit_code == 2 and "--workers" in bad_workers.output


def test_two_workers_give_the_same_results_as_one(tmp_path: Path) -> None:
    grid_path = tmp_path / "grid.toml"
    grid_path.write_text(GRID_TOML)
    runner = CliRunner()
    outs = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        result = runner.invoke(
            app,
            ["batch", str(grid_path), "--workers", str(workers), "--out", str(out),
             "--no-progress", "--no-plots", "--telemetry"],
        )  # fmt: skip
        assert result.exit_code == 0, result.output
        outs[workers] = out
    one, two = outs[1], outs[2]
    assert (one / "summary.csv").read_bytes() == (two / "summary.csv").read_bytes()
    assert (one / "summary.parquet").read_bytes() == (two / "summary.parquet").read_bytes()
    # same inputs and seed: every case's files byte for byte (wall clock only in timing.json)
    for case in sorted((one / "cases").iterdir()):
        for name in ("report.json", "telemetry.parquet", "plan.json"):
            assert (case / name).read_bytes() == (two / "cases" / case.name / name).read_bytes()
        assert "wall_s" not in (case / "report.json").read_text()
    rows = pq.read_table(one / "summary.parquet").to_pylist()
    assert [r["case"] for r in rows] == [0.0, 1.0, 2.0, 3.0]
    assert all(r["error"] == "" for r in rows)
    assert {(r["strength_pct"], r["guidance_pct"]) for r in rows} == {
        (10.0, 30.0), (10.0, 80.0), (60.0, 30.0), (60.0, 80.0)
    }  # fmt: skip
    # each case ran the plan of its row: the saved plan carries the axis values
    plan = json.loads((one / "cases" / "00003" / "plan.json").read_text())
    assert plan["patient"]["strength_pct"] == 60 and plan["parameters"]["guidance_pct"] == 80
    timing = json.loads((two / "timing.json").read_text())
    assert timing["workers"] == 2 and timing["cases"] == 4


def test_unknown_short_names_are_refused_not_passed_on() -> None:
    with pytest.raises(sims.GridError, match="unknown plan field 'guidence_pct'"):
        sims.grid_from_mapping({"grid": {"guidence_pct": [40]}}, normalise=_identity)
    with pytest.raises(sims.GridError, match="unknown plan field 'duratoin_s'"):
        sims.grid_from_mapping({"base": {"duratoin_s": 3}}, normalise=_identity)
    explicit = sims.grid_from_mapping(
        {"grid": {"parameters.trajectory_options": [{"reps": 2}]}}, normalise=_identity
    )
    assert explicit.cases[0]["parameters"] == {"trajectory_options": {"reps": 2}}
    # a plan taken verbatim (the API's single plan): no short names
    verbatim = sims.grid_from_mapping(
        {"base": {"guidance_pct": 3}}, normalise=_identity, shorthand=False
    )
    assert verbatim.cases[0] == {"guidance_pct": 3}


def test_comparison_plots_one_per_metric(tmp_path: Path) -> None:
    grid = sims.grid_from_mapping(
        {"grid": {"strength_pct": [0, 50, 100], "mode": ["passive", "active-assist"]}},
        normalise=_identity,
    )
    rows = [
        sims.summary_row(i, label, {"summary": {"tracking_rms_deg": 0.1 * i}}, None)
        for i, label in enumerate(grid.labels)
    ]
    paths = sims.comparison_plots(tmp_path, grid, rows)
    # only the metric present in the rows is plotted (x = strength, one line per mode)
    assert [p.name for p in paths] == ["compare_tracking_rms_deg.png"]
    assert paths[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    csv = sims.rows_to_csv(rows).splitlines()
    assert csv[0].startswith("case,strength_pct,mode,tracking_rms_deg")
    assert len(csv) == 1 + 6


def test_a_failing_case_is_a_row_with_its_error_and_exit_1(tmp_path: Path) -> None:
    grid = tmp_path / "g.toml"
    # noise 5.0 passes the plan check but the simulator refuses it when the case starts
    grid.write_text(
        '[base]\ndevice = "treadmill-3dof"\nscenario = "suspended"\nduration_s = 0.05\n'
        '[grid]\n"sim.noise" = [0.0, 5.0]\n'
    )
    out = tmp_path / "o"
    result = CliRunner().invoke(
        app, ["batch", str(grid), "--out", str(out), "--no-progress", "--no-plots"]
    )
    assert result.exit_code == 1, result.output
    assert "1 of 2 cases failed" in result.output
    rows = pq.read_table(out / "summary.parquet").to_pylist()
    assert rows[0]["error"] == "" and rows[0]["simulated_s"] is not None
    assert "noise" in rows[1]["error"] and rows[1]["tracking_rms_deg"] is None


def test_workers_run_numerical_libraries_single_threaded() -> None:
    """One worker = one core: the fork server (and so every worker) starts with one thread
    for OpenBLAS / OpenMP, so a 1-worker baseline cannot borrow the second core."""
    import concurrent.futures as cf
    import os

    from backend.services import simulations as sims

    names = sorted(sims.SINGLE_THREAD_ENV)
    before = {k: os.environ.get(k) for k in names}
    ctx = sims._pool_context()
    assert {k: os.environ.get(k) for k in names} == before  # ours is left as it was
    with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
        env = pool.submit(sims._worker_environment, names).result(timeout=60)
    for name in names:
        assert env[name] == (before[name] or "1"), name


def test_a_workers_first_case_finds_everything_loaded_in_the_fork_server() -> None:
    """Workers fork from a server that imported what a case imports and loaded the compiled
    tick: a fresh process that imports WORKER_PRELOAD imports nothing of ours (nor numba) for
    its first cases, and runs a legs-free passive case compiled without compiling or loading
    the tick again."""
    import subprocess
    import sys

    code = """
import importlib, sys
from backend.services import simulations as sims
for name in sims.WORKER_PRELOAD:
    importlib.import_module(name)
from sim import compiled_tick
loaded = len(compiled_tick._run_ticks.overloads)
before = set(sys.modules)
for extra in ({"device": "full-7dof", "mode": "passive", "scenario": "suspended"},
              {"device": "treadmill-3dof", "mode": "active-assist", "scenario": "suspended"}):
    grid = sims.grid_from_mapping({"base": {**extra, "duration_s": 0.3}})
    outcome = sims._run_case(0, grid.cases[0], None, False)
    assert outcome.error is None, outcome.error
new = sorted(m for m in set(sys.modules) - before
             if m.split(".")[0] in ("therapy", "sim", "backend", "hardware", "numba"))
print(int(compiled_tick.enabled()), loaded, len(compiled_tick._run_ticks.overloads), *new)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    enabled, loaded, after, *new = out.stdout.split()
    assert new == []
    if enabled == "1":  # EXO_COMPILED_TICK=0: every tick in Python, nothing to load
        assert int(loaded) >= 1 and int(after) == int(loaded)
