"""``exo simulate``: run a therapy plan headless on the simulated exoskeleton.

Writes to ``--out``: ``telemetry.parquet`` (the CONTRACTS columns; float32 except ``t_s``,
``tick``; ``mode``/``fault`` as names), ``report.json`` (`therapy.metrics.session_report` of the
columns as stored, plus the run summary), ``plan.json`` (the resolved plan: ``--plan`` of it
re-runs the same session), ``run.json`` (wall-clock figures of this run: ``wall_s``,
``real_time_factor``) and PNG plots. The same plan and seed give byte-identical
``telemetry.parquet``, ``report.json`` and ``plan.json``; only ``run.json`` measures the machine.
Bad arguments: one line on stderr, exit code 2.

The run itself is `backend.services.headless.run_plan`, shared with ``exo batch`` and the
simulations API.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import typer

#: Names this module gives from ``backend.services.headless``, imported on first use: every
#: ``exo`` command imports this module to register ``exo simulate``, and the engine behind a
#: headless run (devices, modes, trajectories, control laws) is ~0.1 s that ``exo replay``
#: or ``exo db`` never use.
_FROM_HEADLESS = (
    "WALL_CLOCK_KEYS",
    "make_device",
    "normalise_plan",
    "run_plan",
    "split_wall_clock",
    "stored_columns",
    "write_parquet",
)


def __getattr__(name: str) -> Any:
    if name in _FROM_HEADLESS:
        import backend.services.headless

        return getattr(backend.services.headless, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
    from therapy.plan import SessionPlan

    plan: dict[str, Any] = {}
    if args["plan"] is not None:
        spec = SessionPlan.from_json(args["plan"])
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
            "emulated CiA 402 drives whose motors are the simulation) | nodh-serial-emulated "
            "(paper 003's serial driver against an emulated board; hemiplegic-2dof)",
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
        from backend.services.headless import (
            make_device,
            normalise_plan,
            run_plan,
            split_wall_clock,
            write_parquet,
        )

        try:
            spec = normalise_plan(_plan_from_args(args))
            from therapy.devices import list_devices

            if spec.device not in list_devices():
                _fail(f"--device must be one of {', '.join(list_devices())}, got {spec.device!r}")
            from backend.services.device_factory import HEADLESS_BACKENDS

            if backend not in HEADLESS_BACKENDS:
                _fail(f"--backend must be one of {', '.join(HEADLESS_BACKENDS)}, got {backend!r}")
            from therapy.catalogue import PlanRefusedError, require_runnable
            from therapy.devices import load_device

            try:
                require_runnable(spec, load_device(spec.device))  # a plan known to fault: exit 2
            except PlanRefusedError as refused:
                _fail(f"{refused.advice.message}\n  details: {refused.advice.details}")
                return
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
