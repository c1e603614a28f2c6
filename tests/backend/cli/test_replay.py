"""exo replay / exo resimulate on `exo simulate` folders and on database sessions."""

from __future__ import annotations

import json
import shutil
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from backend.cli import app
from backend.cli.replay import PlaybackClock
from backend.cli.resimulate import apply_overrides, parse_assignment, telemetry_differences
from backend.services import telemetry_store as store

SIM_ARGS = ["--device", "treadmill-3dof", "--mode", "active-assist", "--guidance", "70",
            "--speed", "VerySlow",
            "--strength", "30", "--duration", "0.6", "--seed", "4", "--no-plots"]  # fmt: skip


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One `exo simulate` output folder shared by the tests (read-only for them)."""
    out = tmp_path_factory.mktemp("sim") / "run"
    result = CliRunner().invoke(app, ["simulate", *SIM_ARGS, "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


def _assert_same_columns(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert list(a) == list(b)
    for name in a:
        assert a[name].dtype == b[name].dtype, name
        assert np.array_equal(a[name], b[name], equal_nan=a[name].dtype.kind == "f"), name


def test_fast_telemetry_reader_equals_the_store_reader(simulated: Path) -> None:
    from backend.services.simulations import read_telemetry

    fast, slow = read_telemetry(simulated), store.read_columns(simulated)
    _assert_same_columns(fast, slow)
    assert fast["mode"].dtype == object and isinstance(fast["mode"][0], str)


def test_lazy_columns_read_only_what_is_used_and_equal_the_store_reader(
    simulated: Path,
) -> None:
    from backend.services.simulations import StoredColumns, load_recorded
    from therapy.metrics import recompute_report

    lazy = StoredColumns(simulated / "telemetry.parquet")
    slow = store.read_columns(simulated)
    assert list(lazy) == list(slow) and len(lazy) == len(slow) and lazy.loaded == ()
    assert "q_rad.left_knee_flexion" in lazy and "nope" not in lazy
    with pytest.raises(KeyError):
        lazy["nope"]
    rec = load_recorded(str(simulated))
    cols = rec.columns()
    assert isinstance(cols, StoredColumns)
    # the report needs no reference velocities, no taxels (grf_n is there), no tick
    assert rec.report is not None
    assert recompute_report(cols, rec.report) == recompute_report(slow, rec.report)
    assert not any(c.startswith(("qd_ref_rad_s.", "plantar_n.")) for c in cols.loaded)
    assert "tick" not in cols.loaded
    _assert_same_columns(dict(lazy), slow)  # every column, on access


def _one_line_error(output: str) -> str:
    lines = [ln for ln in output.splitlines() if ln.strip()]
    assert len(lines) == 1, output
    assert lines[0].startswith("error: "), output
    return lines[0]


def test_replay_of_a_simulate_folder_reproduces_its_report_exactly(
    simulated: Path, tmp_path: Path
) -> None:
    out = tmp_path / "replay"
    result = CliRunner().invoke(app, ["replay", str(simulated), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "report reproduced exactly" in result.output
    stored = json.loads((simulated / "report.json").read_text())
    again = json.loads((out / "report.json").read_text())
    assert again == stored
    summary = json.loads((out / "replay.json").read_text())
    assert summary["reproduced"] and summary["differences"] == []
    assert set(summary["carried_keys"]) <= {"run", "files"}
    assert {p for p in summary["plots"]} >= {"joints.png", "torques.png"}
    assert (out / "plots" / "joints.png").stat().st_size > 1000
    # the session played back in time order: starts in its mode, ends at its last sample
    events = summary["timeline"]
    assert events[0] == {"t_s": 0.0, "event": "mode", "detail": "active-assist"}
    assert events[-1]["event"] == "end"
    assert [e["t_s"] for e in events] == sorted(e["t_s"] for e in events)
    faults = [e for e in events if e["event"] == "fault"]
    assert len(faults) == (stored["faults"] or {}).get("count", 0)


def test_replay_detects_a_report_that_does_not_match_its_telemetry(
    simulated: Path, tmp_path: Path
) -> None:
    folder = tmp_path / "tampered"
    shutil.copytree(simulated, folder)
    report = json.loads((folder / "report.json").read_text())
    joint = next(iter(report["joints"]))
    report["joints"][joint]["tracking_rms_deg"] *= 0.5  # someone "improved" the result
    (folder / "report.json").write_text(json.dumps(report))
    result = CliRunner().invoke(app, ["replay", str(folder), "--no-plots"])
    assert result.exit_code == 1
    assert f"/joints/{joint}/tracking_rms_deg" in result.output


def test_replay_compares_values_not_formatting(simulated: Path, tmp_path: Path) -> None:
    """A stored report with the same values in other JSON formatting (one line, other key
    order) is reproduced; the canonical file is too, by its text (same bytes written)."""
    folder = tmp_path / "reformatted"
    shutil.copytree(simulated, folder)
    report = json.loads((folder / "report.json").read_text())
    (folder / "report.json").write_text(json.dumps(dict(reversed(list(report.items())))))
    result = CliRunner().invoke(
        app, ["replay", str(folder), "--no-plots", "--out", str(tmp_path / "a")]
    )
    assert result.exit_code == 0, result.output
    assert "report reproduced exactly" in result.output
    result = CliRunner().invoke(
        app, ["replay", str(simulated), "--no-plots", "--out", str(tmp_path / "b")]
    )
    assert result.exit_code == 0, result.output
    assert (tmp_path / "b" / "report.json").read_bytes() == (simulated / "report.json").read_bytes()
    assert (tmp_path / "a" / "report.json").read_bytes() == (simulated / "report.json").read_bytes()


def test_unknown_sessions_and_bad_options_give_one_line_errors(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("EXO_DATABASE_URL", _database(tmp_path))
    runner = CliRunner()
    for args in (
        ["replay", str(tmp_path / "nowhere")],
        ["replay", "987654"],
        ["replay", str(tmp_path), "--no-plots"],  # a folder without telemetry
        ["resimulate", "987654"],
        ["resimulate", str(tmp_path / "nowhere")],
        ["replay", str(tmp_path), "--speed", "0"],
    ):
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args, result.output)
        line = _one_line_error(result.output)
        assert "Traceback" not in result.output
        if "987654" in args:
            assert "session 987654 not found" in line


def test_resimulate_with_unchanged_parameters_reproduces_the_telemetry(
    simulated: Path, tmp_path: Path
) -> None:
    out = tmp_path / "same"
    result = CliRunner().invoke(app, ["resimulate", str(simulated), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "telemetry identical to the original" in result.output
    original, again = store.read_columns(simulated), store.read_columns(out)
    assert telemetry_differences(original, again) == []
    # same plan and seed -> byte-identical telemetry file
    assert (out / "telemetry.parquet").read_bytes() == (
        simulated / "telemetry.parquet"
    ).read_bytes()
    assert (out / "plan.json").read_text() == json.dumps(
        json.loads((simulated / "plan.json").read_text()), indent=1, sort_keys=True
    ) + "\n"
    # the metrics agree too (the stored report's "run" block aside)
    a = json.loads((simulated / "report.json").read_text())
    b = json.loads((out / "report.json").read_text())
    assert a["summary"] == b["summary"] and a["joints"] == b["joints"]
    # a second identical re-simulation: every file byte for byte, wall clock only in run.json
    out2 = tmp_path / "same-again"
    result = CliRunner().invoke(app, ["resimulate", str(simulated), "--out", str(out2)])
    assert result.exit_code == 0, result.output
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(p.name for p in out2.iterdir())
    assert {"report.json", "telemetry.parquet", "comparison.json", "run.json"} <= set(names)
    for name in names:
        if name != "run.json":
            assert (out / name).read_bytes() == (out2 / name).read_bytes(), name
    assert "wall_s" not in (out / "comparison.json").read_text()
    assert json.loads((out / "run.json").read_text())["wall_s"] > 0


def test_resimulate_checks_a_differently_written_original_column_by_column(
    simulated: Path, tmp_path: Path
) -> None:
    """The same telemetry stored by another writer (pyarrow's defaults): not the same bytes,
    so the check compares the columns, and still finds them identical; one altered sample
    in such a file is found, named and fails the command (exit 1)."""
    import pyarrow.parquet as pq

    from backend.cli.resimulate import resimulate
    from backend.services.simulations import load_recorded

    src = tmp_path / "rewritten"
    shutil.copytree(simulated, src)
    table = pq.read_table(simulated / "telemetry.parquet")
    pq.write_table(table, src / "telemetry.parquet", compression="zstd")
    assert (src / "telemetry.parquet").read_bytes() != (
        simulated / "telemetry.parquet"
    ).read_bytes()
    summary = resimulate(load_recorded(str(src)), [], tmp_path / "out")
    assert summary["telemetry_check"].startswith("column by column")
    assert summary["telemetry_identical"], summary["telemetry_differences"]
    same = resimulate(load_recorded(str(simulated)), [], tmp_path / "out-same")
    assert same["telemetry_check"].startswith("telemetry.parquet byte-identical")
    assert same["telemetry_identical"]

    name = next(n for n in table.column_names if n.startswith("q_rad."))
    values = table.column(name).to_numpy().copy()
    values[7] += 1e-3
    i = table.column_names.index(name)
    pq.write_table(table.set_column(i, name, [values]), src / "telemetry.parquet")
    result = CliRunner().invoke(app, ["resimulate", str(src), "--out", str(tmp_path / "bad")])
    assert result.exit_code == 1, result.output
    assert f"{name}: first difference at sample 7" in result.output


def test_resimulate_into_its_own_source_folder_checks_the_original_not_its_copy(
    simulated: Path, tmp_path: Path
) -> None:
    """--out the source folder: the original is read before it is overwritten, so an
    altered original is still found (the new file is not compared with itself)."""
    import pyarrow.parquet as pq

    from backend.cli.resimulate import resimulate
    from backend.services.simulations import load_recorded

    src = tmp_path / "here"
    shutil.copytree(simulated, src)
    table = pq.read_table(src / "telemetry.parquet")
    name = next(n for n in table.column_names if n.startswith("tau_device_nm."))
    values = table.column(name).to_numpy().copy()
    values[3] = -values[3] - 1.0
    i = table.column_names.index(name)
    pq.write_table(table.set_column(i, name, [values]), src / "telemetry.parquet")
    summary = resimulate(load_recorded(str(src)), [], src)
    assert not summary["telemetry_identical"]
    assert summary["telemetry_differences"][0].startswith(f"{name}: first difference at sample 3")
    # and the folder now holds the re-simulation, which is the untouched original's twin
    assert (src / "telemetry.parquet").read_bytes() == (
        simulated / "telemetry.parquet"
    ).read_bytes()


def test_resimulate_with_other_guidance_reports_the_differences(
    simulated: Path, tmp_path: Path
) -> None:
    out = tmp_path / "less"
    result = CliRunner().invoke(
        app, ["resimulate", str(simulated), "--guidance", "10", "--out", str(out), "--no-telemetry"]
    )
    assert result.exit_code == 0, result.output
    comparison = json.loads((out / "comparison.json").read_text())
    assert comparison["overrides"] == {"guidance_pct": 10.0}
    assert comparison["plan"]["parameters"]["guidance_pct"] == 10.0
    assert comparison["plan"]["seed"] == 4 and comparison["plan"]["patient"]["strength_pct"] == 30
    rows = {r["metric"]: r for r in comparison["comparison"]}
    assert rows["tracking RMS (deg)"]["original"] != rows["tracking RMS (deg)"]["resimulated"]
    assert not (out / "telemetry.parquet").exists()
    assert (out / "comparison.csv").read_text().startswith("metric,original,resimulated")
    bad = CliRunner().invoke(app, ["resimulate", str(simulated), "--mode", "flying"])
    assert bad.exit_code == 2 and "mode must be one of" in _one_line_error(bad.output)


def test_overrides_and_assignments() -> None:
    plan = {"patient": {"height_m": 1.7}, "parameters": {}, "mode": "passive"}
    new = apply_overrides(
        plan, [("guidance_pct", 40), ("strength_pct", 20), parse_assignment("sim.noise=0.01")]
    )
    assert new["parameters"] == {"guidance_pct": 40}
    assert new["patient"] == {"height_m": 1.7, "strength_pct": 20}
    assert new["sim"] == {"noise": 0.01}
    assert plan["parameters"] == {}  # the original is untouched
    assert parse_assignment("mode=passive") == ("mode", "passive")
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_assignment("nonsense")


def test_plot_envelope_keeps_every_runs_extremes_in_time_order() -> None:
    from backend.cli.replay import envelope

    rng = np.random.default_rng(0)
    n, buckets = 100_003, 100
    t = np.arange(n) * 1e-3
    y = rng.standard_normal(n)
    y[5000:7000] = np.nan  # a dropout spanning whole runs
    te, ye = envelope(t, y, buckets)
    assert te.size <= 2 * buckets + n // 1000 and np.all(np.diff(te) >= 0)
    k = n // buckets
    for r in (0, 17, 99):
        run = y[r * k : (r + 1) * k]
        assert {np.nanmin(run), np.nanmax(run)} <= set(ye[2 * r : 2 * r + 2])
    assert np.isnan(ye[2 * 6 : 2 * 6 + 2]).all()  # run 6 = samples 6000..6999: all NaN
    assert np.nanmax(ye) == np.nanmax(y) and np.nanmin(ye) == np.nanmin(y)
    short_t, short_y = envelope(t[:300], y[:300], buckets)
    assert np.array_equal(short_y, y[:300]) and np.array_equal(short_t, t[:300])


def test_playback_clock_pause_seek_speed() -> None:
    clock = PlaybackClock(0.0, 10.0, speed=2.0)
    assert clock.now(100.0) == 0.0
    assert clock.now(101.0) == pytest.approx(2.0)
    clock.pause(101.5)
    assert clock.now(105.0) == pytest.approx(3.0)  # paused: time stands still
    clock.seek(8.0, 105.0)
    clock.play(105.0)
    assert clock.now(106.0) == pytest.approx(10.0)  # clamped at the end
    assert clock.finished
    clock.seek(-5.0, 106.0)
    assert clock.now(106.0) == 0.0
    clock.set_speed(0.5, 106.0)
    assert clock.now(108.0) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="speed"):
        PlaybackClock(0.0, 1.0, speed=float("nan"))


# ---------------------------------------------------------------------------------------------
# database sessions
# ---------------------------------------------------------------------------------------------
def _database(tmp_path: Path) -> str:
    from backend.db.engine import make_engine
    from backend.db.migrate import upgrade

    url = f"sqlite:///{tmp_path / 'exo.db'}"
    engine = make_engine(url)
    upgrade(engine)
    engine.dispose()
    return url


# ---------------------------------------------------------------------------------------------
# sessions with in-session commands
# ---------------------------------------------------------------------------------------------
CMD_PLAN = {"device": "treadmill-3dof", "scenario": "suspended", "mode": "passive", "trajectory": "gait",
            "duration_s": 2.0, "seed": 3,
            "patient": {"height_m": 1.66, "mass_kg": 64.0, "affected_side": "right",
                        "strength_pct": 60}}  # fmt: skip
#: (tick, command, payload): a live mode switch with a guidance, a guidance change, a pause
#: and a resume, an e-stop
CMD_SCRIPT: list[tuple[int, str, dict[str, Any]]] = [
    (100, "set_parameters", {"mode": "active-assist", "guidance_pct": 80.0}),
    (1200, "set_parameters", {"guidance_pct": 70.0}),
    (1300, "pause", {}),
    (1500, "resume", {}),
    (1850, "estop", {}),
]


def _record_like_the_runner(
    plan: dict[str, Any], script: list[tuple[int, str, dict[str, Any]]], directory: Path
) -> list[dict[str, Any]]:
    """A clinic session as the session runner's worker records it, without its 1 kHz pacing:
    the session engine the worker steps stepped tick by tick, each command applied
    before its tick's step (as ``runner._run_loop`` drains its pipe), telemetry through the
    telemetry store's writer. Returns the events in the order the database gets them: the
    API's request record (no tick), then the worker's record of applying it (t_s = tick·dt;
    ``estop_applied`` with the tick; pause/resume with the tick)."""
    from backend.services.headless import make_device
    from therapy.engine import compile_session
    from therapy.plan import SessionPlan

    spec = SessionPlan.from_dict(plan)
    loop = compile_session(spec, make_device(spec))
    writer = store.TelemetryWriter(directory, loop.columns, dt_s=spec.dt_s)
    events: list[dict[str, Any]] = [{"kind": "start", "t_s": None, "data": {}}]
    todo = sorted(script, key=lambda c: c[0])
    k = 0
    loop.start()
    while not loop.finished:
        while todo and todo[0][0] == k:
            _, kind, payload = todo.pop(0)
            t_s = k * spec.dt_s
            if kind == "set_parameters":
                events.append({"kind": "parameter_change", "t_s": None,
                               "data": {"parameters": payload}})  # fmt: skip
                loop.set_parameters(payload)
                events.append({"kind": "parameter_change", "t_s": t_s,
                               "data": {"parameters": payload}})  # fmt: skip
            elif kind == "estop":
                loop.estop()
                events.append({"kind": "estop_applied", "t_s": t_s, "data": {"tick": k}})
                events.append({"kind": "estop", "t_s": None,
                               "data": {"source": "api", "reached_runner": True}})  # fmt: skip
            else:
                events.append({"kind": kind, "t_s": None, "data": {}})
                getattr(loop, kind)()
                events.append({"kind": kind, "t_s": t_s, "data": {"tick": k}})
        writer.append_row(loop.step(0.0))
        k += 1
    writer.close()
    loop.device.close()
    assert not todo, "the script outlived the session"
    return events


def _modes(columns: dict[str, Any]) -> np.ndarray:
    """The mode column as names (the runner stores codes, `exo simulate` names)."""
    from backend.cli.resimulate import _labels

    return np.asarray(_labels("mode", columns["mode"])).astype(str)


def test_resimulate_reapplies_live_commands_at_their_ticks(tmp_path: Path) -> None:
    """A session with a live mode switch, guidance changes, a pause/resume and an e-stop:
    re-simulating it with unchanged parameters gives the same telemetry, sample for sample;
    running its plan alone does not (the commands mattered)."""
    src = tmp_path / "session"
    events = _record_like_the_runner(CMD_PLAN, CMD_SCRIPT, src)
    (src / "plan.json").write_text(json.dumps(CMD_PLAN))
    with open(src / "events.jsonl", "w") as fh:  # the worker's own records only
        for ev in events:
            if ev["t_s"] is not None:
                fh.write(json.dumps(ev) + "\n")
    original = store.read_columns(src)
    # the commands took effect: guidance ramps down from 100 % (passive) once switched
    g, modes = original["guidance_pct"], _modes(original)
    assert g[99] == 100.0 and g[200:1850].min() < 90.0
    assert set(modes[:100]) == {"passive"} and set(modes[200:1850]) == {"active-assist"}

    out = tmp_path / "same"
    res = CliRunner().invoke(app, ["resimulate", str(src), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "telemetry identical to the original" in res.output
    assert "re-applied 5 of 5 session command(s)" in res.output
    again = store.read_columns(out)
    assert telemetry_differences(original, again) == []
    comparison = json.loads((out / "comparison.json").read_text())
    assert [(c["tick"], c["kind"], c["applied"]) for c in comparison["commands"]["reapplied"]] == [
        (t, kind, True) for t, kind, _ in CMD_SCRIPT
    ]
    assert comparison["commands"]["unplaced"] == []

    plain = tmp_path / "plan-alone"
    res = CliRunner().invoke(
        app, ["resimulate", str(src), "--ignore-commands", "--out", str(plain)]
    )
    assert res.exit_code == 0, res.output
    alone = store.read_columns(plain)
    assert telemetry_differences(original, alone) != []
    assert set(_modes(alone)) == {"passive"}


def test_an_override_wins_over_recorded_commands_that_set_the_same_parameter(
    tmp_path: Path,
) -> None:
    src = tmp_path / "session"
    events = _record_like_the_runner(CMD_PLAN, CMD_SCRIPT, src)
    (src / "plan.json").write_text(json.dumps(CMD_PLAN))
    with open(src / "events.jsonl", "w") as fh:
        for ev in events:
            fh.write(json.dumps(ev) + "\n")
    out = tmp_path / "g40"
    res = CliRunner().invoke(app, ["resimulate", str(src), "--guidance", "40", "--out", str(out)])
    assert res.exit_code == 0, res.output
    comparison = json.loads((out / "comparison.json").read_text())
    cmds = comparison["commands"]
    assert cmds["dropped"] == [
        {"tick": 100, "kind": "set_parameters", "parameters": {"guidance_pct": 80.0}},
        {"tick": 1200, "kind": "set_parameters", "parameters": {"guidance_pct": 70.0}},
    ]
    # the mode switch, pause, resume and e-stop still happen, at their ticks
    assert [(c["tick"], c["kind"], c.get("parameters")) for c in cmds["reapplied"]] == [
        (100, "set_parameters", {"mode": "active-assist"}),
        (1300, "pause", None),
        (1500, "resume", None),
        (1850, "estop", None),
    ]
    assert all(c["applied"] for c in cmds["reapplied"])
    cols = store.read_columns(out)
    modes = _modes(cols)
    assert set(modes[:100]) == {"passive"} and set(modes[200:1850]) == {"active-assist"}
    assert modes[-1] in ("estop", "stopping")
    # 40 % throughout: the guidance goes lower than in the recorded session (80 %, 70 %)
    g, g_rec = cols["guidance_pct"], store.read_columns(src)["guidance_pct"]
    assert g[1849] < g_rec[1849] - 5.0 and g[:100].tolist() == g_rec[:100].tolist()


def test_watchdog_lateness_is_the_runners_pacer_tick_by_tick() -> None:
    """The re-simulation's watchdog figures, computed for all ticks at once, are the bits the
    runner's own Pacer gives when fed each recorded tick's start: on time, jittered, late
    and caught up, a stall past the drift limit, NaN (no figure: on time)."""
    from backend.services.session_loop import MAX_DRIFT_S, Pacer
    from backend.services.simulations import watchdog_lateness

    def pacer_loop(late: np.ndarray, dt_s: float) -> np.ndarray:
        late = np.where(np.isfinite(late), late, 0.0)
        out = np.empty_like(late)
        pacer = Pacer(dt_s, 0.0)
        for k in range(late.size):
            if k == 1:
                pacer.reanchor(0.0)
            out[k] = pacer.start_tick(k, k * dt_s + float(late[k]))[1]
        return out

    rng = np.random.default_rng(11)
    n = 5000
    late = np.abs(rng.normal(0.0, 2e-4, n))
    late[100:130] = np.linspace(0.012, 0.0, 30)  # a 12 ms hiccup, then caught up
    late[400] = 0.025  # a 25 ms stall: the supervisor's fault
    late[1000:1400] = np.linspace(0.0, 2.0 * MAX_DRIFT_S, 400)  # drifting away
    late[2000] = np.nan
    late[2001] = -1e-6
    for dt_s in (0.001, 0.002):
        for size in (0, 1, 2, 3, n):
            want, got = pacer_loop(late[:size], dt_s), watchdog_lateness(late[:size], dt_s)
            assert got.dtype == np.float64 and got.shape == want.shape
            assert np.array_equal(got.view(np.uint64), want.view(np.uint64)), (dt_s, size)
    judged = watchdog_lateness(late, 0.001)
    assert judged[400] > 0.02  # the stall is seen as one
    assert np.all(judged[101:130] < 1e-3)  # catching up back to back is not a stall
    # past the drift limit the schedule lateness itself
    assert np.allclose(judged[1300:1400], late[1300:1400], rtol=0.0, atol=1e-12)


def test_commands_without_a_recorded_tick_are_reported_not_guessed() -> None:
    from backend.services.simulations import command_schedule

    events = [
        {"kind": "parameter_change", "t_s": None, "data": {"parameters": {"band_deg": 2.0}}},
        {"kind": "start", "t_s": None, "data": {}},
        {"kind": "parameter_change", "t_s": None, "data": {"parameters": {"guidance_pct": 5}}},
        {"kind": "parameter_change", "t_s": 0.25, "data": {"parameters": {"guidance_pct": 5}}},
        {"kind": "pause", "t_s": None, "data": {}},  # the API's record; the runner gave no tick
        {"kind": "estop", "t_s": None, "data": {"reached_runner": False}},
    ]
    commands, unplaced = command_schedule(events)
    assert [c.as_dict() for c in commands] == [
        {"tick": 250, "kind": "set_parameters", "parameters": {"guidance_pct": 5}}
    ]
    assert unplaced == [{"kind": "pause", "t_s": None, "data": {}}]


def test_replay_and_resimulate_a_database_session(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A clinic session with live commands: telemetry written by the worker's loop and the
    telemetry store, report computed by the runner from the stored files, events as the API
    and the worker record them. Replay by id reproduces the report; resimulate re-runs its
    prescription with the same patient and seed and its commands, and reproduces the
    telemetry."""
    from backend.db import crud
    from backend.db.engine import Database
    from backend.services.runner import compute_report
    from backend.services.simulations import (
        load_recorded,
        plan_from_db_session,
        read_telemetry,
        start_parameters,
    )

    url = _database(tmp_path)
    monkeypatch.setenv("EXO_DATABASE_URL", url)
    db = Database(url)
    with db.session() as s:
        user = crud.create_user(s, username="t", password="pw-for-test-only", role="therapist")
        patient = crud.create_patient(
            s,
            user=user,
            data={"mrn": "M1", "first_name": "A", "last_name": "B", "birth_date": date(1960, 1, 1),
                  "sex": "female", "height_m": 1.66, "mass_kg": 64.0, "affected_side": "right"},
        )  # fmt: skip
        row = crud.create_session(
            s,
            user=user,
            data={"patient_id": patient.id, "device": "treadmill-3dof", "mode": "passive",
                  "trajectory": "gait", "duration_s": 1.6, "parameters": {"seed": 3}},
        )  # fmt: skip
        session_id = row.id
        snapshot, device = dict(row.plan_snapshot), row.device
    patient_spec = {"height_m": 1.66, "mass_kg": 64.0, "affected_side": "right"}
    # changed while scheduled: the runner starts with it (a plan key, as the runner reads it)
    before_start = {"kind": "parameter_change", "t_s": None,
                    "data": {"parameters": {"scenario": "suspended"}}}  # fmt: skip
    assert start_parameters(snapshot, [before_start, {"kind": "start"}]) == {
        "seed": 3, "scenario": "suspended"
    }  # fmt: skip
    plan = plan_from_db_session(
        device, snapshot, patient_spec, {"seed": 3, "scenario": "suspended"}
    )
    assert plan["seed"] == 3 and plan["scenario"] == "suspended" and plan["duration_s"] == 1.6
    assert {k: plan["patient"][k] for k in patient_spec} == patient_spec
    directory = tmp_path / "sessions" / str(session_id)
    events = [before_start, *_record_like_the_runner(plan, CMD_SCRIPT[:4], directory)]
    spec = {"session_id": session_id, "device": device, "patient": patient_spec}
    report = compute_report(store.read_columns(directory), spec)
    with db.session() as s:
        for ev in events:
            if ev["kind"] == "start":
                crud.transition(s, session_id=session_id, action="start")
            crud.add_event(s, session_id=session_id, kind=ev["kind"], t_s=ev["t_s"],
                           data=ev["data"])  # fmt: skip
        crud.finish_session(s, session_id=session_id, status="completed", report=report, summary={})
        r = s.get(type(row), session_id)
        assert r is not None
        r.telemetry_dir = str(directory)
    db.dispose()

    rec = load_recorded(str(session_id))
    assert rec.kind == "db" and rec.plan == plan
    _assert_same_columns(read_telemetry(directory), store.read_columns(directory))
    out = tmp_path / "replay-db"
    result = CliRunner().invoke(app, ["replay", str(session_id), "--out", str(out), "--no-plots"])
    assert result.exit_code == 0, result.output
    assert "report reproduced exactly" in result.output
    resim = CliRunner().invoke(
        app, ["resimulate", str(session_id), "--out", str(tmp_path / "resim-db")]
    )
    assert resim.exit_code == 0, resim.output
    assert "re-applied 4 of 4 session command(s)" in resim.output
    assert "telemetry identical to the original" in resim.output


def test_replay_drives_the_3d_viewer_to_the_end(simulated: Path) -> None:
    from backend.cli.replay import play_in_viewer
    from backend.services.simulations import read_telemetry

    columns = read_telemetry(simulated)
    seen: list[Any] = []
    frames = play_in_viewer(
        columns, speed=3.0, height_m=1.7, label="test", exit_at_end=True, on_ready=seen.append
    )
    (viewer,) = seen
    assert frames >= 5
    assert viewer.frames_rendered >= 1
    # the last row handed over is the session's last sample (played to the end)
    numeric = [k for k, v in columns.items() if np.asarray(v).dtype.kind in "fiu"]
    last = np.array([columns[k][-1] for k in numeric])
    assert viewer._latest is not None
    assert np.array_equal(viewer._latest, last, equal_nan=True)


# ---------------------------------------------------------------------------------------------
# a session the real session runner ran (paced at 1 kHz in its worker process)
# ---------------------------------------------------------------------------------------------
class _Sink:
    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []

    def on_event(self, sid: int, kind: str, t_s: float | None, data: Any) -> None:
        self.events.append({"kind": kind, "t_s": t_s, "data": dict(data)})

    def on_finished(self, sid: int, status: str, report: Any, summary: Any) -> None:
        pass


def _run_on_the_real_runner(tmp_path: Path, *, pause: bool) -> Any:
    """A 2 s clinic session on the product runner (worker process, 1 kHz on this machine's
    clock, its real lateness): a live mode switch with a guidance at 0.4 s, optionally a
    pause/resume, an e-stop at 1.5 s. Returns the session as `resimulate` loads it."""
    from backend.services import simulations as sims
    from backend.services.runner import ProcessSessionRunner

    patient = {"height_m": 1.66, "mass_kg": 64.0, "affected_side": "right"}
    params = {"seed": 3, "scenario": "suspended"}
    spec: Any = {"session_id": 1, "device": "treadmill-3dof", "mode": "passive",
                 "trajectory": "gait", "parameters": params, "duration_s": 2.0, "strides": None,
                 "patient": {**patient, "rom_rad": {}}, "telemetry_dir": str(tmp_path / "s1")}  # fmt: skip
    runner, sink = ProcessSessionRunner(), _Sink()
    runner.start(spec, sink)
    try:
        sub = runner.subscribe(1)

        def until(t_s: float) -> None:
            while (b := sub.get(10.0)) is not None and b.values[-1, 0] < t_s:
                pass

        until(0.4)
        runner.set_parameters(1, {"mode": "active-assist", "guidance_pct": 80.0})
        if pause:
            until(0.9)
            runner.pause(1)
            until(1.1)
            runner.resume(1)
        until(1.5)
        runner.estop(1)
        assert runner.wait(1, 60)
    finally:
        runner.shutdown(timeout_s=5)
    # as the database has them: the API's records of the requests (no tick) + the worker's
    requests = [{"kind": "start", "t_s": None, "data": {}},
                {"kind": "parameter_change", "t_s": None, "data": {"parameters": {}}}]  # fmt: skip
    if pause:
        requests += [{"kind": "pause", "t_s": None, "data": {}},
                     {"kind": "resume", "t_s": None, "data": {}}]  # fmt: skip
    requests.append({"kind": "estop", "t_s": None, "data": {"reached_runner": True}})
    snapshot = {"mode": "passive", "trajectory": "gait", "duration_s": 2.0}
    plan = sims.plan_from_db_session("treadmill-3dof", snapshot, patient, params)
    live = [*requests, *(e for e in sink.events if e["kind"] in sims.LIVE_EVENT_KINDS)]
    return sims.Recorded("session 1", "db", tmp_path / "s1", None, plan, live_events=live)


def test_resimulate_reproduces_a_session_the_real_runner_ran(tmp_path: Path) -> None:
    """The product runner, paced on this (shared, loaded) machine: its worker's recorded
    commands are re-applied at their ticks and each tick gets the lateness the worker's
    supervisor judged (from the telemetry's ``lateness_s``), so even a session that a late
    tick stopped is reproduced sample for sample."""
    from backend.cli.resimulate import resimulate

    rec = _run_on_the_real_runner(tmp_path, pause=False)
    summary = resimulate(rec, [], tmp_path / "resim")
    assert [c["kind"] for c in summary["commands"]["reapplied"]] == ["set_parameters", "estop"]
    assert all(c["applied"] for c in summary["commands"]["reapplied"])
    assert summary["commands"]["unplaced"] == []
    assert summary["telemetry_identical"], summary["telemetry_differences"]
    original, again = store.read_columns(rec.telemetry_dir), store.read_columns(tmp_path / "resim")
    assert np.array_equal(original["lateness_s"], again["lateness_s"])  # recorded, replayed


def test_resimulate_reproduces_a_real_runner_session_with_a_pause(tmp_path: Path) -> None:
    from backend.cli.resimulate import resimulate

    rec = _run_on_the_real_runner(tmp_path, pause=True)
    summary = resimulate(rec, [], tmp_path / "resim")
    assert summary["commands"]["unplaced"] == []
    assert summary["telemetry_identical"], summary["telemetry_differences"]


def test_joint_plots_give_a_sliding_joint_in_mm(tmp_path: Path, monkeypatch: Any) -> None:
    """full-7dof's knee displacement is metres under the q_rad name: plotted in mm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.axes

    from backend.cli.replay import session_plots
    from therapy.metrics import session_report

    t = np.arange(2000) / 1000.0
    cols = {
        "t_s": t,
        "q_rad.left_knee_flexion": 0.5 * np.sin(t),
        "q_rad.left_knee_displacement": 0.004 * np.sin(t),
    }
    labels: list[str] = []
    original = matplotlib.axes.Axes.set_ylabel

    def spy(self: Any, text: str, *args: Any, **kwargs: Any) -> Any:
        labels.append(text)
        return original(self, text, *args, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "set_ylabel", spy)
    session_plots(cols, session_report(cols), tmp_path)
    assert "left_knee_flexion\n(deg)" in labels and "left_knee_displacement\n(mm)" in labels


def test_the_exo_command_starts_without_the_simulation_or_the_service_stack() -> None:
    """Every `exo` command imports every command module to register it; a headless replay
    needs numpy, pyarrow and the metrics, not the loop and its devices, MuJoCo, pydantic or
    rich (a fresh `exo replay` of 30 minutes has ~9 s to be 200× real time)."""
    import subprocess
    import sys

    code = (
        "import sys; from backend.cli import app; "
        "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('mujoco', 'numba', 'pydantic', 'rich', 'sqlalchemy', 'fastapi', 'sim')"
        " or m == 'therapy.loop')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == []
