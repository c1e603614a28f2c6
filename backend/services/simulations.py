"""Batch studies and simulation jobs: a grid of plans run headless in parallel processes.

A *plan* is what ``exo simulate --plan plan.json`` accepts (control's plan format). A *grid*
is a base plan plus axes; its cases are the cartesian product of the axes, in the order the
axes are written::

    [base]                      # every case starts from this plan
    device = "full-7dof"
    mode = "passive"
    duration_s = 10
    seed = 0

    [grid]                      # each key: a list of values (one axis)
    height_m = [1.6, 1.8]       # patient axes: height_m, mass_kg, strength_pct, spasticity
    strength_pct = [0, 50]
    mode = ["passive", "active-assist"]
    guidance_pct = [40, 70]     # a mode parameter (short names: PARAMETER_SHORTHANDS;
                                # any other as parameters.<name>, sim.<option>, patient.<field>)

Each case runs in a worker process (``ProcessPoolExecutor``, forked from a warm fork server;
for the server's jobs at lowered priority so that a live therapy session keeps its timing).
Results are collected in case order, so the summary table does not depend on the number of
workers: 1 worker and N workers give byte-identical tables (wall-clock times go to a separate
``timing.json``).

The REST API (``backend/api/routes/simulations.py``) runs jobs through :class:`JobManager`:
one job at a time per server, limits per job and per user, state on disk under
``<data_dir>/simulations/<job id>/`` so results survive a restart.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import csv
import io
import itertools
import json
import math
import multiprocessing as mp
import os
import threading
import time
import tomllib
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from backend.services import headless
from therapy.commands import Command
from therapy.parameters import upgrade_spellings

PATIENT_AXES: tuple[str, ...] = ("height_m", "mass_kg", "strength_pct", "spasticity")
#: Where a short axis name goes in the plan (see also PARAMETER_SHORTHANDS).
AXIS_PATHS: dict[str, str] = {
    "height_m": "patient.height_m",
    "mass_kg": "patient.mass_kg",
    "strength_pct": "patient.strength_pct",
    "affected_side": "patient.affected_side",
    "spasticity": "sim.spasticity",
}
PLAN_FIELDS: frozenset[str] = frozenset(
    {
        "device",
        "mode",
        "trajectory",
        "speed",
        "controller",
        "duration_s",
        "scenario",
        "friction",
        "seed",
        "dt_s",
        "patient",
        "parameters",
        "sim",
    }
)


#: Mode / session parameters that may be written without the ``parameters.`` prefix.
PARAMETER_SHORTHANDS: frozenset[str] = frozenset(
    {
        "guidance_pct",
        "band_deg",
        "adaptive",
        "resistance",
        "stiffness_nm_per_rad",
        "phase_offset",
        "estop_at_s",
        "estop_category",
        "stop_time_s",
        "period_s",
        "amplitude_scale",
        "blend_s",
    }
)


def axis_path(key: str) -> str:
    """The dotted plan path an axis (or a [base] shorthand) sets; GridError if unknown."""
    if "." in key or key in PLAN_FIELDS:
        return key
    if key in AXIS_PATHS:
        return AXIS_PATHS[key]
    if key in PARAMETER_SHORTHANDS:
        return f"parameters.{key}"
    raise GridError(
        f"unknown plan field {key!r} (plan fields: {', '.join(sorted(PLAN_FIELDS))}; patient: "
        f"{', '.join(AXIS_PATHS)}; write other mode parameters as parameters.{key})"
    )


GRID_SECTIONS: frozenset[str] = frozenset({"base", "grid", "patients", "study"})
MAX_CASES_CLI = 100_000

#: Report figures that make the summary table (report path → column name).
SUMMARY_METRICS: tuple[tuple[tuple[str, ...], str], ...] = (
    (("summary", "tracking_rms_deg"), "tracking_rms_deg"),
    (("summary", "tracking_max_deg"), "tracking_max_deg"),
    (("summary", "tracking_max_joint"), "tracking_max_joint"),
    (("summary", "assistance_fraction"), "assistance_fraction"),
    (("summary", "device_work_positive_j"), "device_work_positive_j"),
    (("summary", "device_work_negative_j"), "device_work_negative_j"),
    (("summary", "patient_work_positive_j"), "patient_work_positive_j"),
    (("summary", "patient_work_negative_j"), "patient_work_negative_j"),
    (("summary", "interaction_torque_rms_nm"), "interaction_torque_rms_nm"),
    (("summary", "strides"), "strides"),
    (("gait", "cadence_steps_per_min"), "cadence_steps_per_min"),
    (("gait", "stance_pct_left"), "stance_pct_left"),
    (("gait", "stance_pct_right"), "stance_pct_right"),
    (("gait", "stance_symmetry_index"), "stance_symmetry_index"),
    (("gait", "double_support_pct"), "double_support_pct"),
    (("faults", "count"), "faults"),
    (("estop_stop_time_s",), "estop_stop_time_s"),
    (("duration_s",), "simulated_s"),
)


class GridError(ValueError):
    """A grid (or plan) that cannot be run; the message names the field."""


# =============================================================================================
# The plan runner: control's headless simulation
# =============================================================================================
PlanRunner = Callable[[Mapping[str, Any], Any], tuple[Mapping[str, Any], Mapping[str, Any]]]


def normalise_plan(plan: Mapping[str, Any]) -> dict[str, Any]:
    """The complete plan ``exo simulate --plan`` would run; GridError naming a bad field."""
    try:
        spec = headless.normalise_plan(dict(plan))
    except (ValueError, TypeError, KeyError) as exc:
        raise GridError(str(exc).strip("'\"")) from exc
    out: dict[str, Any] = json.loads(json.dumps(spec.to_dict()))
    return out


#: Keys of ``report["run"]`` that measure the machine, not the session (left out so that the
#: same plan and seed give byte-identical reports).
WALL_CLOCK_RUN_KEYS: tuple[str, ...] = ("wall_s", "real_time_factor")


def run_plan(plan: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run one plan headless: (telemetry columns as stored, report without wall-clock data)."""
    columns, report, _result = headless.run_plan(dict(plan))
    run = report.get("run")
    if isinstance(run, dict):
        for key in WALL_CLOCK_RUN_KEYS:
            run.pop(key, None)
    return columns, report


def watchdog_lateness(lateness_s: Any, dt_s: float) -> Any:
    """What the runner's safety supervisor was given at each tick, from the telemetry's
    ``lateness_s`` (each tick's lateness against the 1 kHz schedule): the runner's own
    ``Pacer`` fed the tick start times that lateness implies (tick 0, then the clock
    re-anchored, then ``t0 + k·dt + lateness[k]``). Runners without a Pacer gave the
    supervisor the schedule lateness itself.

    ``Pacer.start_tick``'s arithmetic for all ticks at once (it depends on the previous
    tick's start, which the recording gives, not on its own results), operation for
    operation, so the figures are the same bits as the per-tick calls (tested against
    them); the per-tick calls cost ~2 µs a tick, a sixth of a full-7dof tick."""
    import numpy as np

    late = np.zeros(0) if lateness_s is None else np.asarray(lateness_s, dtype=np.float64)
    late = np.where(np.isfinite(late), late, 0.0)
    try:
        from backend.services.session_loop import Pacer
    except ImportError:
        return late
    pacer = Pacer(dt_s, 0.0)
    due = pacer.t0_s + np.arange(late.size) * pacer.dt_s  # t0 = 0 before and after reanchor
    now = np.arange(late.size) * dt_s + late  # when each tick started
    gap = now - due
    schedule = np.where(gap > 0.0, gap, 0.0)  # max(0.0, now - due)
    out = schedule.copy()  # ticks 0 and 1 (after the re-anchor): no previous start
    if late.size > 2:
        since = now[2:] - now[1:-1] - pacer.dt_s
        stalled = np.where(since > 0.0, since, 0.0)  # max(0.0, now - prev - dt)
        sched = schedule[2:]
        judged = np.where(stalled < sched, stalled, sched)  # min(schedule, stalled)
        out[2:] = np.where(sched > pacer.max_drift_s, sched, judged)
    return out


def run_as_the_runner_did(
    plan: Mapping[str, Any],
    commands: Sequence[Command] = (),
    lateness_s: Any = None,
) -> tuple[dict[str, Any], dict[str, Any], list[dict[str, Any]]]:
    """Re-run a session the session runner recorded, the way its worker ran it: the one
    session engine, each command applied before its tick through the same calls the worker
    makes, and tick ``k`` given the lateness the worker's supervisor judged for it
    (:func:`watchdog_lateness` of the recorded ``lateness_s``: the supervisor stops a session
    whose tick was more than its limit late, ``missed_ticks``, so a real session's timing is
    one of its inputs). Unpaced; returns (columns as stored, report, command outcomes)."""
    import numpy as np

    from therapy.engine import compile_session, run_headless
    from therapy.plan import SessionPlan
    from therapy.report import session_report_for

    spec = SessionPlan.from_dict(dict(plan))
    engine = compile_session(spec, headless.make_device(spec))
    sched = np.zeros(0) if lateness_s is None else np.asarray(lateness_s, dtype=np.float64)
    late = watchdog_lateness(sched, spec.dt_s)
    run = run_headless(engine, commands=commands, lateness_s=late, recorded_lateness_s=sched)
    outcomes: list[dict[str, Any]] = []
    for cmd, error in run.command_outcomes:
        result = cmd.as_dict()
        result["applied"] = error is None
        if error is not None:
            result["error"] = error
        outcomes.append(result)
    columns = headless.stored_columns(run.telemetry)
    estop_at = run.estop_requested_at_s
    report = session_report_for(spec, columns, estop_at_s=estop_at)
    report["run"] = {
        "status": run.status,
        "ticks": run.ticks,
        "duration_s": run.duration_s,
        "estop_requested_at_s": estop_at,
        "mode_changes": [list(m) for m in run.mode_changes],
        "replayed_lateness": bool(late.size and np.any(late > 0)),
    }
    return columns, report, outcomes


def plan_duration_s(plan: Mapping[str, Any]) -> float:
    """Simulated seconds a (normalised) plan asks for."""
    value = plan.get("duration_s", plan.get("duration"))
    try:
        return float(value) if value is not None else 0.0
    except (TypeError, ValueError):
        return 0.0


# =============================================================================================
# Grids
# =============================================================================================
@dataclass(frozen=True)
class Grid:
    """A base plan, axes, and the expanded cases (normalised plans, in case order)."""

    base: dict[str, Any]
    axes: tuple[tuple[str, tuple[Any, ...]], ...]
    cases: tuple[dict[str, Any], ...]
    labels: tuple[dict[str, Any], ...]  # per case: axis name → value
    name: str = "batch"

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.axes)

    @property
    def simulated_s(self) -> float:
        return float(sum(plan_duration_s(c) for c in self.cases))


def _flatten(prefix: str, table: Mapping[str, Any]) -> Iterable[tuple[str, Any]]:
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            yield from _flatten(name + ".", value)
        else:
            yield name, value


def _set_dotted(target: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = target
    for part in parts[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = {}
            node[part] = child
        node = child
    node[parts[-1]] = value


def grid_from_mapping(
    data: Mapping[str, Any],
    *,
    max_cases: int = MAX_CASES_CLI,
    normalise: Callable[[Mapping[str, Any]], dict[str, Any]] | None = None,
    shorthand: bool = True,
) -> Grid:
    """Validate and expand a grid given as a mapping (TOML or JSON). GridError if bad.

    With ``shorthand`` (grids) [base] may use the short axis names; without (a single plan
    posted to the API) [base] is taken verbatim as an ``exo simulate --plan`` plan."""
    if not isinstance(data, Mapping):
        raise GridError("grid must be a table with [base] and [grid] sections")
    unknown = sorted(set(data) - GRID_SECTIONS)
    if unknown:
        raise GridError(
            f"grid: unknown section(s) {', '.join(unknown)} (expected base, grid, patients, study)"
        )
    base = data.get("base", {})
    if not isinstance(base, Mapping):
        raise GridError("grid: [base] must be a table of plan fields")
    study = data.get("study", {})
    if not isinstance(study, Mapping):
        raise GridError("grid: [study] must be a table")
    name = str(study.get("name", "batch"))
    axes: list[tuple[str, tuple[Any, ...]]] = []
    seen: set[str] = set()
    for section in ("patients", "grid"):
        table = data.get(section, {})
        if not isinstance(table, Mapping):
            raise GridError(f"grid: [{section}] must be a table of lists")
        for key, values in _flatten("", table):
            if section == "patients" and key not in PATIENT_AXES and "." not in key:
                raise GridError(
                    f"grid: [patients] {key}: unknown patient axis "
                    f"(expected one of {', '.join(PATIENT_AXES)})"
                )
            if key in seen:
                raise GridError(f"grid: axis {key} given twice")
            seen.add(key)
            if not isinstance(values, list):
                raise GridError(f"grid: [{section}] {key} must be a list of values, got {values!r}")
            if not values:
                raise GridError(f"grid: [{section}] {key} is an empty list")
            if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
                raise GridError(f"grid: [{section}] {key} has duplicate values")
            axes.append((key, tuple(values)))
    n_cases = math.prod(len(v) for _, v in axes) if axes else 1
    if n_cases > max_cases:
        raise GridError(f"grid: {n_cases} cases exceed the limit of {max_cases}")
    norm = normalise or normalise_plan
    cases: list[dict[str, Any]] = []
    labels: list[dict[str, Any]] = []
    base_dict: dict[str, Any] = {}
    for key, value in json.loads(json.dumps(dict(base))).items():
        if not shorthand:
            base_dict[key] = value
        elif isinstance(value, dict) and key in PLAN_FIELDS:
            for sub, v in _flatten("", value):  # merged with shorthands given beside it
                _set_dotted(base_dict, f"{key}.{sub}", v)
        else:
            _set_dotted(base_dict, axis_path(key), value)
    for combo in itertools.product(*(values for _, values in axes)):
        plan = json.loads(json.dumps(base_dict))
        label: dict[str, Any] = {}
        for (key, _), value in zip(axes, combo, strict=True):
            _set_dotted(plan, axis_path(key), value)
            label[key] = value
        try:
            cases.append(norm(plan))
        except GridError as exc:
            where = ", ".join(f"{k}={v}" for k, v in label.items()) or "base"
            raise GridError(f"grid case ({where}): {exc}") from exc
        labels.append(label)
    return Grid(base_dict, tuple(axes), tuple(cases), tuple(labels), name)


def load_grid(path: Path, **kwargs: Any) -> Grid:
    """Read a GRID.toml (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise GridError(f"grid file not found: {path}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise GridError(f"{path.name}: not valid TOML: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise GridError(f"{path.name}: not a UTF-8 text file") from exc
    return grid_from_mapping(data, **kwargs)


# =============================================================================================
# Running cases
# =============================================================================================
#: Modules a worker needs, imported once in the fork server (workers fork from it warm):
#: all that a case imports on first use (a fresh worker's first case imported the compiled
#: tick with numba, the feasibility check, the device factory: ~0.3 s), and last the warm-up
#: that loads the compiled tick itself (``simulation_warmup``).
WORKER_PRELOAD: tuple[str, ...] = (
    "numpy",
    "mujoco",
    "therapy.loop",
    "therapy.engine",
    "therapy.report",
    "therapy.metrics",
    "therapy.dynamics",
    "therapy.feasibility",
    "therapy.tracking_warning",
    "sim.compiled_tick",
    "sim",
    "backend.services.device_factory",
    "backend.services.headless",
    "backend.services.simulations",
    "backend.services.simulation_warmup",
)


#: Thread pools of the numerical libraries, one thread per worker: a worker is one process
#: per core, and a 1-worker baseline must not borrow the second core through BLAS threads.
SINGLE_THREAD_ENV: dict[str, str] = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}


def _pool_context() -> Any:
    """``forkserver`` where available: a clean server process (no threads of ours, no open
    database) imports the simulation once; each worker forks from it, so a pool starts in
    milliseconds instead of re-importing MuJoCo per worker (``spawn`` elsewhere). The server
    is started with :data:`SINGLE_THREAD_ENV` (read by OpenBLAS / OpenMP when numpy loads)."""
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(list(WORKER_PRELOAD))
        _start_forkserver(SINGLE_THREAD_ENV)
        return ctx
    return mp.get_context("spawn")


def _start_forkserver(env: Mapping[str, str]) -> None:
    """Start this process's fork server (if not yet running) with ``env`` added to the
    environment it inherits (names already set are left as the user set them); our own
    environment is restored afterwards."""
    from multiprocessing import forkserver

    added = {k: v for k, v in env.items() if k not in os.environ}
    os.environ.update(added)
    try:
        forkserver.ensure_running()
    finally:
        for k in added:
            os.environ.pop(k, None)


def _init_worker(niceness: int) -> None:
    """Worker start: priority, one thread for Arrow's pools, no THP compaction stalls."""
    _lower_priority(niceness)
    with contextlib.suppress(ImportError, AttributeError):
        import pyarrow as pa

        pa.set_cpu_count(1)
        pa.set_io_thread_count(1)
    prefer_small_pages()


def _lower_priority(niceness: int) -> None:
    # Server-side jobs yield the CPU to live sessions (their loop runs at normal priority).
    if niceness > 0:
        with contextlib.suppress(OSError, AttributeError):
            os.nice(niceness)


def _worker_environment(names: Sequence[str]) -> dict[str, str | None]:
    """(tests) The environment a pool worker sees."""
    return {k: os.environ.get(k) for k in names}


def _get(report: Mapping[str, Any], path: Sequence[str]) -> Any:
    node: Any = report
    for key in path:
        if not isinstance(node, Mapping) or key not in node:
            return None
        node = node[key]
    return node


def summary_row(
    index: int, label: Mapping[str, Any], report: Mapping[str, Any] | None, error: str | None
) -> dict[str, Any]:
    """One row of the summary table: case index, axis values, the report's key figures."""
    row: dict[str, Any] = {"case": index}
    for key, value in label.items():
        row[key] = value if isinstance(value, str | int | float | bool) else json.dumps(value)
    for path, column in SUMMARY_METRICS:
        row[column] = _get(report, path) if report is not None else None
    row["error"] = error or ""
    return row


@dataclass
class CaseOutcome:
    index: int
    report: dict[str, Any] | None
    error: str | None
    wall_s: float
    cpu_s: float = 0.0  # CPU time of the worker process on this case (all its threads)
    worker_pid: int = 0


def _run_case(
    index: int, plan: Mapping[str, Any], case_dir: str | None, save_telemetry: bool
) -> CaseOutcome:
    """Worker-process entry: one plan; files under ``case_dir`` when given."""
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        columns, report = run_plan(plan)
        report_d = json.loads(json.dumps(report, allow_nan=False))
        if case_dir is not None:
            from therapy.metrics import dumps_report

            d = Path(case_dir)
            d.mkdir(parents=True, exist_ok=True)
            (d / "plan.json").write_text(json.dumps(plan, indent=1, sort_keys=True) + "\n")
            (d / "report.json").write_text(dumps_report(report_d))
            if save_telemetry:
                write_columns_parquet(d / "telemetry.parquet", columns)
        return CaseOutcome(
            index, report_d, None, time.perf_counter() - t0, time.process_time() - c0, os.getpid()
        )
    except Exception as exc:  # one failed case must not sink the batch: it is a table row
        message = f"{type(exc).__name__}: {exc}".splitlines()[0][:500]
        return CaseOutcome(index, None, message, time.perf_counter() - t0, time.process_time() - c0)


def write_columns_parquet(path: Path, columns: Mapping[str, Any]) -> None:
    """Telemetry columns → Parquet, exactly as ``exo simulate`` writes ``telemetry.parquet``."""
    headless.write_parquet(Path(path), columns)


ProgressFn = Callable[[int, int, CaseOutcome], None]


def run_cases(
    grid: Grid,
    *,
    workers: int = 1,
    out_dir: Path | None = None,
    save_telemetry: bool = False,
    progress: ProgressFn | None = None,
    cancel: threading.Event | None = None,
    niceness: int = 0,
) -> list[CaseOutcome]:
    """Run every case; outcomes in case order whatever the number of workers."""
    if workers < 1:
        raise GridError(f"workers must be >= 1, got {workers}")
    n = len(grid.cases)
    outcomes: list[CaseOutcome | None] = [None] * n
    case_dirs = [
        str(out_dir / "cases" / f"{i:05d}") if out_dir is not None else None for i in range(n)
    ]
    done = 0
    ctx = _pool_context()
    with cf.ProcessPoolExecutor(
        max_workers=min(workers, max(n, 1)),
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(niceness,),
    ) as pool:
        # longest cases first: the last case to start is a short one, so the workers finish
        # together (results are put back in case order)
        order = sorted(range(n), key=lambda i: -plan_duration_s(grid.cases[i]))
        pending = {
            pool.submit(_run_case, i, grid.cases[i], case_dirs[i], save_telemetry): i for i in order
        }
        try:
            for fut in cf.as_completed(pending):
                outcome = fut.result()
                outcomes[outcome.index] = outcome
                done += 1
                if progress is not None:
                    progress(done, n, outcome)
                if cancel is not None and cancel.is_set():
                    for other in pending:
                        other.cancel()
                    break
        except BaseException:
            for other in pending:
                other.cancel()
            raise
    return [o for o in outcomes if o is not None]


# =============================================================================================
# Results: table, plots
# =============================================================================================
def summary_rows(grid: Grid, outcomes: Sequence[CaseOutcome]) -> list[dict[str, Any]]:
    return [
        summary_row(o.index, grid.labels[o.index], o.report, o.error)
        for o in sorted(outcomes, key=lambda o: o.index)
    ]


def _csv_value(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def rows_to_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    if not rows:
        return ""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    header = list(rows[0].keys())
    writer.writerow(header)
    for row in rows:
        writer.writerow([_csv_value(row.get(k)) for k in header])
    return buf.getvalue()


def write_summary(out_dir: Path, rows: Sequence[Mapping[str, Any]]) -> dict[str, Path]:
    """``summary.csv`` and ``summary.parquet`` (same rows, same column order)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / "summary.csv"
    csv_path.write_text(rows_to_csv(rows), encoding="utf-8")
    header = list(rows[0].keys()) if rows else ["case"]
    columns: dict[str, list[Any]] = {k: [r.get(k) for r in rows] for k in header}
    arrays = {}
    for k, values in columns.items():
        present = [v for v in values if v is not None]
        if present and all(isinstance(v, bool) for v in present):
            arrays[k] = pa.array(values, type=pa.bool_())
        elif present and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in present
        ):
            arrays[k] = pa.array([None if v is None else float(v) for v in values], pa.float64())
        else:
            arrays[k] = pa.array([None if v is None else str(v) for v in values], pa.string())
    pq_path = out_dir / "summary.parquet"
    pq.write_table(pa.table(arrays), pq_path, compression="zstd")
    return {"csv": csv_path, "parquet": pq_path}


PLOT_METRICS: tuple[tuple[str, str], ...] = (
    ("tracking_rms_deg", "tracking RMS error (deg)"),
    ("assistance_fraction", "assistance fraction (device share of positive work)"),
    ("patient_work_positive_j", "patient positive work (J)"),
    ("stance_symmetry_index", "stance symmetry index (%)"),
)


def comparison_plots(out_dir: Path, grid: Grid, rows: Sequence[Mapping[str, Any]]) -> list[Path]:
    """One PNG per metric: x = the numeric axis with most values, one line per other combo."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    varying = [(k, v) for k, v in grid.axes if len(v) > 1]
    numeric = [
        (k, v)
        for k, v in varying
        if all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
    ]
    if not rows:
        return []
    x_axis = max(numeric, key=lambda kv: len(kv[1]))[0] if numeric else None
    series_axes = [k for k, _ in varying if k != x_axis]
    paths: list[Path] = []
    out_dir.mkdir(parents=True, exist_ok=True)
    for metric, title in PLOT_METRICS:
        if all(r.get(metric) is None for r in rows):
            continue
        fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=100)
        groups: dict[str, list[Mapping[str, Any]]] = {}
        for r in rows:
            key = ", ".join(f"{a}={r.get(a)}" for a in series_axes) or "all cases"
            groups.setdefault(key, []).append(r)
        for key, members in list(groups.items())[:12]:
            pts: list[tuple[float, float]] = []
            for r in members:
                y = r.get(metric)
                x = r.get(x_axis) if x_axis else r["case"]
                if isinstance(y, int | float) and isinstance(x, int | float):
                    pts.append((float(x), float(y)))
            if not pts:
                continue
            # mean over cases sharing an x value (axes beyond 12 series are averaged)
            xs = sorted({p[0] for p in pts})
            ys = [
                float(sum(p[1] for p in pts if p[0] == x) / sum(1 for p in pts if p[0] == x))
                for x in xs
            ]
            ax.plot(xs, ys, marker="o", label=key)
        ax.set_xlabel(x_axis or "case")
        ax.set_ylabel(title)
        ax.grid(True, alpha=0.3)
        if len(groups) > 1:
            ax.legend(fontsize=7)
        ax.set_title(f"{grid.name}: {metric}")
        fig.tight_layout()
        path = out_dir / f"compare_{metric}.png"
        fig.savefig(path, metadata={"Software": None})
        plt.close(fig)
        paths.append(path)
    return paths


@dataclass
class BatchResult:
    rows: list[dict[str, Any]]
    files: dict[str, Path]
    wall_s: float
    failed: int


def run_batch(
    grid: Grid,
    out_dir: Path,
    *,
    workers: int = 1,
    save_telemetry: bool = False,
    plots: bool = True,
    progress: ProgressFn | None = None,
    cancel: threading.Event | None = None,
    niceness: int = 0,
) -> BatchResult:
    """Run a grid and write summary.csv, summary.parquet, grid.json, timing.json, plots.
    ``niceness`` > 0 lowers the workers' priority (the server's jobs use it)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # case folders of an earlier, larger grid in the same folder would be mistaken for ours
    cases_dir = out_dir / "cases"
    if cases_dir.is_dir():
        import shutil

        for old in cases_dir.iterdir():
            if old.is_dir() and old.name.isdigit() and int(old.name) >= len(grid.cases):
                shutil.rmtree(old)
    t0 = time.perf_counter()
    outcomes = run_cases(
        grid,
        workers=workers,
        out_dir=out_dir,
        save_telemetry=save_telemetry,
        progress=progress,
        cancel=cancel,
        niceness=niceness,
    )
    wall = time.perf_counter() - t0
    rows = summary_rows(grid, outcomes)
    files = write_summary(out_dir, rows)
    grid_json = out_dir / "grid.json"
    grid_json.write_text(
        json.dumps(
            {"name": grid.name, "base": grid.base, "axes": [[k, list(v)] for k, v in grid.axes]},
            indent=1,
            sort_keys=True,
        )
        + "\n"
    )
    files["grid"] = grid_json
    timing = {
        "workers": workers,
        "wall_s": wall,
        "cases": len(grid.cases),
        "simulated_s": grid.simulated_s,
        "case_wall_s": [o.wall_s for o in sorted(outcomes, key=lambda o: o.index)],
        "case_cpu_s": [o.cpu_s for o in sorted(outcomes, key=lambda o: o.index)],
        "case_worker_pid": [o.worker_pid for o in sorted(outcomes, key=lambda o: o.index)],
    }
    (out_dir / "timing.json").write_text(json.dumps(timing, indent=1) + "\n")
    files["timing"] = out_dir / "timing.json"
    if plots:
        for i, p in enumerate(comparison_plots(out_dir, grid, rows)):
            files[f"plot{i}"] = p
    failed = sum(1 for r in rows if r["error"])
    return BatchResult(rows, files, wall, failed)


# =============================================================================================
# Jobs for the REST API
# =============================================================================================
JOB_STATUSES: tuple[str, ...] = (
    "queued",
    "running",
    "completed",
    "failed",
    "cancelled",
    "interrupted",
)


@dataclass(frozen=True)
class JobLimits:
    """Per-job and per-user limits, so one user cannot starve the server."""

    max_cases_per_job: int = 64
    max_simulated_s_per_job: float = 3600.0
    max_duration_s_per_case: float = 600.0
    max_active_jobs_per_user: int = 2
    max_queued_jobs_total: int = 32
    workers: int = 1
    niceness: int = 10  # simulation workers yield the CPU to live therapy sessions


class JobLimitError(ValueError):
    """A job over a limit; ``status_code`` 413 (too large) or 429 (too many)."""

    def __init__(self, message: str, status_code: int) -> None:
        super().__init__(message)
        self.status_code = status_code


@dataclass
class Job:
    id: str
    owner_id: int
    kind: str  # "plan" | "grid"
    status: str
    total: int
    done: int = 0
    failed: int = 0
    created_at: float = field(default_factory=time.time)
    started_at: float | None = None
    finished_at: float | None = None
    error: str | None = None
    simulated_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "owner_id": self.owner_id,
            "kind": self.kind,
            "status": self.status,
            "progress": {
                "done": self.done,
                "total": self.total,
                "failed": self.failed,
                "fraction": (self.done / self.total) if self.total else 1.0,
            },
            "created_at": self.created_at,
            "started_at": self.started_at,
            "finished_at": self.finished_at,
            "error": self.error,
            "simulated_s": self.simulated_s,
        }


class JobManager:
    """Queues simulation jobs and runs them one at a time in a background thread."""

    def __init__(
        self, root: Path, *, limits: JobLimits | None = None, execute: bool = True
    ) -> None:
        self.root = Path(root)
        self.execute = execute  # False: jobs are accepted and stay queued (a server without
        # a runner, e.g. API tests of other parts)
        self.root.mkdir(parents=True, exist_ok=True)
        self.limits = limits or JobLimits()
        self._lock = threading.Lock()
        self._jobs: dict[str, Job] = {}
        self._grids: dict[str, Grid] = {}
        self._queue: list[str] = []
        self._cancel: dict[str, threading.Event] = {}
        self._wake = threading.Condition(self._lock)
        self._closed = False
        self._load()
        self._thread = threading.Thread(target=self._work, name="simulation-jobs", daemon=True)
        if execute:
            self._thread.start()

    # -- persistence ---------------------------------------------------------------------------
    def _job_dir(self, job_id: str) -> Path:
        return self.root / job_id

    def _save(self, job: Job) -> None:
        d = self._job_dir(job.id)
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / "job.json.tmp"
        tmp.write_text(json.dumps(job.as_dict(), sort_keys=True))
        os.replace(tmp, d / "job.json")

    def _load(self) -> None:
        for path in sorted(self.root.glob("*/job.json")):
            try:
                data = json.loads(path.read_text())
                job = Job(
                    id=data["id"],
                    owner_id=int(data["owner_id"]),
                    kind=data["kind"],
                    status=data["status"],
                    total=int(data["progress"]["total"]),
                    done=int(data["progress"]["done"]),
                    failed=int(data["progress"]["failed"]),
                    created_at=float(data["created_at"]),
                    started_at=data.get("started_at"),
                    finished_at=data.get("finished_at"),
                    error=data.get("error"),
                    simulated_s=float(data.get("simulated_s", 0.0)),
                )
            except (OSError, ValueError, KeyError, TypeError):
                continue
            if job.status in ("queued", "running"):
                # The server stopped under it; the request is not re-run behind anyone's back.
                job.status = "interrupted"
                job.error = "the server restarted before the job finished; submit it again"
                self._save(job)
            self._jobs[job.id] = job

    # -- API -----------------------------------------------------------------------------------
    def check_grid(self, grid: Grid) -> None:
        lim = self.limits
        n = len(grid.cases)
        if n > lim.max_cases_per_job:
            raise JobLimitError(
                f"job too large: {n} cases (limit {lim.max_cases_per_job} per job)", 413
            )
        for i, case in enumerate(grid.cases):
            d = plan_duration_s(case)
            if d > lim.max_duration_s_per_case:
                raise JobLimitError(
                    f"case {i}: duration_s {d:g} exceeds {lim.max_duration_s_per_case:g} s", 413
                )
        if grid.simulated_s > lim.max_simulated_s_per_job:
            raise JobLimitError(
                f"job too large: {grid.simulated_s:g} simulated seconds "
                f"(limit {lim.max_simulated_s_per_job:g} s per job)",
                413,
            )

    def submit(self, owner_id: int, grid: Grid, *, kind: str) -> Job:
        self.check_grid(grid)
        with self._lock:
            if self._closed:
                raise JobLimitError("the simulation service is shutting down", 503)
            active = [
                j
                for j in self._jobs.values()
                if j.owner_id == owner_id and j.status in ("queued", "running")
            ]
            if len(active) >= self.limits.max_active_jobs_per_user:
                raise JobLimitError(
                    f"too many active jobs: {len(active)} queued or running "
                    f"(limit {self.limits.max_active_jobs_per_user} per user); wait or cancel one",
                    429,
                )
            if len(self._queue) >= self.limits.max_queued_jobs_total:
                raise JobLimitError("the simulation queue is full; try again later", 429)
            job = Job(
                id=uuid.uuid4().hex,
                owner_id=owner_id,
                kind=kind,
                status="queued",
                total=len(grid.cases),
                simulated_s=grid.simulated_s,
            )
            self._jobs[job.id] = job
            self._grids[job.id] = grid
            self._cancel[job.id] = threading.Event()
            self._save(job)
            self._queue.append(job.id)
            self._wake.notify_all()
        return job

    def get(self, job_id: str) -> Job | None:
        with self._lock:
            return self._jobs.get(job_id)

    def list(self, owner_id: int | None = None) -> list[Job]:
        with self._lock:
            jobs = [j for j in self._jobs.values() if owner_id is None or j.owner_id == owner_id]
        return sorted(jobs, key=lambda j: j.created_at)

    def cancel(self, job_id: str) -> Job:
        with self._lock:
            job = self._jobs[job_id]
            if job.status == "queued":
                self._queue.remove(job_id)
                job.status = "cancelled"
                job.finished_at = time.time()
                self._save(job)
            elif job.status == "running":
                self._cancel[job_id].set()
            return job

    def results(self, job_id: str) -> dict[str, Any]:
        """Summary rows (and per-case reports of a single-plan job)."""
        d = self._job_dir(job_id)
        path = d / "results.json"
        if not path.exists():
            raise FileNotFoundError(job_id)
        data: dict[str, Any] = json.loads(path.read_text())
        return data

    def results_path(self, job_id: str, name: str) -> Path | None:
        allowed = {"summary.csv", "summary.parquet", "results.json"}
        if name not in allowed:
            return None
        path = self._job_dir(job_id) / name
        return path if path.exists() else None

    def wait(self, job_id: str, timeout_s: float = 60.0) -> Job:
        """Block until the job is no longer queued/running (tests, CLI)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            job = self.get(job_id)
            if job is not None and job.status not in ("queued", "running"):
                return job
            time.sleep(0.05)
        raise TimeoutError(f"job {job_id} still running after {timeout_s} s")

    def close(self) -> None:
        with self._lock:
            self._closed = True
            for ev in self._cancel.values():
                ev.set()
            self._wake.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout=30.0)

    # -- worker ----------------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            with self._lock:
                while not self._queue and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                job_id = self._queue.pop(0)
                job = self._jobs[job_id]
                grid = self._grids.pop(job_id)
                job.status = "running"
                job.started_at = time.time()
                self._save(job)
                cancel = self._cancel[job_id]
            self._run_job(job, grid, cancel)

    def _run_job(self, job: Job, grid: Grid, cancel: threading.Event) -> None:
        def progress(done: int, total: int, outcome: CaseOutcome) -> None:
            with self._lock:
                job.done = done
                job.failed += 1 if outcome.error else 0
                self._save(job)

        out_dir = self._job_dir(job.id)
        try:
            result = run_batch(
                grid,
                out_dir,
                workers=self.limits.workers,
                niceness=self.limits.niceness,
                plots=False,
                progress=progress,
                cancel=cancel,
            )
            reports: list[Any] = []
            if job.kind == "plan":
                case = out_dir / "cases" / "00000" / "report.json"
                reports = [json.loads(case.read_text())] if case.exists() else [None]
            payload = {"rows": result.rows, "reports": reports}
            (out_dir / "results.json").write_text(json.dumps(payload, sort_keys=True))
            with self._lock:
                job.status = "cancelled" if cancel.is_set() else "completed"
                job.failed = result.failed
        except Exception as exc:  # reported in the job, never a crashed server thread
            with self._lock:
                job.status = "failed"
                job.error = f"{type(exc).__name__}: {exc}".splitlines()[0][:500]
        with self._lock:
            job.finished_at = time.time()
            self._save(job)


# =============================================================================================
# Recorded sessions: an `exo simulate` output folder, or a session in the database
# =============================================================================================
#: Session events that changed a running session: commands, as the API recorded the request
#: (no tick) and as the session's worker recorded applying it (``t_s`` = tick · dt, and for
#: ``estop_applied`` the ``tick``). ``start`` marks where the running session begins.
LIVE_EVENT_KINDS: tuple[str, ...] = (
    "start",
    "parameter_change",
    "pause",
    "resume",
    "stop",
    "estop",
    "estop_applied",
)
#: Commands (their names in :class:`Command`) and the event kinds that record applying them.
COMMAND_KINDS: tuple[str, ...] = ("set_parameters", "pause", "resume", "stop", "estop")
_APPLIED_KIND = {
    "parameter_change": "set_parameters",
    "pause": "pause",
    "resume": "resume",
    "stop": "stop",
    "estop_applied": "estop",
}
_REQUEST_KIND = {
    "parameter_change": "set_parameters",
    "pause": "pause",
    "resume": "resume",
    "stop": "stop",
    "estop": "estop",
}
CONTROL_DT_S = 0.001


def _event_tick(event: Mapping[str, Any], dt_s: float) -> int | None:
    data = event.get("data") or {}
    tick = data.get("tick") if isinstance(data, Mapping) else None
    if isinstance(tick, int | float) and not isinstance(tick, bool):
        return int(tick)
    t_s = event.get("t_s")
    if isinstance(t_s, int | float) and not isinstance(t_s, bool) and math.isfinite(t_s):
        return int(round(float(t_s) / dt_s))
    return None


def command_schedule(
    events: Sequence[Mapping[str, Any]], dt_s: float = CONTROL_DT_S
) -> tuple[list[Command], list[dict[str, Any]]]:
    """The commands of a recorded session, in tick order, and the ones that cannot be placed.

    A command is placed at the tick its worker recorded applying it (``parameter_change`` with
    ``t_s``; ``estop_applied``; ``pause`` / ``resume`` / ``stop`` with ``t_s`` or a ``tick``).
    The API's own records of the requests (no ``t_s``) are duplicates of those; a request of a
    kind with fewer applied records than requests has no tick and is returned as unplaced.
    Requests recorded before the session's (last) ``start`` changed its plan, not the running
    session (see :func:`start_parameters`).
    """
    last_start = max((i for i, e in enumerate(events) if e.get("kind") == "start"), default=-1)
    placed: list[tuple[int, int, Command]] = []
    requests: dict[str, list[dict[str, Any]]] = {k: [] for k in COMMAND_KINDS}
    applied: dict[str, int] = dict.fromkeys(COMMAND_KINDS, 0)
    for order, ev in enumerate(events):
        kind = str(ev.get("kind"))
        if kind == "start":
            continue
        data = ev.get("data") or {}
        tick = _event_tick(ev, dt_s) if kind in _APPLIED_KIND else None
        if tick is not None and kind != "estop":
            name = _APPLIED_KIND[kind]
            params: dict[str, Any] = {}
            if name == "set_parameters":
                raw = data.get("parameters", data) if isinstance(data, Mapping) else {}
                # a recording may hold a spelling since retired: replayed under its kept name
                params = upgrade_spellings({k: v for k, v in dict(raw).items() if k != "tick"})
            placed.append((tick, order, Command(tick, name, params)))
            applied[name] += 1
        elif kind in _REQUEST_KIND and order > last_start:
            if (
                kind == "estop"
                and isinstance(data, Mapping)
                and not data.get("reached_runner", True)
            ):
                continue  # never reached the loop
            requests[_REQUEST_KIND[kind]].append(dict(ev))
    unplaced: list[dict[str, Any]] = []
    for name in COMMAND_KINDS:
        extra = len(requests[name]) - applied[name]
        if extra > 0:
            unplaced.extend(requests[name][-extra:])
    placed.sort(key=lambda x: (x[0], x[1]))
    return [c for _, _, c in placed], unplaced


def without_overridden(
    commands: Sequence[Command], overridden: Iterable[str]
) -> tuple[list[Command], list[dict[str, Any]]]:
    """Commands with the parameters the researcher overrode taken out (the override holds for
    the whole re-simulation: ``--guidance 40`` means 40 % throughout, so a recorded guidance
    change is dropped; a recorded mode switch is dropped when ``--mode`` is given). Returns
    (the commands left, what was dropped)."""
    names = set(overridden)
    kept: list[Command] = []
    dropped: list[dict[str, Any]] = []
    for cmd in commands:
        if cmd.kind != "set_parameters" or not names & set(cmd.parameters):
            kept.append(cmd)
            continue
        gone = {k: v for k, v in cmd.parameters.items() if k in names}
        rest = {k: v for k, v in cmd.parameters.items() if k not in names}
        dropped.append({"tick": cmd.tick, "kind": cmd.kind, "parameters": gone})
        if rest:
            kept.append(Command(cmd.tick, cmd.kind, rest))
    return kept, dropped


class SourceError(ValueError):
    """A session or folder that cannot be replayed; the message says which and why."""


@dataclass
class Recorded:
    """What replay / resimulate need of a recorded session."""

    label: str  # "session 42" or the folder
    kind: str  # "dir" | "db"
    telemetry_dir: Path
    report: dict[str, Any] | None
    plan: dict[str, Any] | None
    patient: dict[str, Any] | None = None
    # commands given while a clinic session ran (kind, t_s, data), in recorded order; see
    # command_schedule for how they become ticks
    live_events: list[dict[str, Any]] = field(default_factory=list)
    # the stored report's JSON text as read (a folder's report.json), to compare a canonical
    # re-encoding with it without parsing that again
    report_text: str | None = None

    @property
    def recorded_by_runner(self) -> bool:
        """Telemetry the session runner wrote (its writer's ``meta.json`` is there), not an
        ``exo simulate`` folder: re-simulated with :func:`run_as_the_runner_did`."""
        return self.kind == "db" or (self.telemetry_dir / "meta.json").exists()

    def columns(self) -> Mapping[str, Any]:
        from backend.services import telemetry_store as store

        files = store.list_files(self.telemetry_dir)
        if not files.readable:
            raise SourceError(f"{self.label}: no telemetry in {self.telemetry_dir}")
        if files.final is not None:  # a finished session's one file: read as needed
            # (a lone segment or chunk may be merged away meanwhile: read it as a snapshot)
            return StoredColumns(files.readable[0])
        return read_telemetry(self.telemetry_dir)


def _column_values(col: Any) -> Any:
    """One telemetry column (pyarrow) as ``telemetry_store.read_columns`` gives it: numbers
    as float64, text as str objects (decoded through the dictionary, not row by row)."""
    import numpy as np
    import pyarrow as pa

    if pa.types.is_dictionary(col.type) or pa.types.is_string(col.type):
        parts = []
        for chunk in col.chunks:
            if pa.types.is_dictionary(chunk.type) and chunk.null_count == 0:
                labels = np.asarray(chunk.dictionary.to_pylist() + [None], dtype=object)
                parts.append(labels[chunk.indices.to_numpy(zero_copy_only=False)])
            else:  # nulls or plain strings: the exact per-row conversion
                parts.append(np.asarray(chunk.to_pylist(), dtype=object))
        return np.concatenate(parts) if parts else np.zeros(0, dtype=object)
    if col.null_count == 0 and (pa.types.is_floating(col.type) or pa.types.is_integer(col.type)):
        # one pass per column: each chunk converted straight into the float64 result
        arr = np.empty(len(col), dtype=np.float64)
        offset = 0
        for chunk in col.chunks:
            k = len(chunk)
            arr[offset : offset + k] = chunk.to_numpy(zero_copy_only=False)
            offset += k
        return arr
    return col.to_numpy().astype(np.float64)


def read_telemetry(directory: Path) -> dict[str, Any]:
    """``telemetry_store.read_columns``, value for value, without its per-row Python
    conversion of text columns (decoded through their dictionary instead): reading is most of
    a replay's time."""
    from backend.services import telemetry_store as store

    table = store.read_table(Path(directory))
    return {name: _column_values(table.column(name)) for name in table.column_names}


def prefer_small_pages() -> bool:
    """Stop numpy asking the kernel for transparent huge pages (``madvise(MADV_HUGEPAGE)``)
    for its large arrays, in this process; True if it did before.

    With ``/sys/kernel/mm/transparent_hugepage/defrag`` = ``madvise`` (this machine's
    setting) every fault in such an array may compact memory synchronously: allocating and
    filling 1.5 GB of float64 columns took 3–4 s CPU and 6–9 s wall instead of 0.55 s CPU /
    0.8–1.2 s wall (measured, 2 cores under load), and the arrays were no faster to use
    afterwards. A replay of a 30-minute session allocates about that much. The effect is
    the same as ``NUMPY_MADVISE_HUGEPAGE=0`` before numpy is imported."""
    try:
        from numpy._core import multiarray as ma
    except ImportError:  # numpy < 2
        from numpy.core import multiarray as ma  # type: ignore[no-redef]
    setter = getattr(ma, "_set_madvise_hugepage", None)
    if setter is None:
        return False
    return bool(setter(False))


#: glibc ``mallopt`` parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
#: glibc's largest mmap threshold on 64-bit (``DEFAULT_MMAP_THRESHOLD_MAX``).
_MMAP_THRESHOLD_MAX = 32 * 1024 * 1024


def reuse_freed_memory() -> bool:
    """Keep freed memory in this process for the next allocation instead of giving it back to
    the kernel (glibc ``mallopt``; False where that is not available). For a command that
    allocates and frees many arrays of one column's size (a 30-minute session: 14 MB each)
    and then exits.

    glibc hands blocks over its mmap threshold straight back to the kernel and trims the top
    of its heap past the trim threshold, so each new temporary of a long session faults its
    pages in again: ``exo replay`` of 30 minutes took 660 k page faults, 1.3–1.6 s of system
    time. Blocks up to 32 MB from the heap and no trimming: 490 k faults, ~1.05 s (measured,
    fresh processes, alternated), the same peak memory. Setting the trim threshold alone would
    be worse (it fixes the mmap threshold at its 128 kB start: 2.4 M faults)."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX) == 1
    return bool(ok and mallopt(_M_TRIM_THRESHOLD, 2**31 - 1) == 1)


class StoredColumns(Mapping[str, Any]):
    """The columns of one Parquet telemetry file, each read on first access (values as
    :func:`read_telemetry` gives them). A replay reads only the columns the metrics use
    (not ``qd_ref_rad_s.*``, the plantar taxels when ``grf_n`` is there, ``tick``), and
    never holds the whole file and its float64 copy at once."""

    def __init__(self, path: Path) -> None:
        import pyarrow.parquet as pq

        self.path = Path(path)
        self._file = pq.ParquetFile(self.path)
        self._names = tuple(self._file.schema_arrow.names)
        self._known = frozenset(self._names)
        self._cache: dict[str, Any] = {}

    def __getitem__(self, name: str) -> Any:
        try:
            return self._cache[name]
        except KeyError:
            if name not in self._known:
                raise
        values = _column_values(self._file.read(columns=[name]).column(0))
        self._cache[name] = values
        return values

    def __contains__(self, name: object) -> bool:
        return name in self._known

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    @property
    def loaded(self) -> tuple[str, ...]:
        """Columns read so far."""
        return tuple(n for n in self._names if n in self._cache)

    def load_all(self) -> None:
        """Read every column not read yet, in one pass over the file (a check that compares
        every column: one read instead of one per column, ~5× faster for 137 columns)."""
        missing = [n for n in self._names if n not in self._cache]
        if not missing:
            return
        table = self._file.read(columns=missing)
        for name in missing:
            self._cache[name] = _column_values(table.column(name))


def _read_json(path: Path, what: str) -> dict[str, Any] | None:
    return _read_json_text(path, what)[0]


def _read_json_text(path: Path, what: str) -> tuple[dict[str, Any] | None, str | None]:
    """(the JSON object in ``path``, its text); (None, None) when there is no such file."""
    if not path.exists():
        return None, None
    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SourceError(f"{path}: {what} is not readable JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise SourceError(f"{path}: {what} must be a JSON object")
    return data, text


def _folder_events(directory: Path) -> list[dict[str, Any]]:
    """Command events of a session runner's telemetry folder (``events.jsonl``: the worker's
    own records; a torn last line is skipped)."""
    path = directory / "events.jsonl"
    out: list[dict[str, Any]] = []
    if path.exists():
        for line in path.read_text(encoding="utf-8").splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                ev = json.loads(line)
                if isinstance(ev, dict) and ev.get("kind") in LIVE_EVENT_KINDS:
                    out.append({k: ev.get(k) for k in ("kind", "t_s", "data")})
    return out


def start_parameters(
    snapshot: Mapping[str, Any], events: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """The session's parameters when it started: its prescription's, with the changes made
    while it was still scheduled (``parameter_change`` requests before the last ``start``;
    the API's ``row.parameters``, which the runner is given at start, is exactly that)."""
    params = dict(snapshot.get("parameters") or {})
    starts = [i for i, e in enumerate(events) if e.get("kind") == "start"]
    for ev in events[: starts[-1]] if starts else []:
        data = ev.get("data") or {}
        if ev.get("kind") == "parameter_change" and isinstance(data, Mapping):
            change = data.get("parameters", data)
            if isinstance(change, Mapping):
                params.update(change)
    return params


def plan_from_db_session(
    device: str,
    snapshot: Mapping[str, Any],
    patient: Mapping[str, Any],
    parameters: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The headless plan of a recorded clinic session, as the session runner built it:
    `SessionPlan.from_record` of the record the API gave it (prescription, the parameters
    at start — plan keys such as ``seed``, ``scenario``, ``speed`` among them — and the
    patient's body). GridError if the runner would have refused it."""
    from therapy.plan import SessionPlan

    spec = {
        "device": device,
        "mode": snapshot.get("mode"),
        "trajectory": snapshot.get("trajectory"),
        "duration_s": snapshot.get("duration_s"),
        "parameters": dict(
            parameters if parameters is not None else snapshot.get("parameters") or {}
        ),
        "patient": dict(patient),
    }
    try:
        out: dict[str, Any] = json.loads(json.dumps(SessionPlan.from_record(spec).to_dict()))
    except (ValueError, TypeError, KeyError) as exc:
        raise GridError(str(exc).strip("'\"")) from exc
    return out


def load_recorded(source: str, *, settings: Any = None) -> Recorded:
    """``source``: a folder written by ``exo simulate`` (or a telemetry folder), or the id of a
    session in the database of ``settings`` (default: the environment's ``EXO_*``)."""
    path = Path(source)
    if path.is_dir():
        report, report_text = _read_json_text(path / "report.json", "report.json")
        plan = _read_json(path / "plan.json", "plan.json")
        if plan is None and report is not None:
            meta_plan = (report.get("meta") or {}).get("plan")
            plan = dict(meta_plan) if isinstance(meta_plan, Mapping) else None
        from backend.services import telemetry_store as store

        if not store.list_files(path).readable:
            raise SourceError(f"{path}: no telemetry here (expected telemetry.parquet)")
        return Recorded(
            str(path),
            "dir",
            path,
            report,
            plan,
            live_events=_folder_events(path),
            report_text=report_text,
        )
    if not source.isdigit():
        raise SourceError(f"no such session or folder: {source}")
    session_id = int(source)
    from backend.config import InsecureSecretError, load_settings
    from backend.db.engine import Database
    from backend.db.models import Patient, Report, SessionEvent, TherapySession

    if settings is None:
        from pydantic import ValidationError

        try:
            try:
                settings = load_settings()
            except (InsecureSecretError, ValidationError):
                settings = load_settings(demo=True)  # reading records needs no signing key
        except (ValidationError, ValueError) as exc:
            first = str(exc).splitlines()
            raise SourceError(f"settings (EXO_*): {first[-1].strip() if first else exc}") from exc
    database = Database(settings.resolved_database_url)
    try:
        with database.session() as db:
            row = db.get(TherapySession, session_id)
            if row is None:
                raise SourceError(f"session {session_id} not found in the database")
            patient_row = db.get(Patient, row.patient_id)
            report_row = db.query(Report).filter(Report.session_id == session_id).one_or_none()
            patient = {
                "height_m": patient_row.height_m if patient_row else 1.70,
                "mass_kg": patient_row.mass_kg if patient_row else 70.0,
                "affected_side": patient_row.affected_side if patient_row else "none",
            }
            if patient_row is not None and patient_row.rom_limits_rad:
                patient["rom_rad"] = dict(patient_row.rom_limits_rad)
            report = dict(report_row.content) if report_row is not None else None
            directory = row.telemetry_dir
            live = [
                {"kind": e.kind, "t_s": e.t_s, "data": dict(e.data or {})}
                for e in db.query(SessionEvent)
                .filter(SessionEvent.session_id == session_id)
                .filter(SessionEvent.kind.in_(LIVE_EVENT_KINDS))
                .order_by(SessionEvent.id)
            ]
            snapshot = row.plan_snapshot or {}
            plan = plan_from_db_session(
                row.device, snapshot, patient, start_parameters(snapshot, live)
            )
    except (SourceError, GridError):
        raise
    except Exception as exc:  # an unreachable or unmigrated database: one line, not a trace
        raise SourceError(f"session {session_id}: cannot read the database ({exc})") from exc
    finally:
        database.dispose()
    if not directory:
        raise SourceError(f"session {session_id} has no telemetry (never started?)")
    return Recorded(f"session {session_id}", "db", Path(directory), report, plan, patient, live)
