"""``exo resimulate SESSION_ID_OR_DIR``: re-run a session's plan with other parameters.

Same simulated patient, same device options, same seed; only what the options change differs.
Writes the new ``plan.json``, ``telemetry.parquet``, ``report.json``, a side-by-side
``comparison.csv`` / ``comparison.json`` (original vs re-simulated: tracking error, assistance,
patient and device work, gait metrics) and ``run.json`` (wall-clock time of this run; every
other file is a function of the inputs only: the same inputs give byte-identical files).

Commands given while a clinic session ran (live parameter changes, a mode switch, pause,
resume, stop, e-stop) are re-applied at the tick the session recorded applying them, the way
the session runner applied them (before that tick's control step). A parameter the researcher
overrides holds for the whole re-simulation: recorded commands that set that same parameter
are dropped (``--mode`` drops recorded mode switches), the rest of each command still applies
(``comparison.json`` lists what was re-applied, dropped, refused). ``--ignore-commands`` runs
the plan alone. Without changes it checks that the re-simulation reproduces the original
telemetry sample for sample (``lateness_s``, a wall-clock measure of a paced session, is not
physics and is left out of that check).
"""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from backend.services import simulations as sims

#: Columns that are not a function of the plan and seed (wall-clock timing of a paced loop).
NON_PHYSICAL_COLUMNS: frozenset[str] = frozenset({"lateness_s"})


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def parse_assignment(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` (VALUE parsed as JSON when it is JSON, else kept as text)."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"--set expects KEY=VALUE, got {text!r}")
    try:
        value: Any = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key, value


def apply_overrides(
    plan: Mapping[str, Any], overrides: Sequence[tuple[str, Any]]
) -> dict[str, Any]:
    """A copy of ``plan`` with dotted-path overrides (short names as in GRID.toml axes)."""
    out = copy.deepcopy(dict(plan))
    for key, value in overrides:
        sims._set_dotted(out, sims.axis_path(key), value)
    return out


def _labels(name: str, values: Any) -> Any:
    """``mode`` / ``fault`` as names whether stored as codes or as text (0 = no fault = "")."""
    arr = np.asarray(values)
    if name not in ("mode", "fault") or arr.dtype.kind not in "fiu":
        return arr
    from therapy.metrics import default_code_names, name_codes

    modes, faults = default_code_names()
    return name_codes(arr, modes if name == "mode" else {0: "", **faults})


def _bitwise_equal(x: Any, y: Any) -> bool:
    """Same shape, same numeric dtype, same bits (NaN payloads included): equal without the
    float64 copies and NaN masks of the general comparison, which decides otherwise."""
    if x.shape != y.shape or x.dtype != y.dtype or x.dtype.kind not in "fiu":
        return False
    as_int = np.dtype(f"u{x.dtype.itemsize}")
    try:
        return bool(np.array_equal(x.view(as_int), y.view(as_int)))
    except ValueError:  # a layout that cannot be viewed so
        return False


def telemetry_differences(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[str]:
    """Columns that differ between two telemetries (physical columns, exact comparison;
    ``mode`` / ``fault`` compared by name, whether stored as codes or text)."""
    out: list[str] = []
    names_a = set(a) - NON_PHYSICAL_COLUMNS
    names_b = set(b) - NON_PHYSICAL_COLUMNS
    for name in sorted(names_a ^ names_b):
        out.append(f"{name}: only in {'original' if name in names_a else 're-simulation'}")
    for name in sorted(names_a & names_b):
        x, y = _labels(name, a[name]), _labels(name, b[name])
        if _bitwise_equal(x, y):
            continue
        if x.shape != y.shape:
            out.append(f"{name}: {x.shape[0]} vs {y.shape[0]} samples")
        elif x.dtype.kind in "fiu" and y.dtype.kind in "fiu":
            xf, yf = x.astype(np.float64), y.astype(np.float64)
            same = np.array_equal(xf, yf, equal_nan=True)
            if not same:
                i = int(np.flatnonzero(~((xf == yf) | (np.isnan(xf) & np.isnan(yf))))[0])
                out.append(f"{name}: first difference at sample {i} ({xf[i]!r} vs {yf[i]!r})")
        elif not np.array_equal(x.astype(str), y.astype(str)):
            out.append(f"{name}: differs")
    return out


COMPARED: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("tracking RMS (deg)", ("summary", "tracking_rms_deg")),
    ("tracking max (deg)", ("summary", "tracking_max_deg")),
    ("assistance fraction", ("summary", "assistance_fraction")),
    ("device work + (J)", ("summary", "device_work_positive_j")),
    ("device work − (J)", ("summary", "device_work_negative_j")),
    ("patient work + (J)", ("summary", "patient_work_positive_j")),
    ("patient work − (J)", ("summary", "patient_work_negative_j")),
    ("interaction torque RMS (N·m)", ("summary", "interaction_torque_rms_nm")),
    ("strides", ("summary", "strides")),
    ("cadence (steps/min)", ("gait", "cadence_steps_per_min")),
    ("stance left (%)", ("gait", "stance_pct_left")),
    ("stance right (%)", ("gait", "stance_pct_right")),
    ("stance symmetry index (%)", ("gait", "stance_symmetry_index")),
    ("double support (%)", ("gait", "double_support_pct")),
    ("faults", ("faults", "count")),
    ("tracking warnings", ("summary", "tracking_warnings")),
    ("e-stop stop time (s)", ("estop_stop_time_s",)),
)


def comparison_rows(original: Mapping[str, Any], new: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Side by side: metric, original, re-simulated, difference."""
    rows = []
    entries: list[tuple[str, tuple[str, ...]]] = list(COMPARED)
    for joint, figures in (new.get("joints") or {}).items():
        # a sliding joint's tracking is in mm (therapy.metrics), an angular one's in degrees
        unit = "mm" if "rom_mm" in (figures or {}) else "deg"
        entries.append(
            (f"{joint} tracking RMS ({unit})", ("joints", joint, f"tracking_rms_{unit}"))
        )
        entries.append(
            (f"{joint} patient work + (J)", ("joints", joint, "patient_work_positive_j"))
        )
    for label, path in entries:
        a, b = sims._get(original, path), sims._get(new, path)
        if a is None and b is None:
            continue
        diff = b - a if isinstance(a, int | float) and isinstance(b, int | float) else None
        rows.append({"metric": label, "original": a, "resimulated": b, "difference": diff})
    return rows


def overridden_command_parameters(overrides: Sequence[tuple[str, Any]]) -> set[str]:
    """Names, as live commands carry them, of the parameters the overrides set
    (``guidance_pct`` for ``--guidance``, ``mode`` for ``--mode``)."""
    names: set[str] = set()
    for key, _value in overrides:
        path = sims.axis_path(key)
        if path == "mode":
            names.add("mode")
        elif path.startswith("parameters."):
            names.add(path[len("parameters.") :])
    return names


def _original_file(columns: Any) -> Path | None:
    """The one Parquet file the original telemetry is read from (None: several files, or
    not read from a file)."""
    return columns.path if isinstance(columns, sims.StoredColumns) else None


def _same_path(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False


_COMPARE_BYTES = 1 << 22


def _same_bytes(a: Path, b: Path) -> bool:
    """Two different files with the same content (a re-simulation written by the writer that
    wrote the original: same plan and seed, same bytes)."""
    try:
        if _same_path(a, b) or a.stat().st_size != b.stat().st_size:
            return False
        with a.open("rb") as fa, b.open("rb") as fb:  # in pieces: a 30-min file is ~0.5 GB
            while True:
                piece = fa.read(_COMPARE_BYTES)
                if piece != fb.read(_COMPARE_BYTES):
                    return False
                if not piece:
                    return True
    except OSError:
        return False


def resimulate(
    rec: sims.Recorded,
    overrides: Sequence[tuple[str, Any]],
    out: Path,
    *,
    save_telemetry: bool = True,
    ignore_commands: bool = False,
    ideal_timing: bool = False,
) -> dict[str, Any]:
    """Run the changed plan (with the session's commands); write files; return the summary.

    A session the runner recorded is re-run through the runner's own loop with the lateness
    of each of its ticks (unless ``ideal_timing``): see ``sims.run_as_the_runner_did``."""
    from therapy.metrics import dumps_report, recompute_report

    if rec.plan is None:
        raise sims.SourceError(f"{rec.label}: no plan.json (or plan in report.json) to re-run")
    plan = sims.normalise_plan(apply_overrides(rec.plan, overrides))
    recorded, unplaced = sims.command_schedule(rec.live_events, float(plan.get("dt_s") or 0.001))
    if ignore_commands:
        commands: list[sims.Command] = []
        dropped = [c.as_dict() for c in recorded]
    else:
        commands, dropped = sims.without_overridden(
            recorded, overridden_command_parameters(overrides)
        )
    # then it must reproduce the original
    check = not overrides and not ignore_commands and not ideal_timing
    original_columns = rec.columns() if check or rec.report is None else None
    original_report = (
        rec.report
        if rec.report is not None
        else recompute_report(original_columns if original_columns is not None else {}, {})
    )
    t0 = time.perf_counter()
    if rec.recorded_by_runner:
        lateness = None
        if not ideal_timing:
            source = original_columns if original_columns is not None else rec.columns()
            lateness = source.get("lateness_s")
        columns, report, outcomes = sims.run_as_the_runner_did(plan, commands, lateness)
    else:  # an `exo simulate` folder: a plan and nothing else (no command was ever given)
        columns, report = sims.run_plan(plan)
        outcomes = [
            {**c.as_dict(), "applied": False, "error": "not a session the runner recorded"}
            for c in commands
        ]
    wall_s = time.perf_counter() - t0
    report_text = dumps_report(report)  # canonical: re-encoding the parsed text gives it back
    report = json.loads(report_text)
    tel_path = out / "telemetry.parquet"
    original_file = _original_file(original_columns)
    if check and original_file is not None and _same_path(original_file, tel_path):
        # --out is the source folder: the original must be read before it is overwritten
        assert isinstance(original_columns, sims.StoredColumns)
        original_columns.load_all()
        original_file = None
    out.mkdir(parents=True, exist_ok=True)
    (out / "plan.json").write_text(json.dumps(plan, indent=1, sort_keys=True) + "\n")
    (out / "report.json").write_text(report_text)
    if save_telemetry:
        sims.write_columns_parquet(tel_path, columns)
    elif tel_path.exists():
        tel_path.unlink()  # an earlier run's, not this one's
    rows = comparison_rows(original_report, report)
    (out / "comparison.csv").write_text(sims.rows_to_csv(rows), encoding="utf-8")
    summary: dict[str, Any] = {
        "source": rec.label,
        "overrides": {k: v for k, v in overrides},
        "plan": plan,
        "simulated_s": report.get("duration_s"),
        "comparison": rows,
        "loop": "runner (recorded lateness replayed)"
        if rec.recorded_by_runner and not ideal_timing
        else "runner (ideal timing)"
        if rec.recorded_by_runner
        else "exo simulate (headless, unpaced)",
        "commands": {
            "reapplied": outcomes,
            "dropped": dropped,
            "dropped_because": "--ignore-commands"
            if ignore_commands
            else "overridden (the override holds for the whole re-simulation)",
            "unplaced": unplaced,
        },
    }
    if check:
        assert original_columns is not None
        if save_telemetry and original_file is not None and _same_bytes(original_file, tel_path):
            # the file just written is the original file, byte for byte
            summary["telemetry_check"] = "telemetry.parquet byte-identical to the original"
            diffs = []
        else:
            # ``columns`` are in their stored form (float32 values, mode/fault codes, which
            # the comparison names): what was written, without reading the file back
            summary["telemetry_check"] = "column by column, sample by sample"
            if isinstance(original_columns, sims.StoredColumns):
                original_columns.load_all()  # every column is compared: one read
            diffs = telemetry_differences(original_columns, columns)
        summary["telemetry_identical"] = not diffs
        summary["telemetry_differences"] = diffs[:20]
    (out / "comparison.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    run_info = {"wall_s": wall_s, "real_time_factor": (summary["simulated_s"] or 0.0) / wall_s}
    (out / "run.json").write_text(json.dumps(run_info, indent=1, sort_keys=True) + "\n")
    summary["wall_s"] = wall_s
    return summary


def _fmt(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def register(app: typer.Typer) -> None:
    @app.command("resimulate")
    def resimulate_cmd(
        source: Annotated[
            str, typer.Argument(help="session id (database) or an `exo simulate` output folder")
        ],
        mode: Annotated[str | None, typer.Option(help="therapy mode")] = None,
        controller: Annotated[str | None, typer.Option(help="controller name")] = None,
        guidance: Annotated[float | None, typer.Option(help="active-assist guidance (%)")] = None,
        resistance: Annotated[
            float | None, typer.Option(help="active-resist viscous resistance (N·m·s/rad)")
        ] = None,
        strength: Annotated[
            float | None, typer.Option(help="simulated patient's strength (%)")
        ] = None,
        spasticity: Annotated[
            float | None, typer.Option(help="simulated patient's spasticity (0..1)")
        ] = None,
        duration: Annotated[float | None, typer.Option(help="duration (s)")] = None,
        set_: Annotated[
            list[str] | None,
            typer.Option("--set", help="any plan field, KEY=VALUE (repeatable), e.g. band_deg=3"),
        ] = None,
        out: Annotated[Path | None, typer.Option(help="output folder")] = None,
        telemetry: Annotated[bool, typer.Option(help="write telemetry.parquet")] = True,
        ignore_commands: Annotated[
            bool,
            typer.Option(
                "--ignore-commands",
                help="run the plan alone, without the commands given during the session",
            ),
        ] = False,
        ideal_timing: Annotated[
            bool,
            typer.Option(
                "--ideal-timing",
                help="a recorded clinic session: run every tick on time instead of with the "
                "lateness recorded for it (a tick more than 20 ms late stops a session)",
            ),
        ] = False,
    ) -> None:
        """Re-run a session's plan (same patient and seed) with other parameters; compare.

        Commands given during the session (live parameter changes and mode switches, pause,
        resume, stop, e-stop) are re-applied at the tick they were applied. An option you
        give wins over the session's commands for that parameter: with --guidance 40 the
        guidance is 40 % throughout (recorded guidance changes are dropped; --mode drops
        recorded mode switches); everything else in those commands, and every other command,
        is still re-applied. --ignore-commands runs the plan alone. A clinic session is re-run
        with the lateness each of its ticks had (a late tick is an input, as a command is);
        --ideal-timing runs it on time.
        """
        overrides: list[tuple[str, Any]] = []
        for key, value in (
            ("mode", mode),
            ("controller", controller),
            ("guidance_pct", guidance),
            ("resistance", resistance),
            ("strength_pct", strength),
            ("spasticity", spasticity),
            ("duration_s", duration),
        ):
            if value is not None:
                overrides.append((key, value))
        sims.prefer_small_pages()  # long sessions: no synchronous THP compaction
        sims.reuse_freed_memory()  # nor page faults again for each column-sized temporary
        try:
            for text in set_ or []:
                overrides.append(parse_assignment(text))
            rec = sims.load_recorded(source)
            target = out
            if target is None:
                target = (
                    rec.telemetry_dir / "resim" if rec.kind == "dir" else Path(f"resim-{source}")
                )
            summary = resimulate(
                rec,
                overrides,
                target,
                save_telemetry=telemetry,
                ignore_commands=ignore_commands,
                ideal_timing=ideal_timing,
            )
        except (sims.SourceError, sims.GridError, ValueError, OSError) as exc:
            raise _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None
        except KeyboardInterrupt:
            typer.echo("interrupted", err=True)
            raise typer.Exit(130) from None
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"{summary['source']}: original vs re-simulated")
        for col in ("metric", "original", "re-simulated", "difference"):
            table.add_column(col, justify="left" if col == "metric" else "right")
        for row in summary["comparison"]:
            table.add_row(
                row["metric"],
                _fmt(row["original"]),
                _fmt(row["resimulated"]),
                _fmt(row["difference"]),
            )
        console = Console()
        console.print(table)
        rate = (summary["simulated_s"] or 0.0) / summary["wall_s"] if summary["wall_s"] else 0.0
        typer.echo(
            f"re-simulated {summary['simulated_s']:.2f} s in {summary['wall_s']:.2f} s ({rate:.0f}× real time); wrote {target}"
        )
        cmds = summary["commands"]
        if cmds["reapplied"]:
            applied = [c for c in cmds["reapplied"] if c["applied"]]
            kinds = sorted({c["kind"] for c in applied})
            typer.echo(
                f"re-applied {len(applied)} of {len(cmds['reapplied'])} session command(s)"
                + (f" ({', '.join(kinds)})" if kinds else "")
                + " at their recorded ticks"
            )
            for c in cmds["reapplied"]:
                if not c["applied"]:
                    typer.echo(
                        f"note: command at tick {c['tick']} ({c['kind']}) not applied: {c['error']}",
                        err=True,
                    )
        if cmds["dropped"]:
            typer.echo(
                f"note: {len(cmds['dropped'])} recorded command(s) dropped: {cmds['dropped_because']}",
                err=True,
            )
        if cmds["unplaced"]:
            kinds = sorted({e["kind"] for e in cmds["unplaced"]})
            typer.echo(
                f"note: {len(cmds['unplaced'])} session command(s) ({', '.join(kinds)}) have no "
                "recorded tick and are not re-applied; the telemetry differs from there on",
                err=True,
            )
        if "telemetry_identical" in summary:
            if summary["telemetry_identical"]:
                typer.echo("telemetry identical to the original")
            else:
                typer.echo("telemetry DIFFERS from the original:", err=True)
                for line in summary["telemetry_differences"][:10]:
                    typer.echo(f"  {line}", err=True)
                raise typer.Exit(1)
