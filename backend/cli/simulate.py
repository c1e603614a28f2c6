"""``exo simulate``: run a therapy plan headless on the simulated exoskeleton.

Writes to ``--out``: ``telemetry.parquet`` (the CONTRACTS columns; float32 except ``t_s``,
``tick``; ``mode``/``fault`` as names), ``report.json`` (`therapy.metrics.session_report` of the
columns as stored, plus the run summary), ``plan.json`` (the resolved plan: ``--plan`` of it
re-runs the same session), ``run.json`` (wall-clock figures of this run: ``wall_s``,
``real_time_factor``) and PNG plots. The same plan and seed give byte-identical
``telemetry.parquet``, ``report.json`` and ``plan.json``; only ``run.json`` measures the machine.
Bad arguments: one line on stderr, exit code 2.

`run_plan` is the one headless entry point (also for ``exo batch`` / ``exo resimulate``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import typer

if TYPE_CHECKING:
    from therapy.loop import RunResult, SessionSpec

#: Names this module gives from ``therapy.loop``, imported on first use: every ``exo``
#: command imports this module to register ``exo simulate``, and ``therapy.loop`` (the
#: devices, modes, trajectories, control laws behind it) is ~0.1 s that ``exo replay`` or
#: ``exo db`` never use.
_FROM_LOOP = ("FAULT_NAMES", "MODE_NAMES", "LoopRunner", "RunResult", "SessionSpec", "build_kernel")


def __getattr__(name: str) -> Any:
    if name in _FROM_LOOP:
        import therapy.loop

        return getattr(therapy.loop, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


FloatArray = np.ndarray

#: Plan fields that are simulator options rather than therapy (`SessionSpec.sim`).
_FLOAT32_EXEMPT = ("t_s", "tick")

#: Keys of `RunResult.summary()` that measure the machine, not the session: they go to
#: ``run.json``, not into the report (same plan and seed → byte-identical report.json).
WALL_CLOCK_KEYS: tuple[str, ...] = ("wall_s", "real_time_factor")


def split_wall_clock(summary: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the run summary without wall-clock figures, the wall-clock figures)."""
    run = {k: v for k, v in summary.items() if k not in WALL_CLOCK_KEYS}
    wall = {k: summary[k] for k in WALL_CLOCK_KEYS if k in summary}
    return run, wall


def normalise_plan(plan: Mapping[str, Any]) -> SessionSpec:
    """Validate a plan dict (ValueError naming the field) → the resolved `SessionSpec`."""
    from therapy.loop import SessionSpec

    return SessionSpec.from_dict(plan)


def make_device(spec: SessionSpec, backend: str = "sim") -> Any:
    """The exoskeleton for a spec: simulated, or the CANopen driver against emulated drives."""
    from backend.services.device_factory import make_session_device

    return make_session_device(spec, backend)


def stored_columns(result: RunResult) -> dict[str, np.ndarray]:
    """The telemetry columns as stored: float32 round trip except t_s / tick.

    The round trip is done in place, through one float32 buffer, in the columns
    ``as_columns`` has just made for this call (two new arrays per column took ~45 % longer)."""
    cols = result.telemetry.as_columns()
    out: dict[str, np.ndarray] = {}
    buffer: np.ndarray | None = None
    for name, values in cols.items():
        if name not in _FLOAT32_EXEMPT and name not in ("mode", "fault"):
            if buffer is None or buffer.shape != values.shape:
                buffer = np.empty(values.shape, dtype=np.float32)
            np.copyto(buffer, values, casting="same_kind")
            np.copyto(values, buffer)
        out[name] = values
    return out


def run_plan(
    plan: Mapping[str, Any] | SessionSpec,
    *,
    progress: Callable[[float], None] | None = None,
    device: Any = None,
    check_feasibility: bool = True,
) -> tuple[dict[str, np.ndarray], dict[str, Any], RunResult]:
    """Run a plan headless: (columns as stored, report, run result).
    ``check_feasibility``: `therapy.feasibility` refuses a plan known to fault (ValueError);
    off only to watch such a plan fault.

    The report holds no wall-clock figures (they are in ``result.wall_s``)."""
    from therapy.devices import load_device
    from therapy.loop import FAULT_NAMES, MODE_NAMES, LoopRunner, SessionSpec, build_kernel
    from therapy.metrics import body_weight_from_mass, session_report
    from therapy.tracking_warning import config_from_parameters

    spec = plan if isinstance(plan, SessionSpec) else normalise_plan(plan)
    profile = load_device(spec.device)
    exo = device if device is not None else make_device(spec)
    kernel = build_kernel(
        spec,
        profile,
        joint_names=exo.joint_names,
        actuated_joint_names=exo.actuated_joint_names,
        check_feasibility=check_feasibility,
    )
    total = spec.duration_s

    def on_block(_cols: tuple[str, ...], rows: np.ndarray, _wall: np.ndarray) -> None:
        if progress is not None and rows.size:
            progress(min(float(rows[-1, 0]) / total, 1.0))

    runner = LoopRunner(
        kernel,
        exo,
        paced=False,
        on_block=on_block if progress else None,
        block_rows=500,
        handle_signals=False,
    )
    try:
        result = runner.run()
    finally:
        exo.close()
    columns = stored_columns(result)
    estop_at = result.estop_requested_at_s
    body_weight_n = body_weight_from_mass(float(spec.patient["mass_kg"]))
    report_args = {"estop_at_s": estop_at, "body_weight_n": body_weight_n}
    report = session_report(
        columns,
        mode_names=MODE_NAMES,
        fault_names=FAULT_NAMES,
        meta={"plan": spec.to_dict(), "report_args": report_args},
        estop_at_s=estop_at,
        body_weight_n=body_weight_n,
        linear_joints=profile.linear_joint_names(),
        tracking_warning=config_from_parameters(spec.parameters),
    )
    report["run"], _wall = split_wall_clock(result.summary())
    return columns, report, result


#: Columns stored dictionary-encoded (names, a handful of distinct values). The numeric columns
#: are not: with pyarrow's default (a dictionary tried for every column) almost every float
#: column overflows its dictionary page and falls back to plain, and writing took ~2.7× as
#: long for a ~1.4× larger file (full-7dof, 20 s: 61 ms / 6.4 MB vs 23 ms / 4.6 MB).
DICTIONARY_COLUMNS: tuple[str, ...] = ("mode", "fault")


def _label_array(values: np.ndarray, label_of: Callable[[Any], str]) -> Any:
    """Codes → a dictionary array of their names, value for value the array
    ``pa.array([label_of(v) for v in values]).dictionary_encode()`` (dictionary in order of
    first appearance), with ``label_of`` called once per distinct code, not once per row."""
    import pyarrow as pa

    codes, first, inverse = np.unique(np.asarray(values), return_index=True, return_inverse=True)
    labels = [label_of(v) for v in codes]
    first_row: dict[str, int] = {}
    for label, row in zip(labels, first.tolist(), strict=True):
        first_row[label] = min(first_row.get(label, row), row)
    dictionary = sorted(first_row, key=first_row.__getitem__)
    index_of = {label: i for i, label in enumerate(dictionary)}
    to_index = np.array([index_of[label] for label in labels], dtype=np.int32)
    return pa.DictionaryArray.from_arrays(
        pa.array(to_index[inverse.reshape(-1)], type=pa.int32()),
        pa.array(dictionary, type=pa.string()),
    )


def _mode_label(code: Any) -> str:
    from therapy.loop import MODE_NAMES

    return MODE_NAMES.get(int(code), str(code))


def _fault_label(code: Any) -> str:
    from therapy.loop import FAULT_NAMES

    return FAULT_NAMES.get(int(code), "") if code else ""


def write_parquet(path: Path, columns: Mapping[str, np.ndarray]) -> None:
    """The columns → ``telemetry.parquet``: ``t_s`` float64, ``tick`` int64, ``mode`` /
    ``fault`` as names (dictionary-encoded), the rest float32."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays: dict[str, Any] = {}
    for name, values in columns.items():
        if name == "t_s":
            arrays[name] = pa.array(values, type=pa.float64())
        elif name == "tick":
            arrays[name] = pa.array(values.astype(np.int64))
        elif name == "mode":
            arrays[name] = _label_array(values, _mode_label)
        elif name == "fault":
            arrays[name] = _label_array(values, _fault_label)
        else:
            arrays[name] = pa.array(values.astype(np.float32))
    dictionary = [n for n in DICTIONARY_COLUMNS if n in arrays]
    pq.write_table(pa.table(arrays), path, use_dictionary=dictionary)


def write_plots(
    out: Path, columns: Mapping[str, np.ndarray], actuated: tuple[str, ...]
) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = columns["t_s"]
    files = []
    n = len(actuated)
    fig, axes = plt.subplots(n, 1, figsize=(9, 1.6 * n + 1), sharex=True, squeeze=False)
    for ax, j in zip(axes[:, 0], actuated, strict=True):
        ax.plot(t, np.rad2deg(columns[f"q_ref_rad.{j}"]), "k--", lw=0.8, label="reference")
        ax.plot(t, np.rad2deg(columns[f"q_rad.{j}"]), lw=0.9, label="measured")
        ax.set_ylabel(f"{j}\n(deg)", fontsize=7)
    axes[0, 0].legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(out / "tracking.png", dpi=80)
    plt.close(fig)
    files.append("tracking.png")
    fig, ax = plt.subplots(figsize=(9, 4))
    for j in actuated:
        ax.plot(t, columns[f"tau_device_nm.{j}"], lw=0.7, label=j)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("device torque (N·m)")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "torque.png", dpi=80)
    plt.close(fig)
    files.append("torque.png")
    return files


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=2)


def _float(name: str, value: str | None) -> float | None:
    if value is None:
        return None
    try:
        v = float(value)
    except ValueError:
        _fail(f"--{name} must be a number, got {value!r}")
        raise AssertionError from None  # unreachable
    if not math.isfinite(v):
        _fail(f"--{name} must be finite, got {value!r}")
    return v


def _plan_from_args(args: Mapping[str, str | None]) -> dict[str, Any]:
    from therapy.loop import SessionSpec

    plan: dict[str, Any] = {}
    if args["plan"] is not None:
        spec = SessionSpec.from_json(args["plan"])
        plan = spec.to_dict()
    for key in ("device", "scenario", "mode", "trajectory", "speed", "controller"):
        if args[key] is not None:
            plan[key] = args[key]
    if args["duration"] is not None:
        plan["duration_s"] = _float("duration", args["duration"])
    if args["seed"] is not None:
        try:
            plan["seed"] = int(args["seed"])
        except ValueError:
            _fail(f"--seed must be an integer, got {args['seed']!r}")
    if args["friction"] is not None:
        if args["friction"] not in ("on", "off"):
            _fail(f"--friction must be on or off, got {args['friction']!r}")
        plan["friction"] = args["friction"] == "on"
    patient = dict(plan.get("patient") or {"height_m": 1.70, "mass_kg": 70.0})
    for key, field in (("height", "height_m"), ("mass", "mass_kg"), ("strength", "strength_pct")):
        if args[key] is not None:
            patient[field] = _float(key, args[key])
    if args["affected_side"] is not None:
        patient["affected_side"] = args["affected_side"]
    plan["patient"] = patient
    params = dict(plan.get("parameters") or {})
    for key, field in (
        ("guidance", "guidance_pct"),
        ("resistance", "resistance"),
        ("estop_at", "estop_at_s"),
        ("stop_time", "stop_time_s"),
        ("phase_offset", "phase_offset"),
    ):
        if args[key] is not None:
            params[field] = _float(key.replace("_", "-"), args[key])
    plan["parameters"] = params
    return plan


def register(app: typer.Typer) -> None:
    @app.command(
        "simulate",
        context_settings={"ignore_unknown_options": True, "allow_extra_args": True},
    )
    def simulate(
        ctx: typer.Context,
        out: str = typer.Option(None, "--out", help="output folder (created)"),
        device: str = typer.Option(None, help="device profile (exo model --list)"),
        scenario: str = typer.Option(None, help="suspended | treadmill | overground | ..."),
        mode: str = typer.Option(
            None, help="passive | active | active-assist | active-resist | mirror"
        ),
        trajectory: str = typer.Option(
            None, help="gait | exercise | sit_to_stand | step_up | hold"
        ),
        speed: str = typer.Option(None, help="VerySlow | Slow | Free | Fast | VeryFast"),
        duration: str = typer.Option(None, help="session length (s)"),
        height: str = typer.Option(None, help="patient height (m)"),
        mass: str = typer.Option(None, help="patient mass (kg)"),
        friction: str = typer.Option(None, help="joint friction in the simulator: on | off"),
        seed: str = typer.Option(None, help="random seed"),
        controller: str = typer.Option(None, help="pid | pd_gravity | computed_torque | ..."),
        guidance: str = typer.Option(None, help="active-assist guidance (%)"),
        resistance: str = typer.Option(None, help="active-resist viscous resistance (N·m·s/rad)"),
        strength: str = typer.Option(None, help="simulated patient strength (%)"),
        estop_at: str = typer.Option(None, "--estop-at", help="e-stop at this time (s)"),
        stop_time: str = typer.Option(None, "--stop-time", help="e-stop stop time (s)"),
        phase_offset: str = typer.Option(None, "--phase-offset", help="mirror phase (cycles)"),
        affected_side: str = typer.Option(None, "--affected-side", help="left | right"),
        plan: str = typer.Option(None, "--plan", help="plan JSON file (flags override it)"),
        plots: bool = typer.Option(True, "--plots/--no-plots", help="write PNG plots"),
        backend: str = typer.Option(
            "sim",
            "--backend",
            help="sim (MuJoCo directly) | canopen-emulated (the CANopen driver against "
            "emulated CiA 402 drives whose motors are the simulation)",
        ),
    ) -> None:
        """Run a therapy plan headless on the simulated exoskeleton."""
        if ctx.args:
            _fail(f"unexpected argument(s): {' '.join(ctx.args)}")
        if out is None:
            _fail("--out DIR is required")
        args = {
            "device": device,
            "scenario": scenario,
            "mode": mode,
            "trajectory": trajectory,
            "speed": speed,
            "duration": duration,
            "height": height,
            "mass": mass,
            "friction": friction,
            "seed": seed,
            "controller": controller,
            "guidance": guidance,
            "resistance": resistance,
            "strength": strength,
            "estop_at": estop_at,
            "stop_time": stop_time,
            "phase_offset": phase_offset,
            "affected_side": affected_side,
            "plan": plan,
        }
        try:
            spec = normalise_plan(_plan_from_args(args))
            from therapy.devices import list_devices

            if spec.device not in list_devices():
                _fail(f"--device must be one of {', '.join(list_devices())}, got {spec.device!r}")
            if backend not in ("sim", "canopen-emulated"):
                _fail(f"--backend must be sim or canopen-emulated, got {backend!r}")
            from therapy.devices import load_device
            from therapy.feasibility import require_feasible

            require_feasible(spec, load_device(spec.device))  # a plan known to fault: exit 2
            exo = make_device(spec, backend)
        except ValueError as exc:
            _fail(str(exc).splitlines()[0] if str(exc) else "invalid arguments")
            return
        out_dir = Path(out)
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            _fail(f"--out: cannot create {out}: {exc.strerror}")

        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        with Progress(
            TextColumn("[bold]simulate[/] {task.description}"),
            BarColumn(),
            TextColumn("{task.percentage:>5.1f} %"),
            TimeRemainingColumn(),
            transient=True,
        ) as bar:
            task = bar.add_task(f"{spec.device} {spec.mode} {spec.trajectory}", total=1.0)
            columns, report, result = run_plan(
                spec, device=exo, progress=lambda f: bar.update(task, completed=f)
            )
        from therapy.metrics import dumps_report

        write_parquet(out_dir / "telemetry.parquet", columns)
        (out_dir / "plan.json").write_text(json.dumps(spec.to_dict(), indent=2, sort_keys=True))
        files = ["telemetry.parquet", "report.json", "plan.json"]
        if plots:
            actuated = tuple(
                c[len("q_ref_rad.") :]
                for c in columns
                if c.startswith("q_ref_rad.") and np.isfinite(columns[c]).any()
            )
            files += write_plots(out_dir, columns, actuated)
        files.append("run.json")
        report["files"] = files
        (out_dir / "report.json").write_text(dumps_report(report))
        _run, wall = split_wall_clock(result.summary())
        (out_dir / "run.json").write_text(json.dumps(wall, indent=2, sort_keys=True) + "\n")
        summ = report.get("summary", {})
        rms, mx = summ.get("tracking_rms_deg"), summ.get("tracking_max_deg")
        line = (
            f"{result.status}: {result.duration_s:.2f} s simulated in {result.wall_s:.1f} s"
            f" ({result.duration_s / max(result.wall_s, 1e-9):.1f}x real time)"
        )
        if rms is not None and mx is not None:
            line += f"; tracking rms {rms:.4f} deg, max {mx:.4f} deg"
        if report.get("estop_stop_time_s") is not None:
            line += f"; e-stop stop time {report['estop_stop_time_s']:.3f} s"
        typer.echo(line)
        typer.echo(f"wrote {', '.join(files)} to {out_dir}")
