"""The control kernel and the pure tick: what one session's control is, tick by tick.

- `build_kernel(plan, profile)`: compiles a `therapy.plan.SessionPlan` on a device profile
  into a `ControlKernel`: everything one tick needs, allocated once (mode, controller,
  supervisor, trajectory, reference tables, buffers).
- `control_tick(kernel, state, lateness_s, row)`: device state in → torque command out, one
  telemetry row written; no I/O, no sleeping, no allocation of arrays per tick beyond numpy
  temporaries inside the model.

Sessions are driven through `therapy.engine.SessionEngine`, which owns a kernel and a device;
nothing else calls `control_tick`. Telemetry columns are those of docs/CONTRACTS.md
(`therapy.telemetry.telemetry_columns`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from therapy.control import (
    CONTROLLERS,
    ControlState,
    DynamicsModel,
    Reference,
    device_model,
    make_controller,
)
from therapy.control.model import DecimatedModel, DeviceModel
from therapy.device import FOOT_NAMES, TAXEL_NAMES, DeviceState, FaultEvent
from therapy.modes import (
    MODES,
    ActiveAssistMode,
    ActiveMode,
    ActiveResistMode,
    MirrorMode,
    Mode,
    ModeCrossfade,
    PassiveMode,
    Transparency,
    mirror_pairs,
    mode_parameters,
)
from therapy.plan import DEFAULT_CONTROLLER, GAIN_ALIASES, MAX_PAUSED_S, SessionPlan
from therapy.reference import session_trajectory
from therapy.safety import SafetyConfig, SafetySupervisor, SupervisorState
from therapy.telemetry import MODE_CODES, telemetry_columns
from therapy.trajectories import Blended, PlaybackClock

FloatArray = NDArray[np.float64]

# --------------------------------------------------------------------------------------------
# The kernel and the pure tick
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KernelArrays:
    """The kernel's telemetry layout and buffers, as a compiled tick reads and writes them:
    the same objects `control_tick` uses (written in place, never rebound)."""

    #: the measured state laid out [q_act, q̇_act, q_undriven, q̇_undriven], and where device
    #: joint i's q and q̇ go in it
    w_flat: FloatArray
    slot_q: NDArray[np.intp]
    slot_qd: NDArray[np.intp]
    #: the current block of references: (block_ticks, 3 [q, q̇, q̈], n_act)
    block: FloatArray
    block_ticks: int
    #: telemetry column indices
    c_w: NDArray[np.intp]  # q and q̇ of every device joint, in the order of w_flat
    c_ref: NDArray[np.intp]  # (2, n_act): q_ref, q̇_ref
    c_tau: NDArray[np.intp]  # device torque of the actuated joints
    c_tau_undriven: NDArray[np.intp]  # device torque of the undriven joints (0)
    c_tau_pi: NDArray[np.intp]  # (2, n_dev): patient torque, interaction torque
    c_plantar: NDArray[np.intp]  # (feet · taxels,)
    c_grf: NDArray[np.intp]
    c_cop: NDArray[np.intp]  # (feet · [x, y],)
    i_harness: int
    i_guidance: int


@dataclass
class TickInfo:
    """What the runner needs to know after a tick."""

    finished: bool = False
    status: str = "running"  # running | completed | stopped | estopped


class ControlKernel:
    """Preallocated state of one session's control: call `control_tick` once per period."""

    def __init__(
        self,
        spec: SessionPlan,
        *,
        joint_names: Sequence[str],
        actuated_joint_names: Sequence[str],
        mode: Mode,
        supervisor: SafetySupervisor,
        trajectory_factory: Callable[[FloatArray, FloatArray], Blended],
        model: DynamicsModel | None = None,
        set_model_state: Callable[[FloatArray, FloatArray], None] | None = None,
        mode_factory: Callable[[str], Mode] | None = None,
        hold_after_stop_s: float = 3.0,
        trajectory_restartable: bool = False,
    ) -> None:
        """``trajectory_restartable``: the factory's trajectory depends on the start pose only
        through its blend-in (a periodic gait), so the one planned by `warm_up` from a nominal
        pose is restarted from the measured pose at the first tick instead of rebuilt."""
        self.spec = spec
        #: what the plan compiled to (set by `kernel_from_model`)
        self.session_model: SessionModel | None = None
        self.dt_s = spec.dt_s
        self.joint_names = tuple(joint_names)
        self.actuated_joint_names = tuple(actuated_joint_names)
        n_dev, n_act = len(self.joint_names), len(self.actuated_joint_names)
        pos = {nm: i for i, nm in enumerate(self.joint_names)}
        self.act_idx = np.array([pos[a] for a in self.actuated_joint_names], dtype=np.intp)
        acted = set(self.act_idx.tolist())
        undriven = [i for i in range(n_dev) if i not in acted]
        self.has_undriven_joints = n_dev > n_act
        # the measured state laid out flat [q_act, q̇_act, q_undriven, q̇_undriven]: filled by two
        # scatters per tick (one fancy assignment each, no gathered temporary); the controllers
        # see its first 2·n_act entries as one contiguous (2, n_act) block (a ufunc on it costs
        # less than on a strided view), the supervisor checks the whole of it in one go
        n_und = n_dev - n_act
        slot_q = np.empty(n_dev, dtype=np.intp)  # where device joint i's q goes
        slot_q[self.act_idx] = np.arange(n_act)
        slot_q[undriven] = 2 * n_act + np.arange(n_und)
        slot_qd = slot_q + n_act
        slot_qd[undriven] = 2 * n_act + n_und + np.arange(n_und)
        self._slot_q, self._slot_qd = slot_q, slot_qd
        self._w_flat = np.zeros(2 * n_dev)
        self.mode = mode
        self.mode_name = spec.mode
        self._crossfade: ModeCrossfade | None = None
        self._mode_factory = mode_factory
        self.supervisor = supervisor
        self.model = model
        self._set_model_state = set_model_state
        self._trajectory_factory = trajectory_factory
        self.trajectory: Blended | None = None
        self.clock = PlaybackClock()
        self.state = ControlState.on(self._w_flat[: 2 * n_act].reshape(2, n_act))
        self.ref = Reference.zeros(n_act)
        self.columns = telemetry_columns(self.joint_names)
        self.hold_after_stop_s = hold_after_stop_s
        #: the session's parameters as they are now (the plan's, then live changes)
        self.parameters: dict[str, Any] = dict(spec.parameters)
        self.estop_at_s: float | None = spec.parameters.get("estop_at_s")
        self.estop_category = int(spec.parameters.get("estop_category", 1))
        self.estop_requested_at_s: float | None = None
        self.stop_requested = False
        self.paused = False
        self.auto_stops: list[tuple[float, str]] = []  # (t_s, reason): stops the kernel made
        self.tick_index = 0
        self._stride = 0
        self._n_faults_seen = 0
        self.events: list[FaultEvent] = []
        self.mode_changes: list[tuple[float, str]] = [(0.0, spec.mode)]
        self._mode_code = MODE_CODES[spec.mode]
        # record layout: column indices into one row (rows start as NaN: references of
        # undriven joints and unknown torques stay NaN)
        c = {name: i for i, name in enumerate(self.columns)}

        def cols(group: str, joints: Sequence[str]) -> NDArray[np.intp]:
            return np.array([c[f"{group}.{j}"] for j in joints], dtype=np.intp)

        def span(group: str) -> slice:
            first = c[f"{group}.{self.joint_names[0]}"]
            return slice(first, first + n_dev)

        def idx(sl: slice) -> NDArray[np.intp]:
            # a fancy assignment into a row costs less than a slice assignment on small rows
            return np.arange(sl.start, sl.stop, dtype=np.intp)

        act = self.actuated_joint_names
        self._c_q, self._c_qd = idx(span("q_rad")), idx(span("qd_rad_s"))
        # the measured state's columns in the order of _w_flat: one assignment
        self._c_w = np.empty(2 * n_dev, dtype=np.intp)
        self._c_w[slot_q] = self._c_q
        self._c_w[slot_qd] = self._c_qd
        self._c_ref = np.stack([cols("q_ref_rad", act), cols("qd_ref_rad_s", act)])
        self._c_tau = cols("tau_device_nm", act)
        self._c_tau_undriven = cols("tau_device_nm", [self.joint_names[i] for i in undriven])
        self._c_tau_p = idx(span("tau_patient_nm"))
        self._c_tau_i = idx(span("tau_interaction_nm"))
        # both groups at once, for the usual interaction torque: the patient's own (one
        # assignment broadcasting tau_patient_nm)
        self._c_tau_pi = np.stack([self._c_tau_p, self._c_tau_i])
        self._c_plantar = np.array(
            [[c[f"plantar_n.{f}.{t}"] for t in TAXEL_NAMES] for f in FOOT_NAMES], dtype=np.intp
        )
        self._c_grf = cols("grf_n", FOOT_NAMES)
        self._c_cop = np.array(
            [[c[f"cop_m.{f}.{ax}"] for ax in ("x", "y")] for f in FOOT_NAMES], dtype=np.intp
        )
        self._i_harness = c["harness_n"]
        self._i_guidance = c["guidance_pct"]
        # the coming references, one block at a time (see _fill_block): rows [q; q̇; q̈] of
        # one (ticks, 3, n) array, one Reference (views) per row, made once
        self.block_ticks = 200
        self._block = np.zeros((self.block_ticks, 3, n_act))
        self._bq, self._bqd, self._bqdd = (self._block[:, j] for j in range(3))
        self._refs = [Reference.on(self._block[i]) for i in range(self.block_ticks)]
        self._bi = self.block_ticks
        self._bclean = False
        # the last reference of a clean block not yet handed to the supervisor: a row of
        # _block, intact until the next fill (which hands it over first)
        self._ref_pending: FloatArray | None = None
        self._one_stride = False  # the whole block lies in one stride (no per-tick lookup)
        self._table: _CycleTable | None = None
        self._trajectory_restartable = trajectory_restartable
        # called once with the stop time when a stop or e-stop begins (e.g. the treadmill
        # belt's brake, `therapy.engine.connect_device`)
        self.stop_listeners: list[Callable[[float], None]] = []
        # called with (rate, ramp_s) when pause / resume / stop move the playback clock's rate
        # (e.g. the treadmill belt's pause, `therapy.engine.connect_device`)
        self.rate_listeners: list[Callable[[float, float], None]] = []
        self._stop_notified = False
        self._warm_trajectory: Blended | None = None
        self._segments: list[_Segment] = []
        self.blocks_from_segments = 0
        self.warm = False
        self.blocks_filled = 0
        self.blocks_from_table = 0

    def flush_reference(self) -> None:
        """Hand the supervisor the last reference of a clean block (`control_tick` defers
        `SafetySupervisor.accept_reference` to just before the supervisor reads it: the next
        block's check, a limited reference, a command)."""
        q_ref = self._ref_pending
        if q_ref is not None:
            self._ref_pending = None
            self.supervisor.accept_reference(q_ref)

    def invalidate_block(self) -> None:
        """Drop the precomputed references (a command changed what comes next)."""
        self._bi = self.block_ticks
        ctrl = self.mode.block_controller
        if ctrl is not None:
            ctrl.drop_block()

    def _fill_block(self, q_act: FloatArray) -> None:
        """Sample the next ``block_ticks`` references (and feed-forward) in one go.

        The controller gets the *discrete* derivatives of the reference samples on the tick
        grid, q̇_k = (q_k − q_{k−1})/dt and q̈_k = (q_{k+1} − 2q_k + q_{k−1})/dt²: exactly what a
        sampled plant integrated with (semi-implicit) Euler must do to land on the next sample,
        so an exact model tracks with zero error instead of an O(dt·q⃛/Kp) lag. They differ
        from the analytic derivatives by O(dt) (≈ 0.05 rad/s in gait). In the steady gait the
        rows come from the cycle table (`warm_up`): references, feed-forward and mass matrix
        are looked up, not computed.
        """
        dt, b = self.dt_s, self.block_ticks
        traj = self.trajectory
        assert traj is not None
        # τ of this tick, the next b, and (approximately) the previous one
        ahead, rates, rdots = self.clock.preview(b, dt)
        tau_now = self.clock.tau_s
        t_ext = np.concatenate(([tau_now - self.clock.rate * dt, tau_now], ahead))
        taus = t_ext[1:]
        q, qd, qdd = self._bq, self._bqd, self._bqdd
        sv = self.supervisor
        ctrl = self.mode.block_controller if self._crossfade is None else None
        table = self._period_table(ctrl, traj, t_ext)
        if table is not None and ctrl is not None:
            idx = np.rint(taus[:b] / dt).astype(np.intp) % table.ref.shape[0]
            self._block[...] = table.ref[idx]
            ctrl.prepare_block(q, qd, qdd, table.ff[idx], mass_matrix=table.mass_at(int(idx[0])))
            self._bclean = sv.check_block(q, qd, qdd, dt, q_act, rows_within_limits=table.clean)
            self.blocks_from_table += 1
        elif (seg := self._segment_for(ctrl, traj, taus[:b])) is not None and ctrl is not None:
            rows = np.rint(taus[:b] / dt).astype(np.intp) - seg.row0
            self._block[...] = seg.ref[rows]
            m0 = seg.masses.get(int(rows[0]) + seg.row0)
            ctrl.prepare_block(q, qd, qdd, seg.ff[rows], mass_matrix=m0)
            self._bclean = sv.check_block(q, qd, qdd, dt, q_act)
            self.blocks_from_segments += 1
        else:
            n = q.shape[1]
            qe = np.empty((b + 2, n))
            traj.sample_block(t_ext, qe, np.empty((b + 2, n)), np.empty((b + 2, n)))
            q[...] = qe[1:-1]
            np.subtract(qe[1:-1], qe[:-2], out=qd)
            qd /= dt
            np.subtract(qe[2:], qe[1:-1], out=qdd)
            qdd -= qe[1:-1]
            qdd += qe[:-2]
            qdd /= dt * dt
            if ctrl is not None:
                ctrl.prepare_block(q, qd, qdd)
            self._bclean = sv.check_block(q, qd, qdd, dt, q_act)
        # strides are monotone in τ: one lookup per block when no stride starts inside it
        self._one_stride = traj.stride_index(float(taus[0])) == traj.stride_index(
            float(taus[b - 1]) + dt
        )
        self._bi = 0
        self.blocks_filled += 1

    def _period_table(self, ctrl: Any, traj: Blended, taus: FloatArray) -> _CycleTable | None:
        """The gait-cycle table, when this block lies on it (steady gait, tick grid)."""
        period = traj.period_s
        dt = self.dt_s
        if ctrl is None or period is None or not self.clock.steady:
            return None
        n_tab = int(round(period / dt))
        if abs(n_tab * dt - period) > 1e-9 or not traj.steady_between(taus[0], taus[-1]):
            return None
        grid = taus / dt
        if np.max(np.abs(grid - np.rint(grid))) > _GRID_TOL_TICKS:
            return None
        tab = self._table
        if tab is None or tab.ctrl is not ctrl or tab.inner is not traj.inner:
            tab = self._table = self._build_table(ctrl, traj.inner, n_tab)
        return tab

    def _build_table(self, ctrl: Any, inner: Any, n_tab: int) -> _CycleTable:
        """One gait cycle of references (discrete derivatives, cyclic), feed-forward and mass
        matrices at the tick grid, computed once (vectorised)."""
        dt = self.dt_s
        t = np.arange(n_tab, dtype=np.float64) * dt
        n = len(self.actuated_joint_names)
        tq = np.zeros((n_tab, n))
        inner.sample_block(t, tq, np.zeros((n_tab, n)), np.zeros((n_tab, n)))
        prev, nxt = np.roll(tq, 1, axis=0), np.roll(tq, -1, axis=0)
        ref = np.empty((n_tab, 3, n))
        ref[:, 0] = tq
        ref[:, 1] = (tq - prev) / dt
        ref[:, 2] = (nxt - 2.0 * tq + prev) / (dt * dt)
        q, qd, qdd = ref[:, 0], ref[:, 1], ref[:, 2]
        ff = np.ascontiguousarray(ctrl.feedforward_block(q, qd, qdd))
        mm = getattr(ctrl, "mass_matrices", None)
        masses = mm(q) if mm is not None and n_tab <= _FULL_MASS_TABLE_ROWS else None
        clean = self.supervisor.references_within_limits(q, qd, qdd, dt, cyclic=True)
        return _CycleTable(ctrl, inner, ref, ff, masses, clean, ctrl.model)

    def warm_up(self) -> None:
        """Do now what the first ticks would otherwise do (call before ``device.start()``):
        plan the trajectory from a nominal pose (the standing pose, inside the range), build
        the gait-cycle table, evaluate every model once. Idempotent.

        Only a plan that depends on the start pose through its blend-in alone (a gait) is made
        here, and the first tick restarts it from the measured pose (`Blended.restarted_from`);
        other plans are made at the first tick (they are cheap: no table)."""
        if self.warm:
            return
        self.warm = True
        cfg = self.supervisor.config
        q0 = np.clip(np.zeros(len(self.actuated_joint_names)), cfg.rom_lo_rad, cfg.rom_hi_rad)
        z = np.zeros_like(q0)
        ctrl = self.mode.block_controller
        if self.trajectory is None and self._trajectory_restartable:
            traj = self._warm_trajectory = self._trajectory_factory(q0.copy(), z.copy())
            period = traj.period_s
            if ctrl is not None and period is not None:
                n_tab = int(round(period / self.dt_s))
                if abs(n_tab * self.dt_s - period) <= 1e-9:
                    self._table = self._build_table(ctrl, traj.inner, n_tab)
                    self._plan_segments(traj, blend_out_only=True)
        for model in (self.model, getattr(ctrl, "model", None)):
            if model is not None:  # first calls import and cache (numeric code, constants)
                model.gravity_torque(q0)
                model.inverse_dynamics(q0, z, z)
                model.inverse_dynamics(q0[None, :], z[None, :], z[None, :])
                model.mass_matrix(q0)

    def plan(self, state: DeviceState) -> None:
        """Plan the session from the measured pose now (else the first tick does), e.g. right
        after ``device.start()`` and before the clock of a paced loop starts."""
        if self.trajectory is None:
            self.trajectory = self._plan(state.q_rad[self.act_idx], state.qd_rad_s[self.act_idx])

    def _plan(self, q: FloatArray, qd: FloatArray) -> Blended:
        warm, self._warm_trajectory = self._warm_trajectory, None
        # a plain Blended, or a subclass that says how it restarts (overrides restarted_from)
        restart = warm is not None and (
            type(warm) is Blended or "restarted_from" in type(warm).__dict__
        )
        if warm is not None and restart:
            traj = warm.restarted_from(q, qd)
        else:
            traj = self._trajectory_factory(q.copy(), qd.copy())
        ctrl = self.mode.block_controller
        period = traj.period_s
        tab = self._table
        if ctrl is not None and period is not None and (tab is None or tab.inner is not traj.inner):
            n_tab = int(round(period / self.dt_s))  # a new cycle: its table now, not in a tick
            if abs(n_tab * self.dt_s - period) <= 1e-9:
                self._table = self._build_table(ctrl, traj.inner, n_tab)
        self._plan_segments(traj)
        return traj

    def _plan_segments(self, traj: Blended, *, blend_out_only: bool = False) -> None:
        """For a gait with a cycle table: the blend-in and blend-out stretches (the rest of the
        plan that is not on the table) sampled and given their feed-forward now, in one
        vectorised call each, so that no block of the session computes a feed-forward.

        The blend-out does not depend on the start pose: `warm_up` makes it on its plan
        (``blend_out_only``) and the restarted plan keeps it."""
        kept = [s for s in self._segments if s.start_free and self._segment_still_fits(s, traj)]
        self._segments = []
        ctrl = self.mode.block_controller
        table = self._table
        if ctrl is None or table is None or table.ctrl is not ctrl or table.inner is not traj.inner:
            return
        dt, b = self.dt_s, self.block_ticks
        last = int(math.ceil(self.spec.duration_s / dt)) + b + 2
        blend_in_end = min(int(math.ceil(traj.blend_in_s / dt)) + b + 2, last)
        # the plan's own end leaves the cycle table where it blends out, or earlier where it
        # slows down by itself (the belt-adapted gait's stop): plan from there
        steady_end_s = traj.end_s
        stop_s = getattr(traj, "stop_s", None)
        stopping = getattr(traj, "_stopping", None)
        if stop_s is not None and stopping is not None and stopping():
            steady_end_s = min(steady_end_s, float(stop_s))
        start_out = max(int(math.floor(steady_end_s / dt)) - b - 2, blend_in_end)
        spans = [] if blend_out_only else [(0, blend_in_end, False)]
        for seg in kept:
            seg.traj = traj
            self._segments.append(seg)
        if not kept and start_out < last:
            spans.append((start_out, last, True))
        n = len(self.actuated_joint_names)
        for row0, row1, start_free in spans:
            m = row1 - row0
            t = (np.arange(row0 - 1, row1 + 1, dtype=np.float64)) * dt
            qe = np.empty((m + 2, n))
            traj.sample_block(t, qe, np.empty((m + 2, n)), np.empty((m + 2, n)))
            ref = np.empty((m, 3, n))
            ref[:, 0] = qe[1:-1]
            ref[:, 1] = (qe[1:-1] - qe[:-2]) / dt
            ref[:, 2] = (qe[2:] - 2.0 * qe[1:-1] + qe[:-2]) / (dt * dt)
            ff = np.ascontiguousarray(ctrl.feedforward_block(ref[:, 0], ref[:, 1], ref[:, 2]))
            # the mass matrix each block starts with — at the rows where blocks start while
            # the clock stays steady (every block_ticks from 0): one vectorised call now
            # instead of ~1.3 ms in the tick that starts each block (other rows: computed then)
            mm = getattr(ctrl, "mass_matrices", None)
            masses: dict[int, FloatArray] = {}
            starts = np.arange(-(-row0 // b) * b, row1, b)
            if mm is not None and starts.size:
                masses = dict(zip(starts.tolist(), mm(ref[starts - row0, 0]), strict=True))
            self._segments.append(
                _Segment(
                    row0,
                    ref,
                    ff,
                    ctrl,
                    traj,
                    _plan_key(traj),
                    start_free,
                    traj.q_rest.copy(),
                    masses,
                )
            )

    def _segment_still_fits(self, seg: _Segment, traj: Blended) -> bool:
        """A blend-out made on another plan holds for ``traj``: same cycle, end, blends and
        rest pose, and it starts after ``traj``'s blend-in."""
        return (
            seg.traj is not None
            and seg.traj.inner is traj.inner
            and seg.key == _plan_key(traj)
            and np.array_equal(seg.q_rest, traj.q_rest)
            and seg.row0 * self.dt_s >= traj.blend_in_s
        )

    def _segment_for(self, ctrl: Any, traj: Blended, taus: FloatArray) -> _Segment | None:
        """The planned stretch this block lies in (steady clock, tick grid, plan unchanged)."""
        if ctrl is None or not self._segments or not self.clock.steady:
            return None
        grid = taus / self.dt_s
        rows = np.rint(grid)
        if np.max(np.abs(grid - rows)) > _GRID_TOL_TICKS:
            return None
        r0, r1 = int(rows[0]), int(rows[-1])
        for seg in self._segments:
            if seg.row0 <= r0 and r1 < seg.row0 + seg.ref.shape[0]:
                if seg.ctrl is ctrl and seg.traj is traj and seg.key == _plan_key(traj):
                    return seg
                return None
        return None

    # -------------------------------------------------------------- the compiled tick's view

    def fast_path_arrays(self) -> KernelArrays:
        """The layout and buffers a compiled tick works in (`KernelArrays`)."""
        return KernelArrays(
            w_flat=self._w_flat,
            slot_q=self._slot_q,
            slot_qd=self._slot_qd,
            block=self._block,
            block_ticks=self.block_ticks,
            c_w=self._c_w,
            c_ref=self._c_ref,
            c_tau=self._c_tau,
            c_tau_undriven=self._c_tau_undriven,
            c_tau_pi=self._c_tau_pi,
            c_plantar=self._c_plantar.reshape(-1),
            c_grf=self._c_grf,
            c_cop=self._c_cop.reshape(-1),
            i_harness=self._i_harness,
            i_guidance=self._i_guidance,
        )

    @property
    def sets_model_state(self) -> bool:
        """The models read the measured state each tick (joints neither actuated nor coupled)."""
        return self._set_model_state is not None

    @property
    def block_index(self) -> int:
        """The next row of the current reference block (`block_ticks`: none left)."""
        return self._bi

    @property
    def running_mode_code(self) -> int:
        """The telemetry code of the mode while the supervisor runs."""
        return self._mode_code

    def in_steady_block(self) -> bool:
        """The next tick takes a row of a clean, precomputed reference block of the current
        mode (no crossfade, no pause): what a compiled stretch requires of the kernel."""
        return (
            self._crossfade is None
            and self.trajectory is not None
            and self._bclean
            and self._bi < self.block_ticks
            and not self.paused
        )

    def after_fast_ticks(
        self, *, tick_index: int, block_index: int, state_t_s: float, stride_t_s: float
    ) -> None:
        """Take back what a compiled stretch did: the tick count, the block row it reached,
        the last state's time, the trajectory time of its last tick (for the stride)."""
        self.tick_index = tick_index
        self._bi = block_index
        last = self._refs[block_index - 1]
        self.ref = last
        self._ref_pending = last.q_rad
        self.state.t_s = state_t_s
        assert self.trajectory is not None
        self._stride = self.trajectory.stride_index(stride_t_s)

    # -------------------------------------------------------------- commands (runner thread)

    def apply_command(self, cmd: str, t_s: float, args: Mapping[str, Any]) -> None:
        """pause | resume | stop | estop | reset | set (name=value...) | mode (name=...)."""
        sv = self.supervisor
        self.flush_reference()
        self.invalidate_block()
        if cmd == "pause":
            self.paused = True
            self._set_clock_rate(0.0)
        elif cmd == "resume":
            if sv.active:
                self.paused = False
                self._set_clock_rate(1.0)
        elif cmd == "stop":
            self.stop_requested = True
            if self.trajectory is not None and self.mode_name in ("passive", "active-assist"):
                self.trajectory.request_end(self.clock.tau_s)
                self._set_clock_rate(1.0)
            else:
                sv.controlled_stop(t_s, self.state.q_rad, self.state.qd_rad_s)
        elif cmd == "estop":
            cat = int(args.get("category", 1))
            self.estop_requested_at_s = (
                t_s if self.estop_requested_at_s is None else self.estop_requested_at_s
            )
            sv.estop(t_s, self.state.q_rad, self.state.qd_rad_s, category=cat)
        elif cmd == "reset":
            sv.reset(self.state.qd_rad_s)
            self.estop_requested_at_s = None
        elif cmd == "set":
            for name, value in args.items():
                self.set_parameter(name, value)
        elif cmd == "mode":
            self.change_mode(str(args["name"]), t_s)
        else:
            raise ValueError(f"unknown command {cmd!r}")

    def _set_clock_rate(self, rate: float) -> None:
        """Move the playback clock's rate (pause 0, resume 1) and tell `rate_listeners`."""
        self.clock.set_rate(rate)
        for listener in self.rate_listeners:
            listener(rate, self.clock.ramp_s)

    def set_parameter(self, name: str, value: Any) -> None:
        checked = mode_parameters(self.mode_name, {name: value})[name]
        if name == "guidance_pct" and not isinstance(self.mode, ActiveAssistMode):
            raise ValueError("guidance_pct applies to active-assist mode only")
        self.mode.set_parameter(name, checked)
        self.parameters[name] = checked

    def change_mode(self, name: str, t_s: float) -> None:
        if self._mode_factory is None:
            raise ValueError("this session cannot change mode")
        if name not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {name!r}")
        new = self._mode_factory(name)
        new.reset()
        self._crossfade = ModeCrossfade(self.mode, new, 1.0)
        self.mode = new
        self.mode_name = name
        self._mode_code = MODE_CODES[name]
        self.mode_changes.append((t_s, name))

    # -------------------------------------------------------------- status

    @property
    def mode_code(self) -> int:
        sv = self.supervisor
        if sv.state == SupervisorState.RUNNING:
            return self._mode_code
        return MODE_CODES["estop"] if sv.fault_code else MODE_CODES["stopping"]


#: A block's trajectory times may be this far (in ticks) off the tick grid and still take the
#: table's (or a planned segment's) rows: the playback clock sums ``dt`` each tick, and that
#: sum drifts off the grid by ~1e-5 ticks in 10 minutes (2e-4 in 30). 1e-3 ticks is 1 µs of
#: trajectory time, a reference error below 5e-6 rad at gait speeds.
_GRID_TOL_TICKS = 1e-3

#: Up to this many ticks per cycle the table holds every row's mass matrix (10 s at 1 kHz ≈
#: 16 MB on 14 joints); longer cycles compute it per block (cached by row).
_FULL_MASS_TABLE_ROWS = 4096


def _plan_key(traj: Blended) -> tuple[float, float, float]:
    """What a stop command changes in a plan (its end and blends)."""
    return (traj.blend_in_s, traj.end_s, traj.blend_out_s)


@dataclass
class _Segment:
    """A stretch of the plan on the tick grid (rows ``row0``…): references and feed-forward,
    made when the plan is (`ControlKernel._plan_segments`)."""

    row0: int
    ref: FloatArray  # (rows, 3, n)
    ff: FloatArray  # (rows, n)
    ctrl: Any
    traj: Any
    key: tuple[float, float, float]
    start_free: bool  # does not depend on the start pose (a blend-out after the blend-in)
    q_rest: FloatArray
    masses: dict[int, FloatArray] = field(default_factory=dict)  # tick-grid row → M(q_ref)


@dataclass
class _CycleTable:
    """One gait cycle at the tick grid (see `ControlKernel._build_table`)."""

    ctrl: Any
    inner: Any
    ref: FloatArray  # (rows, 3, n): q, q̇, q̈
    ff: FloatArray  # (rows, n)
    masses: FloatArray | None  # (rows, n, n), or None: per block
    clean: bool  # every row and step (cyclic) within the supervisor's limits
    model: Any
    _cache: dict[int, FloatArray] = field(default_factory=dict)

    def mass_at(self, row: int) -> FloatArray:
        if self.masses is not None:
            return self.masses[row]
        m = self._cache.get(row)
        if m is None:
            m = self._cache[row] = np.asarray(self.model.mass_matrix(self.ref[row, 0]))
        return m


def control_tick(
    k: ControlKernel, dev: DeviceState, lateness_s: float, row: FloatArray
) -> tuple[FloatArray, TickInfo]:
    """One control period: state + reference + mode/controller + supervisor → torque, record.

    Returns the torque for the actuated joints (a view of the supervisor's buffer) and whether
    the session is finished. ``row`` (one telemetry row) is filled in place.
    """
    # (attributes are read once into locals: at ~25 µs a tick each lookup saved counts)
    dt = k.dt_s
    t = dev.t_s
    st, sv = k.state, k.supervisor
    q_all, qd_all = dev.q_rad, dev.qd_rad_s
    w = k._w_flat  # st.q_rad, st.qd_rad_s are views of it
    w[k._slot_q] = q_all
    w[k._slot_qd] = qd_all
    st.t_s = t
    if k._set_model_state is not None:
        k._set_model_state(q_all, qd_all)
    traj = k.trajectory
    if traj is None:  # first tick: plan from the patient's current pose
        traj = k.trajectory = k._plan(st.q_rad, st.qd_rad_s)
    if dev.faults:  # a device reports each fault once (edge-triggered)
        for f in dev.faults:
            k.events.append(f)
            if f.code not in _INFO_FAULTS:
                sv.estop(
                    t,
                    st.q_rad,
                    st.qd_rad_s,
                    reason="device_fault",
                    message=f"{f.code}: {f.message}",
                )
    if k.estop_at_s is not None and t >= k.estop_at_s and k.estop_requested_at_s is None:
        k.estop_requested_at_s = t
        sv.estop(t, st.q_rad, st.qd_rad_s, category=k.estop_category)
    if k.has_undriven_joints:  # the whole state must be finite (mirror copies the healthy leg)
        sv.check_state(
            t, st.q_rad, st.qd_rad_s, lateness_s, q_all, qd_all, stacked=w, extra_last=True
        )
    else:
        sv.check_state(t, st.q_rad, st.qd_rad_s, lateness_s, stacked=w, extra_last=True)

    if sv.state != _RUNNING and not k._stop_notified:
        k._stop_notified = True
        for listener in k.stop_listeners:
            listener(float(sv.config.stop_time_s))

    # reference: the next row of the precomputed block
    if k._bi >= k.block_ticks:
        k.flush_reference()  # the block's check reads the last reference
        k._fill_block(st.q_rad)
    i = k._bi
    k._bi = i + 1
    ref = k.ref = k._refs[i]
    clock = k.clock
    tau_s = clock.tau_s  # trajectory time of this tick (advanced after it)
    clock.advance(dt)
    mode = k.mode
    if i == 0 or not k._one_stride:
        stride = traj.stride_index(tau_s)
        if stride != k._stride:
            k._stride = stride
            mode.on_stride(stride)
    if k._bclean and not mode.makes_reference:
        k._ref_pending = ref.q_rad  # within limits (the block's check): accepted when read
    else:
        if mode.makes_reference:
            mode.update_reference(t, q_all, qd_all, ref, dt)
        k.flush_reference()
        sv.limit_reference(t, ref.q_rad, ref.qd_rad_s, ref.qdd_rad_s2, dt, st.q_rad)

    # torque
    cf = k._crossfade
    if cf is not None:
        tau = cf.torque(st, ref, dt)
        if cf.done:
            k._crossfade = None
    else:
        tau = mode.torque(st, ref, dt)
    cmd = sv.filter_torque(t, tau, st.q_rad, st.qd_rad_s, dt)

    # record (column index arrays made once: one assignment per group)
    running = sv.state == _RUNNING
    code = k._mode_code if running else k.mode_code
    # t, tick, lateness, mode, fault: one assignment (less than five item assignments)
    row[0:5] = (t, k.tick_index, lateness_s, code, sv.fault_code)
    row[k._c_w] = w  # q_all and qd_all (the kernel's copies): one assignment
    row[k._c_ref] = ref.q_qd
    row[k._c_tau] = cmd
    if k.has_undriven_joints:
        row[k._c_tau_undriven] = 0.0
    tau_p = dev.tau_patient_nm
    # Interaction torque (patient on device, per joint): a measured one (cuff force sensors)
    # when the device reports it; else, with the exo rigidly bound to the limb (the simulation),
    # everything the patient's muscles apply at a joint passes through the cuffs, so it is the
    # patient's own torque. A device with neither leaves the column NaN (unknown).
    interaction = getattr(dev, "tau_interaction_nm", None)
    if interaction is None and tau_p is not None:
        row[k._c_tau_pi] = tau_p  # both groups, one assignment
    else:
        if tau_p is not None:
            row[k._c_tau_p] = tau_p
        if interaction is not None:
            row[k._c_tau_i] = interaction
    row[k._c_plantar] = dev.plantar_n
    row[k._c_grf] = dev.grf_n
    row[k._c_cop] = dev.cop_m
    row[k._i_harness] = dev.harness_n
    row[k._i_guidance] = mode.guidance_pct if running else 0.0
    k.tick_index += 1

    # finished?
    info = _TICK_RUNNING
    if running:
        if k.stop_requested and tau_s >= traj.duration_s:
            info = _TICK_STOPPED
    elif sv.state == _TORQUE_OFF:
        info = _TICK_ESTOPPED
    else:
        if sv.at_rest_at_s is not None and t - sv.at_rest_at_s >= k.hold_after_stop_s:
            info = _TICK_STOPPED if sv.fault_code == 0 else _TICK_ESTOPPED
        elif (
            sv.stop_requested_at_s is not None
            and t - sv.stop_requested_at_s >= sv.config.stop_time_s + k.hold_after_stop_s
        ):
            # never quite at rest (a tremor, a belt dragging a held stance leg): the stop's
            # time and the hold are all a stopped session runs, not its planned duration
            info = _TICK_STOPPED if sv.fault_code == 0 else _TICK_ESTOPPED
    # the playback clock's lag behind device time is the time spent paused (and slowing)
    paused_s = t - tau_s
    if paused_s > 1e-6 and not info.finished:
        if paused_s >= MAX_PAUSED_S and k.paused and not k.stop_requested:
            k.apply_command("stop", t, {})  # ends on the trajectory's own slow-down
            k.auto_stops.append((t, "pause_limit"))
        end_s = k.spec.duration_s + min(paused_s, MAX_PAUSED_S)
    else:
        end_s = k.spec.duration_s
    if not info.finished and t + dt > end_s + 1e-9:
        if sv.fault_code:
            info = _TICK_ESTOPPED
        else:
            info = _TICK_STOPPED if k.stop_requested else _TICK_COMPLETED
    return cmd, info


_RUNNING = SupervisorState.RUNNING
_TORQUE_OFF = SupervisorState.TORQUE_OFF

#: Device faults that are reported but need no stop (the supervisor already saturates).
_INFO_FAULTS: frozenset[str] = frozenset({"torque_limit"})

_TICK_RUNNING = TickInfo(False, "running")
_TICK_COMPLETED = TickInfo(True, "completed")
_TICK_STOPPED = TickInfo(True, "stopped")
_TICK_ESTOPPED = TickInfo(True, "estopped")


# --------------------------------------------------------------------------------------------
# Building a kernel from a plan and a device profile
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SessionModel:
    """What a plan compiles to on a device's joints, fixed for the whole session: the plan, the
    device profile, the joint layout and telemetry columns, the safety configuration (ranges,
    speed and torque limits, stop times) and each controller's gains. Checked once (the plan's
    feasibility on this device); every kernel built from it (`kernel_from_model`) starts from
    the same model. The state that changes tick by tick is the kernel's."""

    plan: SessionPlan
    profile: Any
    joint_names: tuple[str, ...]
    actuated_joint_names: tuple[str, ...]
    columns: tuple[str, ...]
    safety_config: SafetyConfig
    #: controller name → the gains it runs with (profile's table, plan's overrides, filtered)
    gains: Mapping[str, Mapping[str, Any]]
    #: the per-tick compensation models evaluate every this many ticks
    model_every_ticks: int

    @property
    def dt_s(self) -> float:
        return self.plan.dt_s

    @property
    def affected_side(self) -> str:
        return self.plan.affected_side


def _controller_gains(plan: SessionPlan, profile: Any) -> dict[str, dict[str, Any]]:
    gains_all = getattr(profile, "gains", {}) or {}
    out: dict[str, dict[str, Any]] = {}
    for name in CONTROLLERS:
        gains: dict[str, Any] = {}
        for alias in GAIN_ALIASES.get(name, (name,)):
            if alias in gains_all:
                gains = dict(gains_all[alias])
                break
        if name == "computed_torque":  # compensate the friction the device has (002: < 1°)
            gains.setdefault("friction_compensation", plan.friction)
        gains.update(plan.parameters.get("gains", {}) or {})
        out[name] = _filter_gains(name, gains)
    return out


def compile_model(
    plan: SessionPlan,
    profile: Any,
    *,
    joint_names: Sequence[str] | None = None,
    actuated_joint_names: Sequence[str] | None = None,
    check_feasibility: bool = True,
    model: Any = None,
) -> SessionModel:
    """The `SessionModel` of ``plan`` on a `therapy.devices` profile (joint names default to
    the profile's). ``check_feasibility``: refuse (`therapy.feasibility.InfeasiblePlanError`,
    a ValueError) a plan whose reference the device cannot follow without a fault (tests of
    the faults themselves turn it off); ``model``: the dynamics model to check it with."""
    names = tuple(joint_names) if joint_names is not None else tuple(profile.device_joint_names())
    act = (
        tuple(actuated_joint_names)
        if actuated_joint_names is not None
        else tuple(profile.actuated_joint_names(plan.affected_side))
    )
    prm = plan.parameters
    overrides: dict[str, Any] = {}
    if prm.get("stop_time_s") is not None:
        overrides["stop_time_s"] = prm["stop_time_s"]
    patient = dict(plan.patient)
    rom_patient = {k: tuple(v) for k, v in profile.rom_rad(patient).items()}
    cfg = SafetyConfig.from_profile(profile, act, rom_patient, **overrides)
    if check_feasibility:
        from therapy.feasibility import require_feasible

        if model is None:
            model = device_model(profile, patient, friction=plan.friction, actuated_joint_names=act)
        require_feasible(plan, profile, actuated_joint_names=act, model=model)
    return SessionModel(
        plan=plan,
        profile=profile,
        joint_names=names,
        actuated_joint_names=act,
        columns=telemetry_columns(names),
        safety_config=cfg,
        gains=_controller_gains(plan, profile),
        model_every_ticks=int(prm.get("model_every_ticks", 10)),
    )


def build_kernel(
    spec: SessionPlan,
    profile: Any,
    *,
    joint_names: Sequence[str] | None = None,
    actuated_joint_names: Sequence[str] | None = None,
    model: Any = None,
    exo_model: Any = None,
    warm: bool = True,
    check_feasibility: bool = True,
) -> ControlKernel:
    """A kernel for ``spec`` on a `therapy.devices` profile: `compile_model`, then
    `kernel_from_model` (names default to the profile's)."""
    patient = dict(spec.patient)
    act = (
        tuple(actuated_joint_names)
        if actuated_joint_names is not None
        else tuple(profile.actuated_joint_names(spec.affected_side))
    )
    if model is None:
        model = device_model(profile, patient, friction=spec.friction, actuated_joint_names=act)
    session_model = compile_model(
        spec,
        profile,
        joint_names=joint_names,
        actuated_joint_names=act,
        check_feasibility=check_feasibility,
        model=model,
    )
    return kernel_from_model(session_model, model=model, exo_model=exo_model, warm=warm)


def kernel_from_model(
    session_model: SessionModel,
    *,
    model: Any = None,
    exo_model: Any = None,
    warm: bool = True,
) -> ControlKernel:
    """A fresh kernel (the session's tick-by-tick state: mode, controllers, supervisor,
    playback clock, reference tables) of a `SessionModel`. ``warm``: `ControlKernel.warm_up`
    now, so that the first tick finds everything built.

    ``model`` (full dynamics: exo + patient limbs) and ``exo_model`` (exo alone, for
    transparency) default to `therapy.control.device_model` of the profile; both may hold the
    measured state of undriven joints, so each kernel has its own.
    """
    spec = session_model.plan
    profile = session_model.profile
    patient = dict(spec.patient)
    side = patient.get("affected_side", "right")
    names = session_model.joint_names
    act = session_model.actuated_joint_names
    if model is None:
        model = device_model(profile, patient, friction=spec.friction, actuated_joint_names=act)
    if exo_model is None:
        exo_model = device_model(
            profile, patient, with_patient=False, friction=spec.friction, actuated_joint_names=act
        )
    prm = spec.parameters
    hold = session_model.model_every_ticks
    # per-tick compensation at the measured pose: the gravity model every `hold` ticks
    fast_model = DecimatedModel(model, hold) if isinstance(model, DeviceModel) else model
    # (half a period apart: the two never evaluate in the same tick)
    fast_exo = (
        DecimatedModel(exo_model, hold, phase=hold // 2)
        if isinstance(exo_model, DeviceModel)
        else exo_model
    )
    cfg = session_model.safety_config
    supervisor = SafetySupervisor(
        cfg, DecimatedModel(model, hold) if isinstance(model, DeviceModel) else model
    )
    tau_lim = cfg.tau_limit_nm

    def controller_for(name: str) -> Any:
        return make_controller(
            name,
            tau_lim,
            model=model if name == "computed_torque" else fast_model,
            gains=dict(session_model.gains.get(name, {})),
        )

    def transparency() -> Transparency:
        return Transparency(
            len(act),
            fast_exo,
            friction=getattr(exo_model, "friction", None),
            armature_kgm2=getattr(model, "armature_kgm2", None),
        )

    def mode_for(name: str) -> Mode:
        ctrl_name = spec.controller or DEFAULT_CONTROLLER[name]
        if name == "passive":
            return PassiveMode(controller_for(ctrl_name))
        if name == "active":
            return ActiveMode(transparency())
        if name == "active-assist":
            return ActiveAssistMode(
                controller_for(ctrl_name),
                transparency(),
                guidance_pct=float(prm.get("guidance_pct", 100.0)),
                band_rad=math.radians(float(prm.get("band_deg", 5.0))),
                adaptive=bool(prm.get("adaptive", True)),
            )
        if name == "active-resist":
            return ActiveResistMode(
                transparency(),
                viscous_nm_s_per_rad=float(prm.get("resistance", 5.0)),
                stiffness_nm_per_rad=float(prm.get("stiffness_nm_per_rad", 0.0)),
            )
        if name == "mirror":
            walking = spec.trajectory == "gait"
            phase = float(prm.get("phase_offset", 0.5 if walking else 0.0))
            pairs = mirror_pairs(names, act, side if side != "none" else "right")
            return MirrorMode(
                controller_for(ctrl_name),
                transparency(),
                pairs,
                dt_s=spec.dt_s,
                period_s=spec.period_s,
                phase_offset=phase,
                estimate_period=bool(prm.get("estimate_period", False)),
                hip_indices=[i for i, a in enumerate(act) if a.endswith("hip_flexion")],
            )
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {name!r}")

    def trajectory_factory(q0: FloatArray, qd0: FloatArray) -> Blended:
        return session_trajectory(spec, profile, act, cfg, q0, qd0)

    # the models read the measured state only for joints neither actuated nor coupled
    set_state = getattr(model, "set_state", None)
    exo_set = getattr(exo_model, "set_state", None)
    if not getattr(model, "uses_measured_state", True):
        set_state = None
    if not getattr(exo_model, "uses_measured_state", True):
        exo_set = None

    def set_states(q: FloatArray, qd: FloatArray) -> None:
        if set_state is not None:
            set_state(q, qd)
        if exo_set is not None:
            exo_set(q, qd)

    kernel = ControlKernel(
        spec,
        joint_names=names,
        actuated_joint_names=act,
        mode=mode_for(spec.mode),
        supervisor=supervisor,
        trajectory_factory=trajectory_factory,
        model=model,
        set_model_state=set_states if (set_state or exo_set) else None,
        mode_factory=mode_for,
        # a gait's cycle does not depend on the start pose (only its blend-in does)
        trajectory_restartable=spec.trajectory == "gait",
    )
    kernel.session_model = session_model
    if warm:
        kernel.warm_up()
    return kernel


_GAIN_KEYS: dict[str, frozenset[str]] = {
    "pid": frozenset({"kp", "ki", "kd", "i_limit_nm"}),
    "pd_gravity": frozenset({"kp", "kd"}),
    "computed_torque": frozenset({"kp", "kd", "friction_compensation", "model_at"}),
    "smc_super_twisting": frozenset({"lam", "k1", "k2", "w_limit"}),
    "double_pi": frozenset({"kp_pos", "ki_pos", "kp_vel", "ki_vel"}),
    "impedance": frozenset({"stiffness_nm_per_rad", "damping_nm_s_per_rad"}),
}


def _filter_gains(name: str, gains: Mapping[str, Any]) -> dict[str, Any]:
    keys = _GAIN_KEYS.get(name, frozenset())
    return {k: v for k, v in gains.items() if k in keys}


# --------------------------------------------------------------------------------------------
