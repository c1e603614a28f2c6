"""``exo model``: tables, JSON, plot, bad arguments (one line, exit 2)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from backend.cli import _COMMAND_MODULES
from backend.cli import model as model_cli
from therapy.devices import load_device


def _app() -> typer.Typer:
    # a group app, as ``exo`` is once several commands are registered
    app = typer.Typer()

    @app.callback()
    def _root() -> None:
        pass

    model_cli.register(app)
    return app


APP = _app()
RUNNER = CliRunner()


def test_registered_in_the_exo_cli() -> None:
    assert "model" in _COMMAND_MODULES


def test_tables_are_printed() -> None:
    r = RUNNER.invoke(
        APP,
        [
            "model",
            "--device",
            "treadmill-3dof",
            "--height",
            "1.8",
            "--mass",
            "80",
            "--q",
            "20,30,-5",
        ],
    )
    assert r.exit_code == 0, r.output
    for text in (
        "D-H table",
        "Segments",
        "Forward kinematics",
        "gait cycle",
        "knee_flexion",
        "sole",
    ):
        assert text in r.output


def test_json_is_consistent_with_the_model() -> None:
    r = RUNNER.invoke(APP, ["model", "--device", "full-7dof", "--q", "0,90,0,0,0,0,0", "--json"])
    assert r.exit_code == 0, r.output
    report = json.loads(r.output)
    assert report["device"] == "full-7dof"
    assert [row["joint"] for row in report["dh"]["links"]] == list(
        load_device("full-7dof").leg_joint_names
    )
    # hip flexion 90°: the knee is forward at hip height
    thigh = report["segment_lengths_m"]["thigh"]
    knee = report["fk"]["joint_origins_m"]["knee_flexion"]
    assert knee == pytest.approx([thigh, 0.0, 0.0], abs=1e-9)
    g = report["gait"]
    assert len(g["pct"]) == 101 and len(g["torque_nm"]["hip_flexion"]) == 101
    # the Fourier fit follows the normative curve: knee peaks near 60° in swing
    knee_deg = np.array(g["q_deg"]["knee_flexion"])
    assert 50 < knee_deg.max() < 75 and 60 < float(np.array(g["pct"])[knee_deg.argmax()]) < 80
    # non-sagittal joints held at 0 need no torque from a sagittal motion
    assert np.allclose(g["torque_nm"]["hip_abduction"], 0.0, atol=1e-9)
    s = g["summary"]["hip_flexion"]
    assert s["min_nm"] < 0 < s["max_nm"]


def test_gait_torques_are_the_rnea_of_the_gait() -> None:
    report = model_cli.build_report("treadmill-3dof", 1.7, 70.0, period_s=1.0, samples=50)
    profile = load_device("treadmill-3dof")
    chain = profile.chain({"height_m": 1.7, "mass_kg": 70.0})
    q = np.radians(np.column_stack([report["gait"]["q_deg"][n] for n in profile.leg_joint_names]))
    # finite-difference the periodic trajectory to get an independent qd, qdd
    dt = 1.0 / 50
    qd = (np.roll(q, -1, 0) - np.roll(q, 1, 0)) / (2 * dt)
    qdd = (np.roll(q, -1, 0) - 2 * q + np.roll(q, 1, 0)) / dt**2
    tau = chain.inverse_dynamics(q, qd, qdd)
    got = np.column_stack([report["gait"]["torque_nm"][n] for n in profile.leg_joint_names])
    scale = np.abs(got).max()
    assert np.abs(tau - got).max() < 0.03 * scale  # finite differences of a 50-sample cycle


def test_plot_writes_a_png(tmp_path: Path) -> None:
    out = tmp_path / "torques.png"
    r = RUNNER.invoke(APP, ["model", "--device", "hemiplegic-2dof", "--plot", str(out)])
    assert r.exit_code == 0, r.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("args", "word"),
    [
        (["--device", "exo-9000"], "--device"),
        (["--height", "abc"], "--height"),
        (["--height", "3.1"], "--height"),
        (["--mass", "nan"], "--mass"),
        (["--q", "1,2"], "--q"),
        (["--q", "a,b,c"], "--q"),
        (["--side", "middle"], "--side"),
        (["--speed", "Sprint"], "--speed"),
        (["--plot", "out.gif"], "--plot"),
        (["--period", "0"], "--period"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(args: list[str], word: str) -> None:
    r = RUNNER.invoke(APP, ["model", "--device", "treadmill-3dof", *args])
    assert r.exit_code == 2
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and word in lines[0]
    assert "Traceback" not in r.output


def test_unwritable_plot_path_exits_2(tmp_path: Path) -> None:
    r = RUNNER.invoke(APP, ["model", "--plot", str(tmp_path / "no" / "dir" / "x.png")])
    assert r.exit_code == 2 and r.output.startswith("error:")


def test_knee_spring_share_is_reported_for_the_hemiplegic_device() -> None:
    report = model_cli.build_report("hemiplegic-2dof", 1.75, 75.0)
    g = report["gait"]
    knee_q = np.radians(g["q_deg"]["knee_flexion"])
    tau, drive = (
        np.array(g["torque_nm"]["knee_flexion"]),
        np.array(g["drive_torque_nm"]["knee_flexion"]),
    )
    assert np.allclose(drive, tau + 22.0 * knee_q)  # spring torque −K·q carries part of the load
    assert np.allclose(g["drive_torque_nm"]["hip_flexion"], g["torque_nm"]["hip_flexion"])
