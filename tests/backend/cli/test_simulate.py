"""``exo simulate``: files, report, re-run from plan.json, and one-line errors (exit 2)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner, Result

from backend.cli import app
from therapy.devices import load_device

pytest.importorskip("sim")
runner = CliRunner()


def _simulate(out: Path, *extra: str) -> Result:
    return runner.invoke(
        app,
        [
            "simulate",
            "--device",
            "treadmill-3dof",
            "--scenario",
            "suspended",
            "--mode",
            "passive",
            "--trajectory",
            "gait",
            "--speed",
            "Slow",
            "--height",
            "1.70",
            "--mass",
            "70",
            "--friction",
            "on",
            "--seed",
            "0",
            "--out",
            str(out),
            *extra,
        ],
    )


def test_simulate_writes_telemetry_report_plan_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = _simulate(out, "--duration", "3", "--estop-at", "2")
    assert res.exit_code == 0, res.output
    for name in ("telemetry.parquet", "report.json", "plan.json", "tracking.png", "torque.png"):
        assert (out / name).stat().st_size > 0
    table = pq.read_table(out / "telemetry.parquet")
    names = load_device("treadmill-3dof").device_joint_names()
    assert table.column_names[:5] == ["t_s", "tick", "lateness_s", "mode", "fault"]
    assert {f"q_ref_rad.{j}" for j in names} <= set(table.column_names)
    assert table.num_rows > 2000
    report = json.loads((out / "report.json").read_text())
    for j in load_device("treadmill-3dof").actuated_joint_names():
        assert (
            0.0
            <= report["joints"][j]["tracking_rms_deg"]
            <= report["joints"][j]["tracking_max_deg"]
            < 2.0
        )
    assert 0.0 < report["estop_stop_time_s"] <= 1.0
    assert report["tracking_warnings"] == []  # a clean passive session: no warning
    modes = set(table.column("mode").to_pylist())
    assert modes == {"passive", "estop"}
    t = np.asarray(table.column("t_s"))
    assert t[-1] > 2.95  # held after the stop until the end of the session


def test_same_inputs_and_seed_give_byte_identical_files(tmp_path: Path) -> None:
    """Two runs of the same arguments, and a run of the first one's plan.json: telemetry,
    report and plan byte for byte; wall-clock figures only in run.json."""
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for out in (a, b):
        res = _simulate(out, "--duration", "1.0", "--no-plots")
        assert res.exit_code == 0, res.output
    res = runner.invoke(
        app, ["simulate", "--plan", str(a / "plan.json"), "--out", str(c), "--no-plots"]
    )
    assert res.exit_code == 0, res.output
    for name in ("telemetry.parquet", "report.json", "plan.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
        assert (a / name).read_bytes() == (c / name).read_bytes(), name
    report = json.loads((a / "report.json").read_text())
    assert "wall_s" not in json.dumps(report) and "real_time_factor" not in json.dumps(report)
    assert report["run"]["ticks"] > 900 and "run.json" in report["files"]
    run = json.loads((a / "run.json").read_text())
    assert run["wall_s"] > 0 and run["real_time_factor"] > 0


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--mode", "dance"], "mode"),
        (["--duration", "abc"], "--duration"),
        (["--duration", "-3"], "duration_s"),
        (["--device", "nope"], "device"),
        (["--friction", "maybe"], "--friction"),
        (["--speed", "Sprint"], "speed"),
        (["--guidance", "150", "--mode", "active-assist"], "guidance_pct"),
        (["--height", "nan"], "--height"),
        (["--plan", "/nonexistent/plan.json"], "plan"),
        (["--bogus", "1"], "--bogus"),
        (["--seed", "x"], "--seed"),
    ],
)
def test_bad_arguments_give_one_line_and_exit_code_2(
    tmp_path: Path, args: list[str], needle: str
) -> None:
    res = runner.invoke(app, ["simulate", "--out", str(tmp_path / "x"), *args])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], res.output
    assert "Traceback" not in res.output


def test_out_is_required(tmp_path: Path) -> None:
    res = runner.invoke(app, ["simulate", "--duration", "1"])
    assert res.exit_code == 2 and "--out" in res.output


@pytest.mark.parametrize(
    ("plan", "needle"),
    [
        ({"mode": "active-assist", "parameters": {"guidence_pct": 40}}, "guidence_pct"),
        ({"parameters": {"warp": 1}}, "unknown key 'warp'"),
        ({"sim": {"body_weight_suport_pct": 30}}, "body_weight_suport_pct"),
        ({"parameters": {"trajectory_options": {"reps": 2}}}, "'reps'"),
    ],
)
def test_a_plan_file_with_an_unknown_parameter_gives_one_line_and_exit_code_2(
    tmp_path: Path, plan: dict[str, object], needle: str
) -> None:
    path = tmp_path / "plan.json"
    path.write_text(json.dumps({"device": "treadmill-3dof", "scenario": "suspended", **plan}))
    res = runner.invoke(app, ["simulate", "--out", str(tmp_path / "x"), "--plan", str(path)])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], res.output
    assert "accepted: " in lines[0] and not (tmp_path / "x").exists()


def test_a_patient_holding_against_the_device_gives_one_tracking_warning_per_knee(
    tmp_path: Path,
) -> None:
    """Passive knee bends (exercise, one repetition) with a patient holding the legs straight
    at full strength: each knee is > 15° off its reference for seconds — one
    ``tracking_warning`` per knee in report.json, at the samples where the error is over 15°,
    none for the hips and ankles (a few degrees); the session is not stopped."""
    plan = {
        "device": "treadmill-3dof",
        "mode": "passive",
        "trajectory": "exercise",
        "scenario": "suspended",
        "duration_s": 8.0,
        "seed": 0,
        "patient": {"height_m": 1.7, "mass_kg": 70.0},
        "sim": {"intent": "hold", "strength_pct": 100.0},
        "parameters": {"trajectory_options": {"repetitions": 1}},
    }
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    out = tmp_path / "run"
    res = runner.invoke(
        app, ["simulate", "--plan", str(tmp_path / "plan.json"), "--out", str(out), "--no-plots"]
    )
    assert res.exit_code == 0, res.output
    report = json.loads((out / "report.json").read_text())
    assert report["run"]["status"] == "completed" and report["faults"]["count"] == 0
    events = report["tracking_warnings"]
    assert sorted(e["joint"] for e in events) == ["left_knee_flexion", "right_knee_flexion"]
    table = pq.read_table(out / "telemetry.parquet")
    t = np.asarray(table.column("t_s"))
    for ev in events:
        j = ev["joint"]
        # the stored float32 columns, the error in float32 (the detector's definition)
        q = np.asarray(table.column(f"q_rad.{j}"), dtype=np.float32)
        ref = np.asarray(table.column(f"q_ref_rad.{j}"), dtype=np.float32)
        err = np.abs(q - ref)
        over = np.flatnonzero(err > np.float32(np.deg2rad(15.0)))
        assert ev["t_s"] == t[over[0]] and ev["t_end_s"] == t[over[-1]]
        assert ev["duration_s"] > 2.0
        assert ev["error_max_deg"] == pytest.approx(np.rad2deg(float(err.max())), rel=1e-12)
        assert ev["threshold_deg"] == 15.0 and ev["hold_s"] == 1.0
    assert report["summary"]["tracking_warnings"] == 2


def test_mode_and_fault_names_are_written_as_the_row_by_row_names_would_be(
    tmp_path: Path,
) -> None:
    """The label columns are built once per distinct code: the same names, the same
    dictionary (first appearance order), the same file bytes as naming every row; unknown
    mode codes keep their number, unknown faults and 0 are no fault."""
    import pyarrow as pa

    from backend.cli.simulate import write_parquet
    from therapy.telemetry import FAULT_NAMES, MODE_NAMES

    rng = np.random.default_rng(3)
    mode = np.concatenate([[3.0, 3.0, 1.0, 99.0], rng.choice([1.0, 2.0, 20.0, 21.0], 500)])
    fault = np.concatenate([[0.0, 7.0, 0.0, 42.0], rng.choice([0.0, 1.0, 7.0, 2.0], 500)])
    t = np.arange(mode.size) * 1e-3
    cols = {"t_s": t, "tick": np.arange(mode.size, dtype=np.float64), "mode": mode,
            "fault": fault, "q_rad.knee": np.sin(t)}  # fmt: skip
    write_parquet(tmp_path / "fast.parquet", cols)
    row_by_row = pa.table(
        {
            "t_s": pa.array(t, type=pa.float64()),
            "tick": pa.array(np.arange(mode.size, dtype=np.int64)),
            "mode": pa.array([MODE_NAMES.get(int(v), str(v)) for v in mode]).dictionary_encode(),
            "fault": pa.array(
                [FAULT_NAMES.get(int(v), "") if v else "" for v in fault]
            ).dictionary_encode(),
            "q_rad.knee": pa.array(np.sin(t).astype(np.float32)),
        }
    )
    pq.write_table(row_by_row, tmp_path / "slow.parquet", use_dictionary=["mode", "fault"])
    assert (tmp_path / "fast.parquet").read_bytes() == (tmp_path / "slow.parquet").read_bytes()
    back = pq.read_table(tmp_path / "fast.parquet")
    assert back.column("mode").to_pylist()[:4] == [
        "active-assist",
        "active-assist",
        "passive",
        "99.0",
    ]
    assert back.column("fault").to_pylist()[:4] == ["", "missed_ticks", "", ""]
    # numbers are plain-encoded (no dictionary tried for them), labels dictionary-encoded
    meta = pq.ParquetFile(tmp_path / "fast.parquet").metadata.row_group(0)
    encodings = {meta.column(i).path_in_schema: meta.column(i).encodings for i in range(5)}
    assert any("DICTIONARY" in e for e in encodings["mode"])
    assert not any("DICTIONARY" in e for e in encodings["q_rad.knee"])


def test_the_serial_board_backend_runs_mirror_therapy_headless(tmp_path: Path) -> None:
    """``--backend nodh-serial-emulated``: paper 003's serial driver against its emulated
    board, the same session engine; only the affected leg's motor is driven."""
    out = tmp_path / "nodh"
    r = runner.invoke(
        app,
        ["simulate", "--device", "hemiplegic-2dof", "--scenario", "hemiplegic", "--mode",
         "mirror", "--speed", "VerySlow", "--affected-side", "right", "--duration", "1.5", "--backend",
         "nodh-serial-emulated", "--no-plots", "--out", str(out)],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    report = json.loads((out / "report.json").read_text())
    assert report["run"]["status"] == "completed" and not report["run"]["faults"]
    table = pq.read_table(out / "telemetry.parquet").to_pydict()
    left = [c for c in table if c.startswith("tau_device_nm.left_")]
    right = [c for c in table if c.startswith("tau_device_nm.right_")]
    assert left and right
    assert all(np.allclose(table[c], 0.0) for c in left)  # the healthy leg drives, undriven
    assert any(np.abs(np.asarray(table[c])).max() > 0.1 for c in right)


def test_an_unknown_backend_is_refused_naming_the_headless_ones(tmp_path: Path) -> None:
    r = runner.invoke(app, ["simulate", "--backend", "canopen", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2
    assert "sim, canopen-emulated, nodh-serial-emulated" in r.output
