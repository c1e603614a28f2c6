"""``exo batch GRID.toml --workers N --out DIR``: a grid of simulated sessions in parallel.

The grid format is in ``backend/services/simulations.py``. Writes ``summary.csv`` and
``summary.parquet`` (one row per case, in case order: the same for any number of workers),
``grid.json``, ``timing.json``, comparison plots, and ``cases/<n>/report.json`` (+
``telemetry.parquet`` with ``--telemetry``). Exit 0 when every case ran, 1 when some case
failed (its row says why), 2 for a bad grid or bad options.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from backend.services import simulations as sims


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def register(app: typer.Typer) -> None:
    @app.command("batch")
    def batch_cmd(
        grid_file: Annotated[Path, typer.Argument(help="GRID.toml: [base] plan and [grid] axes")],
        workers: Annotated[int, typer.Option(help="parallel worker processes")] = 1,
        out: Annotated[Path, typer.Option(help="output folder")] = Path("batch-out"),
        telemetry: Annotated[bool, typer.Option(help="keep each case's telemetry")] = False,
        plots: Annotated[bool, typer.Option(help="write comparison plots")] = True,
        max_cases: Annotated[int, typer.Option(help="refuse grids larger than this")] = 10_000,
        progress: Annotated[bool, typer.Option(help="show a progress bar")] = True,
    ) -> None:
        """Run a grid of patients × devices × modes × parameters; one summary table."""
        cpu = os.cpu_count() or 1
        if not 1 <= workers <= max(4 * cpu, 1):
            raise _fail(f"--workers must be within 1..{4 * cpu}, got {workers}")
        if max_cases < 1:
            raise _fail(f"--max-cases must be >= 1, got {max_cases}")
        if out.exists() and not out.is_dir():
            raise _fail(f"--out {out} exists and is not a folder")
        try:
            grid = sims.load_grid(grid_file, max_cases=max_cases)
        except sims.GridError as exc:
            raise _fail(str(exc).splitlines()[0]) from None
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )
        from rich.table import Table

        console = Console(stderr=True)
        n = len(grid.cases)
        console.print(
            f"{grid.name}: {n} cases × {grid.simulated_s / max(n, 1):.1f} s simulated, "
            f"{workers} worker(s)"
        )
        bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("failed {task.fields[failed]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            disable=not progress,
        )
        failed = 0
        with bar:
            task = bar.add_task(grid.name, total=n, failed=0)

            def on_progress(done: int, total: int, outcome: sims.CaseOutcome) -> None:
                nonlocal failed
                failed += 1 if outcome.error else 0
                bar.update(task, completed=done, failed=failed)

            try:
                result = sims.run_batch(
                    grid,
                    out,
                    workers=workers,
                    save_telemetry=telemetry,
                    plots=plots,
                    progress=on_progress,
                )
            except OSError as exc:
                raise _fail(f"cannot write {out}: {exc.strerror or exc}") from None
            except KeyboardInterrupt:
                typer.echo("interrupted: cases not finished are not in the table", err=True)
                raise typer.Exit(130) from None
        table = Table(title=f"{grid.name}: {n} cases in {result.wall_s:.1f} s")
        shown = ["case", *grid.axis_names, "tracking_rms_deg", "assistance_fraction",
                 "patient_work_positive_j", "error"]  # fmt: skip
        for col in shown:
            table.add_column(col, overflow="fold")
        for row in result.rows[:30]:
            table.add_row(
                *(
                    f"{row[c]:.4g}" if isinstance(row.get(c), float) else str(row.get(c, ""))
                    for c in shown
                )
            )
        Console().print(table)
        if len(result.rows) > 30:
            typer.echo(f"... {len(result.rows) - 30} more rows in {result.files['csv']}")
        typer.echo(f"wrote {result.files['csv']} and {result.files['parquet']}")
        if result.failed:
            typer.echo(f"{result.failed} of {n} cases failed (see the error column)", err=True)
            raise typer.Exit(1)
