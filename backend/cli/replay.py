"""``exo replay SESSION_ID_OR_DIR``: play a recorded session back, recompute its report.

Headless (default): reads the telemetry (an ``exo simulate`` output folder, or a session of
the database in ``EXO_DATABASE_URL``), recomputes every metric with the arguments the stored
report was made with, compares the result with the stored report (exit 1 if they differ) and
writes ``report.json``, ``replay.json`` and plots to ``--out``.
With ``--viewer``: drives the 3D view (``backend/services/viewer.py``) at ``--speed`` × real
time, with play/pause, speed and a time slider to seek.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from backend.services import simulations as sims

MAX_SPEED = 1000.0


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


# ---------------------------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------------------------
#: Points per plotted line: a 9-inch figure at 90 dpi is 810 pixels wide.
PLOT_BUCKETS = 2000


def envelope(t: Any, y: Any, buckets: int = PLOT_BUCKETS) -> tuple[np.ndarray, np.ndarray]:
    """A long series reduced to the minimum and the maximum of each of ``buckets`` equal
    runs of samples, in time order (short series unchanged).

    A line of 1.8 million samples across 810 pixels draws, per pixel column, the band
    between its extremes; so does this, with 4000 points instead of 1.8 million (plotting
    a 30-minute session took 70 s of the CPU, the rest of its replay 6 s). Runs that are
    all NaN stay NaN (the line breaks there, as it did)."""
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = y.size
    if n <= 4 * buckets:
        return t, y
    k = n // buckets
    m = n // k
    runs = y[: m * k].reshape(m, k)
    nan = np.isnan(runs)
    lo = np.where(nan, np.inf, runs).argmin(axis=1)
    hi = np.where(nan, -np.inf, runs).argmax(axis=1)
    start = np.arange(m) * k
    idx = np.empty(2 * m, dtype=np.intp)
    idx[0::2] = start + np.minimum(lo, hi)
    idx[1::2] = start + np.maximum(lo, hi)
    idx = np.concatenate((idx, np.arange(m * k, n)))
    return t[idx], y[idx]


def session_plots(
    columns: Mapping[str, Any], report: Mapping[str, Any], out_dir: Path
) -> list[Path]:
    """PNG plots of a session: joint angles vs reference, tracking error per stride, foot
    forces with the detected gait events, device and patient torques."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    t = np.asarray(columns["t_s"], dtype=np.float64)
    joints = [k[len("q_rad.") :] for k in columns if k.startswith("q_rad.")]
    paths: list[Path] = []
    meta = {"Software": None}

    if joints:
        fig, axes = plt.subplots(len(joints), 1, figsize=(9, 1.6 * len(joints) + 1), sharex=True)
        axes_list = np.atleast_1d(axes)
        from therapy.metrics import LINEAR_JOINT_SUFFIX

        # a sliding joint (metres under the q_rad name) in mm, as its report figures
        linear = set((report.get("args") or {}).get("linear_joints") or ())
        linear |= {j for j in joints if j.endswith(LINEAR_JOINT_SUFFIX)}
        for ax, j in zip(axes_list, joints, strict=True):
            scale, unit = (1000.0, "mm") if j in linear else (180.0 / np.pi, "deg")
            ax.plot(*envelope(t, scale * columns[f"q_rad.{j}"]), lw=0.8, label="measured")
            if f"q_ref_rad.{j}" in columns:
                ref = envelope(t, scale * columns[f"q_ref_rad.{j}"])
                ax.plot(*ref, lw=0.8, ls="--", label="ref")
            ax.set_ylabel(f"{j}\n({unit})", fontsize=7)
        axes_list[0].legend(fontsize=7, loc="upper right")
        axes_list[-1].set_xlabel("t (s)")
        fig.tight_layout()
        paths.append(out_dir / "joints.png")
        fig.savefig(paths[-1], dpi=90, metadata=meta)
        plt.close(fig)

    rows = report.get("strides") or []
    if rows and joints:
        fig, ax = plt.subplots(figsize=(9, 4))
        drawn = 0
        for j in joints:
            pts = [
                (r["t_start_s"], r[f"{j}.tracking_rms_deg"])
                for r in rows
                if r.get(f"{j}.tracking_rms_deg") is not None
            ]
            if pts:
                ax.plot(*zip(*pts, strict=True), marker=".", lw=0.8, label=j)
                drawn += 1
        ax.set_xlabel("stride start (s)")
        ax.set_ylabel("tracking RMS per stride (deg)")
        if drawn:
            ax.legend(fontsize=6, ncol=2)
        fig.tight_layout()
        paths.append(out_dir / "tracking_per_stride.png")
        fig.savefig(paths[-1], dpi=90, metadata=meta)
        plt.close(fig)

    if "grf_n.left" in columns and "grf_n.right" in columns:
        fig, ax = plt.subplots(figsize=(9, 3.5))
        gait = report.get("gait") or {}
        for side, color in (("left", "tab:blue"), ("right", "tab:red")):
            grf = envelope(t, columns[f"grf_n.{side}"])
            ax.plot(*grf, lw=0.7, color=color, label=f"{side} GRF")
            strikes = gait.get(f"heel_strike_s_{side}") or []
            if strikes:  # one collection, not one artist per stride
                ax.vlines(strikes, 0, 1, transform=ax.get_xaxis_transform(), colors=color,
                          lw=0.4, alpha=0.5)  # fmt: skip
        ax.set_xlabel("t (s)")
        ax.set_ylabel("vertical force (N)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        paths.append(out_dir / "plantar.png")
        fig.savefig(paths[-1], dpi=90, metadata=meta)
        plt.close(fig)

    if joints and any(f"tau_device_nm.{j}" in columns for j in joints):
        fig, ax = plt.subplots(figsize=(9, 4))
        for j in joints:
            if f"tau_device_nm.{j}" in columns:
                tau = envelope(t, columns[f"tau_device_nm.{j}"])
                ax.plot(*tau, lw=0.6, label=f"device {j}")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("device torque (N·m)")
        ax.legend(fontsize=6, ncol=2)
        fig.tight_layout()
        paths.append(out_dir / "torques.png")
        fig.savefig(paths[-1], dpi=90, metadata=meta)
        plt.close(fig)
    return paths


# ---------------------------------------------------------------------------------------------
# timeline
# ---------------------------------------------------------------------------------------------
def timeline(columns: Mapping[str, Any], report: Mapping[str, Any]) -> list[dict[str, Any]]:
    """What happened, in time order: mode changes, faults, the e-stop and the stop."""
    from therapy.metrics import default_code_names, name_codes

    t = np.asarray(columns["t_s"], dtype=np.float64)
    events: list[dict[str, Any]] = []
    if "mode" in columns and t.size:
        modes, _ = default_code_names()
        mode = name_codes(np.asarray(columns["mode"]), modes)
        change = np.flatnonzero(mode[1:] != mode[:-1]) + 1
        for i in np.concatenate(([0], change)):
            events.append({"t_s": float(t[i]), "event": "mode", "detail": str(mode[i])})
    for ev in (report.get("faults") or {}).get("events", []):
        events.append({"t_s": ev["t_s"], "event": "fault", "detail": ev["code"]})
    estop = report.get("estop")
    if estop and estop.get("requested_at_s") is not None:
        events.append({"t_s": estop["requested_at_s"], "event": "estop", "detail": "requested"})
        if estop.get("stop_time_s") is not None:
            t_stop = estop["requested_at_s"] + estop["stop_time_s"]
            events.append({"t_s": t_stop, "event": "estop", "detail": "at rest"})
    if t.size:
        events.append({"t_s": float(t[-1]), "event": "end", "detail": f"{t.size} samples"})
    order = {"mode": 0, "estop": 1, "fault": 2, "end": 3}
    events.sort(key=lambda e: (e["t_s"], order[e["event"]]))
    return events


# ---------------------------------------------------------------------------------------------
# playback clock (viewer)
# ---------------------------------------------------------------------------------------------
class PlaybackClock:
    """Session time played at ``speed`` × real time, with pause and seek (wall clock in)."""

    def __init__(self, t_start_s: float, t_end_s: float, speed: float = 1.0) -> None:
        if not (math.isfinite(speed) and 0.0 < speed <= MAX_SPEED):
            raise ValueError(f"speed must be within 0..{MAX_SPEED:g} (exclusive 0), got {speed}")
        self.t_start_s = t_start_s
        self.t_end_s = t_end_s
        self.speed = speed
        self.playing = True
        self._t = t_start_s
        self._wall: float | None = None

    def now(self, wall_s: float) -> float:
        """Session time at wall-clock time ``wall_s`` (advances only while playing)."""
        if self._wall is not None and self.playing:
            self._t = min(self.t_end_s, self._t + (wall_s - self._wall) * self.speed)
        self._wall = wall_s
        return self._t

    def pause(self, wall_s: float) -> None:
        self.now(wall_s)
        self.playing = False

    def play(self, wall_s: float) -> None:
        self.now(wall_s)
        self.playing = True

    def seek(self, t_s: float, wall_s: float) -> None:
        self.now(wall_s)
        self._t = min(max(t_s, self.t_start_s), self.t_end_s)

    def set_speed(self, speed: float, wall_s: float) -> None:
        if not (math.isfinite(speed) and 0.0 < speed <= MAX_SPEED):
            raise ValueError(f"speed must be within 0..{MAX_SPEED:g} (exclusive 0), got {speed}")
        self.now(wall_s)
        self.speed = speed

    @property
    def finished(self) -> bool:
        return self._t >= self.t_end_s


def play_in_viewer(
    columns: Mapping[str, Any],
    *,
    speed: float,
    height_m: float,
    label: str,
    exit_at_end: bool,
    on_ready: Any = None,
) -> int:
    """Drive the 3D view from the recorded rows; returns the number of frames shown."""
    from backend.services.viewer import SessionViewer

    numeric = [k for k, v in columns.items() if np.asarray(v).dtype.kind in "fiu"]
    values = np.column_stack([np.asarray(columns[k], dtype=np.float64) for k in numeric])
    t = np.asarray(columns["t_s"], dtype=np.float64)
    clock = PlaybackClock(float(t[0]), float(t[-1]), speed)
    viewer = SessionViewer(channels=numeric, height_m=height_m, label=label)
    gui = viewer.server.gui
    with gui.add_folder("Replay"):
        play = gui.add_button("Pause")
        speed_in = gui.add_number("speed ×", initial_value=speed, min=0.01, max=MAX_SPEED)
        slider = gui.add_slider(
            "time (s)", min=float(t[0]), max=float(t[-1]), step=0.01, initial_value=float(t[0])
        )
    seeking = {"from_code": False}

    @play.on_click
    def _toggle(_: Any) -> None:
        wall = time.perf_counter()
        if clock.playing:
            clock.pause(wall)
            play.label = "Play"
        else:
            clock.play(wall)
            play.label = "Pause"

    @speed_in.on_update
    def _speed(_: Any) -> None:
        try:
            clock.set_speed(float(speed_in.value), time.perf_counter())
        except ValueError:
            speed_in.value = clock.speed  # type: ignore[misc]  # viser has a setter

    @slider.on_update
    def _seek(_: Any) -> None:
        if not seeking["from_code"]:
            clock.seek(float(slider.value), time.perf_counter())

    typer.echo(f"viewer: http://127.0.0.1:{viewer.port}/  (Ctrl-C to stop)")
    if on_ready is not None:
        on_ready(viewer)
    frames = 0
    try:
        while True:
            now = clock.now(time.perf_counter())
            i = min(int(np.searchsorted(t, now, side="right")) - 1, t.size - 1)
            viewer.update(values[max(i, 0)])
            frames += 1
            seeking["from_code"] = True
            slider.value = round(now, 2)  # type: ignore[misc]  # viser has a setter
            seeking["from_code"] = False
            if clock.finished and exit_at_end:
                break
            time.sleep(1.0 / viewer.fps_hz)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
    return frames


# ---------------------------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------------------------
def replay(
    rec: sims.Recorded,
    *,
    out: Path | None,
    plots: bool = True,
    columns: Mapping[str, Any] | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Recompute a recorded session's report; returns (report, replay summary)."""
    from therapy.metrics import dumps_report, recompute_report, report_differences

    columns = rec.columns() if columns is None else columns
    t0 = time.perf_counter()
    if rec.report is not None:
        report = recompute_report(columns, rec.report)
    else:
        from therapy.metrics import session_report

        report = session_report(columns, meta={"plan": rec.plan} if rec.plan else None)
    compute_s = time.perf_counter() - t0
    # Keys a report's writer added beyond the metrics (e.g. ``run``: how the loop ran) are
    # records of the original run, not recomputable from telemetry: carried over as they are.
    carried = sorted(set(rec.report or {}) - set(report))
    for key in carried:
        assert rec.report is not None
        report[key] = rec.report[key]
    text = dumps_report(report)  # canonical JSON, encoded once (written as it is below)
    differences: list[str] = []
    if rec.report is not None and rec.report_text is not None and text == rec.report_text:
        # the stored file is this text, byte for byte: its parsed report is the same value
        report = rec.report
    else:
        report = json.loads(text)
        # equal JSON values ⇔ no differences (report_differences walks them only to say where)
        if rec.report is not None and rec.report != report:
            differences = report_differences(rec.report, report)
    summary = {
        "source": rec.label,
        "samples": report["samples"],
        "duration_s": report["duration_s"],
        "compute_s": compute_s,
        "stored_report": rec.report is not None,
        "reproduced": rec.report is not None and not differences,
        "carried_keys": carried,
        "timeline": timeline(columns, report),
        "differences": differences,
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(text)
        if plots:
            summary["plots"] = [p.name for p in session_plots(columns, report, out / "plots")]
        (out / "replay.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    return report, summary


def register(app: typer.Typer) -> None:
    @app.command("replay")
    def replay_cmd(
        source: Annotated[
            str, typer.Argument(help="session id (database) or an `exo simulate` output folder")
        ],
        speed: Annotated[
            float, typer.Option(help="playback speed for --viewer (× real time)")
        ] = 1.0,
        viewer: Annotated[bool, typer.Option("--viewer", help="drive the 3D view")] = False,
        out: Annotated[
            Path | None, typer.Option(help="folder for report.json, replay.json, plots")
        ] = None,
        plots: Annotated[bool, typer.Option(help="write PNG plots")] = True,
        exit_at_end: Annotated[
            bool, typer.Option(help="--viewer: quit when the playback reaches the end")
        ] = False,
    ) -> None:
        """Play a recorded session back: recompute every metric, the report and the plots."""
        if not (math.isfinite(speed) and 0.0 < speed <= MAX_SPEED):
            raise _fail(f"--speed must be within 0..{MAX_SPEED:g} (exclusive 0), got {speed:g}")
        if out is not None and out.exists() and not out.is_dir():
            raise _fail(f"--out {out} exists and is not a folder")
        sims.prefer_small_pages()  # gigabytes of columns: no synchronous THP compaction
        sims.reuse_freed_memory()  # and no page faults again for each column-sized temporary
        try:
            rec = sims.load_recorded(source)
            target = out
            if target is None and not viewer:
                base = rec.telemetry_dir if rec.kind == "dir" else Path(".")
                target = base / "replay" if rec.kind == "dir" else Path(f"replay-{source}")
            columns = rec.columns()
            report, summary = replay(rec, out=target, plots=plots, columns=columns)
        except (sims.SourceError, ValueError, OSError) as exc:
            raise _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None
        s = report.get("summary") or {}
        rms, mx = s.get("tracking_rms_deg"), s.get("tracking_max_deg")
        typer.echo(
            f"{summary['source']}: {summary['samples']} samples, {summary['duration_s']:.2f} s "
            f"recomputed in {summary['compute_s']:.3f} s"
            + (f"; tracking RMS {rms:.4f}°, max {mx:.4f}°" if rms is not None else "")
        )
        for ev in summary["timeline"][:12]:
            typer.echo(f"  {ev['t_s']:9.3f} s  {ev['event']:<6} {ev['detail']}")
        if len(summary["timeline"]) > 12:
            typer.echo(f"  ... {len(summary['timeline']) - 12} more events in replay.json")
        if target is not None:
            typer.echo(f"wrote {target}/report.json, replay.json" + (", plots/" if plots else ""))
        if summary["stored_report"]:
            if summary["reproduced"]:
                typer.echo("report reproduced exactly")
            else:
                typer.echo("report DIFFERS from the stored one:", err=True)
                for line in summary["differences"][:10]:
                    typer.echo(f"  {line}", err=True)
        if viewer:
            height = float(((rec.plan or {}).get("patient") or {}).get("height_m", 1.70))
            play_in_viewer(
                columns,
                speed=speed,
                height_m=height,
                label=f"ExoClinic replay: {rec.label}",
                exit_at_end=exit_at_end,
            )
        if summary["stored_report"] and not summary["reproduced"]:
            raise typer.Exit(1)


__all__: Sequence[str] = (
    "PlaybackClock",
    "envelope",
    "play_in_viewer",
    "register",
    "replay",
    "session_plots",
    "timeline",
)
