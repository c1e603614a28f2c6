"""The session engine: the one way a session runs, whoever runs it.

    plan (`therapy.plan.SessionPlan`) ──compile_session──▶ SessionEngine(kernel, device)
        start() · step(lateness_s) / step_many(rows, lateness_s)
        pause() · resume() · stop() · estop() · set_parameters({...}) · pop_events()

`compile_session` builds what the plan compiles to (`therapy.loop.build_kernel`: the mode,
controller, supervisor, reference tables and buffers, planned and warmed before the first
tick). `SessionEngine` owns that kernel and the device and steps them: one tick at a time for
the session worker, which paces it (`backend.services.runner`: the only pacer), or as many as
it can at once for headless runs (`run_headless`: ``exo simulate``, ``exo resimulate``, ``exo
batch``, the simulations API). Commands apply between two ticks; a fault is the supervisor's
and ends the session with the device safe.

Where the device offers a compiled stretch of ticks (`therapy.device.CompiledTickProvider`:
the simulator), the engine uses it for the ticks it covers; every other tick runs
`therapy.loop.control_tick`. The two are held equal by tests.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from therapy.commands import COMMANDS
from therapy.control import device_model
from therapy.device import (
    BeltDevice,
    CompiledTickProvider,
    ExoDevice,
    FastTicks,
    FaultEvent,
)
from therapy.loop import ControlKernel, SessionModel, compile_model, control_tick, kernel_from_model
from therapy.modes import mode_parameters
from therapy.plan import SessionPlan
from therapy.safety import SupervisorState
from therapy.telemetry import FAULT_NAMES, MODE_NAMES, Telemetry

FloatArray = NDArray[np.float64]
#: (kind, t_s, data) of what happened in a session: fault, device_fault, auto_stop, mode_change.
Event = tuple[str, float | None, dict[str, Any]]


def compile_session(
    plan: SessionPlan,
    device: ExoDevice,
    *,
    profile: Any = None,
    check_feasibility: bool = True,
    compiled: bool = True,
) -> SessionEngine:
    """The engine of ``plan`` on ``device`` (its joint names, its profile unless given):
    `compile_model`, then `SessionEngine.from_model`. ``check_feasibility``: refuse
    (`therapy.feasibility.InfeasiblePlanError`, a ValueError) a plan whose reference the
    device cannot follow without a fault; off only in tests of the faults themselves.
    ``compiled``: use the device's compiled ticks where it has them."""
    if profile is None:
        from therapy.devices import load_device

        profile = load_device(plan.device)
    act = tuple(device.actuated_joint_names)
    model = device_model(
        profile, dict(plan.patient), friction=plan.friction, actuated_joint_names=act
    )
    session_model = compile_model(
        plan,
        profile,
        joint_names=device.joint_names,
        actuated_joint_names=act,
        check_feasibility=check_feasibility,
        model=model,
    )
    kernel = kernel_from_model(session_model, model=model)
    return SessionEngine(kernel, device, compiled=compiled)


def connect_device(kernel: ControlKernel, device: object) -> None:
    """The device's own motion follows the session's: a supervisor stop (category 1 or 0,
    fault or command) brakes a treadmill belt on the joints' deceleration ramp, and pause /
    resume move the belt with the playback clock, so a stance foot stays on the belt."""
    if isinstance(device, BeltDevice):
        stop_belt = device.stop_belt

        def stop_with_the_joints(_stop_time_s: float) -> None:
            # same quintic, same time as the legs' ramp: the stance foot stops with them (a
            # belt braking over the whole stop time drags the held stance leg)
            stop_belt(kernel.supervisor.config.decel_time_s)

        kernel.stop_listeners.append(stop_with_the_joints)
        kernel.rate_listeners.append(device.set_belt_rate)


class SessionEngine:
    """One session's kernel on one device, stepped by its caller.

    ``step(lateness_s)`` = read → control → command → advance, returning the tick's telemetry
    row (a view, overwritten by the next step); ``step_many`` runs up to ``len(rows)`` ticks
    into the caller's rows. ``lateness_s`` is what the supervisor's watchdog judges (how late
    the tick started). Commands (`pause`, `resume`, `stop`, `estop`, `set_parameters`) apply
    between two steps; `pop_events` hands out what happened since the last call.
    """

    #: every telemetry column is numeric (``mode`` / ``fault`` as codes: `label` names them)
    string_columns: tuple[str, ...] = ()

    def __init__(self, kernel: ControlKernel, device: ExoDevice, *, compiled: bool = True):
        self.kernel = kernel
        #: what the plan compiled to (None for a kernel built by hand)
        self.model: SessionModel | None = kernel.session_model
        self.device = device
        self.plan: SessionPlan = kernel.spec
        self.columns: tuple[str, ...] = tuple(kernel.columns)
        self.dt_s = kernel.dt_s
        connect_device(kernel, device)
        kernel.warm_up()  # plan from a nominal pose, tables, first calls: before the clock
        # unknown values (the reference of an undriven joint …) stay NaN, as CONTRACTS.md has it
        self.row: FloatArray = np.full(len(self.columns), np.nan)
        self._row_2d = self.row.reshape(1, -1)
        self.fast: FastTicks | None = None
        if compiled and isinstance(device, CompiledTickProvider):
            self.fast = device.compiled_ticks(kernel)
        self.finished = False
        self.outcome = "completed"
        self._t_s = 0.0
        self._n_sv_events = 0
        self._n_dev_events = 0
        self._n_modes = len(kernel.mode_changes)
        self._n_auto_stops = 0

    @classmethod
    def from_model(
        cls, model: SessionModel, device: ExoDevice, *, compiled: bool = True
    ) -> SessionEngine:
        """A new engine of a compiled `SessionModel` on ``device`` (whose joints must be the
        model's): its own kernel, the model's checks and tables of settings shared."""
        if (
            tuple(device.joint_names) != model.joint_names
            or tuple(device.actuated_joint_names) != model.actuated_joint_names
        ):
            raise ValueError(
                f"device joints {tuple(device.joint_names)} differ from the model's"
                f" {model.joint_names}"
            )
        return cls(kernel_from_model(model), device, compiled=compiled)

    # ---------------------------------------------------------------- stepping

    def start(self) -> None:
        """Start the device and plan from its measured pose (so that tick 0 does not)."""
        self.device.start()
        self.prepare()

    def prepare(self) -> None:
        """The device is started, the clock not yet: plan from the measured pose now."""
        self.kernel.plan(self.device.read())

    def step(self, lateness_s: float = 0.0) -> FloatArray:
        """One tick; its telemetry row (a view, overwritten by the next step)."""
        fast = self.fast
        if fast is not None and fast.run_one(self._row_2d, lateness_s):
            self._t_s = float(self.row[0])
            return self.row
        return self._python_tick(lateness_s, self.row)

    def _python_tick(self, lateness_s: float, row: FloatArray) -> FloatArray:
        device = self.device
        state = device.read()
        self._t_s = state.t_s
        cmd, info = control_tick(self.kernel, state, lateness_s, row)
        device.command(cmd)
        device.advance()
        if info.finished:
            self.finished = True
            self.outcome = info.status
            if info.status == "estopped":
                device.estop()
        return row

    def step_many(self, rows: FloatArray, lateness_s: FloatArray) -> int:
        """Up to ``len(rows)`` ticks, each writing its row (``lateness_s`` per tick): the same
        ticks as as many `step` calls. A column no tick writes (the reference of an undriven
        joint) keeps what ``rows`` held: give NaN rows, as a fresh `Telemetry` block is.
        Returns how many ran (≥ 1 unless finished)."""
        if self.finished or not len(rows):
            return 0
        fast = self.fast
        if fast is not None:
            done = fast.run(rows, lateness_s)
            if done:
                self._t_s = float(rows[done - 1, 0])
                self.row[:] = rows[done - 1]
                return done
            self.row[:] = self._python_tick(float(lateness_s[0]), rows[0])
            return 1
        # no compiled ticks: the Python tick row after row, into the caller's rows
        tick = self._python_tick
        for i in range(len(rows)):
            tick(float(lateness_s[i]), rows[i])
            if self.finished:
                self.row[:] = rows[i]
                return i + 1
        self.row[:] = rows[-1]
        return len(rows)

    @property
    def t_s(self) -> float:
        """Device time of the last tick, s."""
        return self._t_s

    @property
    def ticks_compiled(self) -> int:
        """How many ticks ran compiled so far."""
        return self.fast.ticks_compiled if self.fast is not None else 0

    def stop_cause(self) -> dict[str, Any] | None:
        """Why the supervisor left RUNNING (None while it runs): ``cause`` ``fault`` (a limit,
        the watchdog, a device fault), ``estop`` (an emergency stop, asked for or planned) or
        ``stop`` (the therapist's ordinary stop), with the fault's ``code``, ``message``,
        ``joint``, ``value``, ``limit`` and ``t_s``."""
        sv = self.kernel.supervisor
        if sv.state == SupervisorState.RUNNING:
            return None
        if sv.fault_code == 0:
            return {"cause": "stop"}
        code = FAULT_NAMES.get(sv.fault_code, "fault")
        ev = next((e for e in reversed(sv.events) if e.code == code), None)
        out: dict[str, Any] = {"cause": "estop" if code == "estop" else "fault", "code": code}
        if ev is not None:
            out.update(fault_data(ev))
            out["t_s"] = ev.t_s
        return out

    @property
    def safety_stopped(self) -> bool:
        """The supervisor has left RUNNING (a fault, an e-stop, a stop): nothing resumes it."""
        return bool(self.kernel.supervisor.state != SupervisorState.RUNNING)

    # ---------------------------------------------------------------- commands

    def _command(self, command: str, **args: Any) -> None:
        self.kernel.apply_command(command, self._t_s, args)

    def pause(self) -> None:
        self._command("pause")

    def resume(self) -> None:
        self._command("resume")

    def stop(self) -> None:
        """The therapist's stop: the trajectory's own slow-down, then the session ends."""
        self._command("stop")

    def estop(self, category: int | None = None) -> None:
        """Emergency stop: category 1 (default, the plan's ``estop_category``) decelerates
        on the joints' ramp and holds; category 0 takes torque off at once."""
        cat = int(self.plan.parameters.get("estop_category", 1)) if category is None else category
        self._command("estop", category=cat)
        if cat == 0:  # torque off in this call, not at the next tick
            self.device.estop()

    def set_parameters(self, parameters: Mapping[str, Any]) -> None:
        """Live parameter change, all valid or none applied (ValueError naming the field); a
        ``"mode"`` key switches mode first (crossfaded), as when a therapist lowers guidance
        in a passive session (→ active-assist)."""
        params = dict(parameters)
        mode = params.pop("mode", None)
        target = self.kernel.mode_name if mode is None else str(mode)
        mode_parameters(target, params)
        if target != self.kernel.mode_name:
            self._command("mode", name=target)
        if params:
            self._command("set", **params)

    def command(self, kind: str, parameters: Mapping[str, Any] | None = None) -> None:
        """A command by name (`COMMANDS`): what a schedule of recorded commands replays."""
        if kind == "set_parameters":
            self.set_parameters(dict(parameters or {}))
        elif kind == "pause":
            self.pause()
        elif kind == "resume":
            self.resume()
        elif kind == "stop":
            self.stop()
        elif kind == "estop":
            self.estop()
        else:
            raise ValueError(f"unknown command {kind!r}; known: {', '.join(COMMANDS)}")

    # ---------------------------------------------------------------- what happened

    def pop_events(self) -> list[Event]:
        """Faults (supervisor, device), the engine's own stops and mode changes since the
        last call, in that order."""
        k = self.kernel
        out: list[Event] = []
        sv_events = k.supervisor.events
        while self._n_sv_events < len(sv_events):
            ev = sv_events[self._n_sv_events]
            out.append(("fault", ev.t_s, fault_data(ev)))
            self._n_sv_events += 1
        while self._n_dev_events < len(k.events):
            ev = k.events[self._n_dev_events]
            out.append(("device_fault", ev.t_s, fault_data(ev)))
            self._n_dev_events += 1
        while self._n_auto_stops < len(k.auto_stops):
            t_s, reason = k.auto_stops[self._n_auto_stops]
            # not a command: a re-simulation's engine makes the same stop by itself
            out.append(("auto_stop", t_s, {"reason": reason}))
            self._n_auto_stops += 1
        while self._n_modes < len(k.mode_changes):
            t_s, name = k.mode_changes[self._n_modes]
            out.append(("mode_change", t_s, {"mode": name}))
            self._n_modes += 1
        return out

    def faults(self) -> list[FaultEvent]:
        """Every fault so far: the device's, then the supervisor's."""
        return [*self.kernel.events, *self.kernel.supervisor.events]

    @staticmethod
    def label(column: str, value: Any) -> str:
        """The name of a ``mode`` / ``fault`` code (the value itself for other columns)."""
        names = {"mode": MODE_NAMES, "fault": FAULT_NAMES}.get(column)
        if names is None:
            return str(value)
        try:
            return str(names.get(int(value), value))
        except (TypeError, ValueError):
            return str(value)

    def close(self) -> None:
        self.device.close()


def fault_data(ev: FaultEvent) -> dict[str, Any]:
    """A fault as an event's data."""
    return {k: getattr(ev, k, None) for k in ("code", "message", "joint", "value", "limit")}


# ------------------------------------------------------------------------------------------
# Headless runs
# ------------------------------------------------------------------------------------------


class ScheduledCommand(Protocol):
    """A command to apply before tick ``tick`` (a recorded session's, replayed)."""

    @property
    def tick(self) -> int: ...

    @property
    def kind(self) -> str: ...

    @property
    def parameters(self) -> Mapping[str, Any]: ...


@dataclass
class HeadlessRun:
    """What `run_headless` gives back."""

    status: str
    ticks: int
    duration_s: float
    wall_s: float
    telemetry: Telemetry
    events: list[FaultEvent]
    estop_requested_at_s: float | None
    mode_changes: list[tuple[float, str]]
    ticks_compiled: int = 0
    #: per scheduled command: (the command, None if applied, else why not)
    command_outcomes: list[tuple[Any, str | None]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """The run's figures as a report's ``run`` section. A headless run keeps no schedule:
        its lateness figures are zero by construction."""
        return {
            "status": self.status,
            "ticks": self.ticks,
            "duration_s": self.duration_s,
            "wall_s": self.wall_s,
            "real_time_factor": self.duration_s / self.wall_s if self.wall_s > 0 else None,
            "lateness_p99_s": 0.0,
            "lateness_max_s": 0.0,
            "overruns": 0,
            "missed_ticks": 0,
            "estop_requested_at_s": self.estop_requested_at_s,
            "faults": [asdict(e) for e in self.events],
            "mode_changes": [list(m) for m in self.mode_changes],
        }


def run_headless(
    engine: SessionEngine,
    *,
    commands: Sequence[ScheduledCommand] = (),
    lateness_s: FloatArray | None = None,
    recorded_lateness_s: FloatArray | None = None,
    on_rows: Callable[[FloatArray], None] | None = None,
    chunk_rows: int | None = None,
    max_ticks: int | None = None,
) -> HeadlessRun:
    """Run a session to its end as fast as it goes: the engine's ticks, many at a time.

    ``commands`` apply before their tick, as the worker applies a therapist's command; the
    outcome of each is in `HeadlessRun.command_outcomes`. ``lateness_s[k]`` is what the
    supervisor's watchdog judges at tick k (a recorded session's, to re-run it as it ran;
    zero beyond it); ``recorded_lateness_s`` goes into the telemetry's ``lateness_s`` column
    instead, as the worker records it. ``on_rows`` gets each stretch of rows as written
    (``chunk_rows`` bounds a stretch, for progress). The device is started and closed here.
    """
    k = engine.kernel
    limit = max_ticks if max_ticks is not None else engine.plan.tick_limit
    late = np.zeros(0) if lateness_s is None else np.asarray(lateness_s, dtype=np.float64)
    sched = (
        np.zeros(0)
        if recorded_lateness_s is None
        else np.asarray(recorded_lateness_s, dtype=np.float64)
    )
    lat_col = engine.columns.index("lateness_s") if "lateness_s" in engine.columns else None
    todo = sorted(commands, key=lambda c: c.tick)
    outcomes: list[tuple[Any, str | None]] = []
    tel = Telemetry(engine.columns, block_rows=2048)
    zeros = np.zeros(tel.block_rows)
    t_wall0 = time.perf_counter()
    ticks = 0
    engine.start()
    try:
        while not engine.finished and ticks < limit:
            while todo and todo[0].tick <= ticks:
                cmd = todo.pop(0)
                try:
                    engine.command(cmd.kind, cmd.parameters)
                    outcomes.append((cmd, None))
                except ValueError as exc:
                    outcomes.append((cmd, str(exc).splitlines()[0] if str(exc) else "ValueError"))
            # up to the next command (or the end of the given lateness): many ticks at once
            n = limit - ticks
            if todo:
                n = min(n, todo[0].tick - ticks)
            if ticks < late.size:
                n = min(n, late.size - ticks)
            if chunk_rows is not None:
                n = min(n, chunk_rows)
            rows = tel.reserve(max(n, 1))
            lat = late[ticks : ticks + rows.shape[0]] if ticks < late.size else zeros
            if lat.shape[0] < rows.shape[0]:
                rows = rows[: lat.shape[0]]
            done = engine.step_many(rows, lat[: rows.shape[0]])
            if done == 0:
                break
            if lat_col is not None and ticks < sched.size:
                m = min(done, sched.size - ticks)
                rows[:m, lat_col] = sched[ticks : ticks + m]
            tel.commit(done)
            ticks += done
            if on_rows is not None:
                on_rows(rows[:done])
    except BaseException:
        engine.device.estop()
        raise
    finally:
        if k.supervisor.state == SupervisorState.TORQUE_OFF:
            engine.device.estop()
        engine.close()
    outcomes += [(c, "after the end of the session") for c in todo]
    return HeadlessRun(
        status=engine.outcome if engine.finished else "completed",
        ticks=ticks,
        duration_s=ticks * engine.dt_s,
        wall_s=time.perf_counter() - t_wall0,
        telemetry=tel,
        events=engine.faults(),
        estop_requested_at_s=k.estop_requested_at_s,
        mode_changes=list(k.mode_changes),
        ticks_compiled=engine.ticks_compiled,
        command_outcomes=outcomes,
    )
