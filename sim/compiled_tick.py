"""The usual tick of a passive computed-torque session on the simulated exoskeleton, compiled.

`therapy.loop.control_tick` with `SimulatedExo.read/command/advance` costs ~45 µs of Python per tick around
a ~9 µs ``mj_step``: a 10-minute session headless could not run 50× faster than real time.
This module runs the same tick — read, the supervisor's state check, the block's reference,
computed torque with the block's feed-forward, torque saturation and rate limit, the
telemetry record, the patient's servo targets, the belt, the knee couplings, ``mj_step`` —
in one numba-compiled function that calls MuJoCo's C API directly, for as many ticks as
nothing unusual happens (`CompiledTicks.run`).

It covers exactly the case it can reproduce and leaves every other tick to `control_tick`:
a tick is handed back (before anything of it is done) when the supervisor's fast check would
not pass (a limit, NaN, a late or stale tick), the torque is not finite or saturates an
actuator, the reference block ends, an e-stop is scheduled, the session would finish, the
belt leaves its constant speed or the patient's targets are not a table row. Which ticks run
compiled depends only on the session's state, so every caller of `therapy.engine.SessionEngine` (the worker's paced
steps, headless runs, re-simulation) makes the same choice tick by tick and gives the same
telemetry; against the Python tick the torques differ by rounding (the
feedback product's summation order), tested to stay at that level.

It works in the arrays the Python tick uses, through their owners' public views — the
kernel's `ControlKernel.fast_path_arrays` / `in_steady_block` / `after_fast_ticks`, the
supervisor's `SafetySupervisor.fast_path_arrays` / `after_fast_ticks`, the controller's
`ComputedTorque.block_arrays` / `feedforward` / `block_row`, the playback clock's
`ramp_elapsed_s` — and the simulator's through `SimulatedExo.compiled_io`.

``EXO_COMPILED_TICK=0`` turns it off (every tick in Python).
"""

from __future__ import annotations

import ctypes
import math
import os
from pathlib import Path
from typing import Any

if "NUMBA_CACHE_DIR" not in os.environ and not os.access(Path(__file__).parent, os.W_OK):
    # an installed, read-only package: keep the compiled build in the user's cache instead
    os.environ["NUMBA_CACHE_DIR"] = str(Path.home() / ".cache" / "exoclinic" / "numba")

import numba  # noqa: E402 - after the cache location is set
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic
from numpy.typing import NDArray

from therapy.device import HarnessDevice, InteractionTorqueSensor
from therapy.loop import MAX_PAUSED_S
from therapy.safety import SupervisorState

FloatArray = NDArray[np.float64]

_MJ: tuple[Any, Any] | None = None


def enabled() -> bool:
    return os.environ.get("EXO_COMPILED_TICK", "1").strip().lower() not in ("0", "off", "no")


def _mujoco_c() -> tuple[Any, Any]:
    """``mj_step`` and ``mj_getState`` of the MuJoCo library the Python bindings load."""
    global _MJ
    if _MJ is None:
        import mujoco

        libdir = Path(mujoco.__file__).parent
        libs = sorted(libdir.glob("libmujoco.so*")) or sorted(libdir.glob("libmujoco*.dylib"))
        if not libs:
            raise RuntimeError("libmujoco not found next to the mujoco bindings")
        lib = ctypes.CDLL(str(libs[0]))
        step = lib.mj_step
        step.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
        step.restype = None
        get_state = lib.mj_getState
        get_state.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        get_state.restype = None
        _MJ = (step, get_state)
    return _MJ


@intrinsic
def _call_step(typingctx: Any, fn: Any, m: Any, d: Any) -> Any:
    """``mj_step(m, d)`` through its address (ints: a cached build holds no pointer)."""
    sig = types.void(types.intp, types.intp, types.intp)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> None:
        ptr = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [ptr, ptr])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        builder.call(f, [builder.inttoptr(args[1], ptr), builder.inttoptr(args[2], ptr)])

    return sig, codegen


@intrinsic
def _call_get_state(typingctx: Any, fn: Any, m: Any, d: Any, out: Any, spec: Any) -> Any:
    """``mj_getState(m, d, out, spec)`` through its address."""
    sig = types.void(types.intp, types.intp, types.intp, types.intp, types.intp)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> None:
        ptr = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [ptr, ptr, ptr, i32])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        builder.call(
            f,
            [
                builder.inttoptr(args[1], ptr),
                builder.inttoptr(args[2], ptr),
                builder.inttoptr(args[3], ptr),
                builder.trunc(args[4], i32),
            ],
        )

    return sig, codegen


# The GIL is kept through the tick (~12 µs): released, the worker's writer and sender threads
# could take it and the loop thread would wait for it back.
@numba.njit(cache=True, nogil=False)
def _run_ticks(  # noqa: PLR0913 - one flat signature: numba unboxes each array once
    mj_step: int,  # function addresses
    mj_get_state: int,
    m_ptr: int,
    d_ptr: int,
    n: int,
    s: FloatArray,  # dynamic scalars in/out, see CompiledTicks._S_*
    late: FloatArray,
    rows: FloatArray,
    # device
    qpos: FloatArray,
    qvel: FloatArray,
    act_force: FloatArray,
    qfrc_passive: FloatArray,
    eq_data: FloatArray,
    qadr: NDArray[np.intp],
    dadr: NDArray[np.intp],
    touch: FloatArray,
    force_moment: FloatArray,
    ctrl_dev: FloatArray,
    ctrl_pat: FloatArray,
    inv_gear: FloatArray,
    peak_nm: FloatArray,
    pat_act: NDArray[np.intp],
    pat_tab: FloatArray,
    belt_sched: FloatArray,  # (≤ n,) belt velocity where off its constant speed
    pat_sched: FloatArray,  # (≤ n, n_pat) the patient's targets before its table starts
    kd_eq: NDArray[np.intp],
    kd_qa: NDArray[np.intp],
    kd_xc: FloatArray,
    kd_c: FloatArray,
    kd_c5binom: FloatArray,
    kd_pow: FloatArray,
    dev_i: NDArray[np.int64],  # airborne, belt_d, belt_q, harness_dof, pat_rows
    dev_f: FloatArray,  # pat_from, period, lag, belt_wrap, reexpand, cop_min, harness_n
    # kernel
    w: FloatArray,
    slot_q: NDArray[np.intp],
    slot_qd: NDArray[np.intp],
    fast_lo: FloatArray,
    fast_hi: FloatArray,
    limits: FloatArray,  # (6, n_act): range lo, hi, hard lo, hi, governor speed, soft stiffness
    block: FloatArray,  # (B, 3, n_act)
    ff: FloatArray,  # (rows, n_act)
    mk: FloatArray,  # (n_act, 2 n_act)
    tau_limit: FloatArray,
    ctrl_tau: FloatArray,
    ctrl_err: FloatArray,  # (2, n_act)
    tau_min: FloatArray,
    tau_max: FloatArray,
    tau_rate: FloatArray,
    tau_prev: FloatArray,
    sv_tau: FloatArray,
    c_w: NDArray[np.intp],
    c_ref: NDArray[np.intp],  # (2, n_act)
    c_tau: NDArray[np.intp],
    c_tau_undriven: NDArray[np.intp],
    c_tau_pi: NDArray[np.intp],  # (2, n_dev)
    c_plantar: NDArray[np.intp],  # (2 k,)
    c_grf: NDArray[np.intp],
    c_cop: NDArray[np.intp],  # (4,)
    k_f: FloatArray,  # dt, max_lateness, estop_at, duration, traj_duration, ramp_s,
    #                   max_paused, mode_code, fault_code, guidance, stop_requested
    k_i: NDArray[np.int64],  # block_ticks, ff_rows, i_harness, i_guidance
) -> tuple[int, int]:
    n_dev = qadr.shape[0]
    n_act = inv_gear.shape[0]
    n_w = w.shape[0]
    k2 = touch.shape[0]
    kk = k2 // 2
    dt = k_f[0]
    max_late = k_f[1]
    estop_at = k_f[2]
    duration = k_f[3]
    traj_duration = k_f[4]
    ramp_s = k_f[5]
    max_paused = k_f[6]
    stop_requested = k_f[10] != 0.0
    b_ticks = k_i[0]
    ff_rows = k_i[1]
    i_harness = k_i[2]
    i_guidance = k_i[3]
    airborne = dev_i[0] != 0
    belt_d = dev_i[1]
    belt_q = dev_i[2]
    harness_dof = dev_i[3]
    pat_rows = dev_i[4]
    has_tab = pat_tab.shape[0] > 0
    pat_from = dev_f[0]
    period = dev_f[1]
    lag = dev_f[2]
    belt_wrap = dev_f[3]
    reexpand = dev_f[4]
    cop_min = dev_f[5]
    harness_n = dev_f[6]
    t = s[0]
    last_t = s[1]
    tick_index = s[2]
    bi = int(s[3])
    crow = int(s[4])
    tau_s = s[5]
    t_ramp = s[6]
    belt_v = s[7]
    belt_until = s[8]
    tau = np.empty(n_act)
    e = np.empty(2 * n_act)
    tau_p = np.empty(n_dev)
    pen = np.empty(n_act)
    s_outside = s[10]
    tstate = np.empty(1)
    done = 0
    # why the stretch ended: 0 all ticks done, 1 e-stop due, 2 block end, 3 state check, 4 torque,
    # 5 finishing tick, 6 belt schedule, 7 patient schedule, 8 MuJoCo reset a diverged state
    reason = 0
    for i in range(n):
        # ---- what would take this tick out of the compiled path (nothing done yet)
        if t >= estop_at:
            reason = 1
            break
        if bi >= b_ticks or crow >= ff_rows:
            reason = 2
            break
        lateness = late[i]
        if not (lateness <= max_late and last_t < t and t <= math.inf):
            reason = 3
            break
        # finishing ticks go to the Python tick (its end-of-session bookkeeping)
        if stop_requested and tau_s >= traj_duration:
            reason = 5
            break
        paused_s = t - tau_s
        end_s = duration + min(paused_s, max_paused) if paused_s > 1e-6 else duration
        if t + dt > end_s + 1e-9:
            reason = 5
            break
        v_belt = belt_v
        if belt_d >= 0 and not t < belt_until:
            if i >= belt_sched.shape[0]:
                reason = 6
                break
            v_belt = belt_sched[i]
        if has_tab and t < pat_from and i >= pat_sched.shape[0]:
            reason = 7
            break
        # ---- read: the measured state in the kernel's flat layout, checked
        ok = True
        for j in range(n_dev):
            w[slot_q[j]] = qpos[qadr[j]]
            w[slot_qd[j]] = qvel[dadr[j]]
        for j in range(n_w):
            x = w[j]
            if not (x >= fast_lo[j] and x <= fast_hi[j]):
                ok = False
                break
        outside = False
        if not ok:
            # the supervisor's full check where it does not stop: all finite, outside
            # the patient's range (soft limits push back) but inside the hard limits,
            # below the governor's speed; anything else is for the Python tick (a fault, or the
            # speed governor)
            bad = False
            for j in range(n_w):
                if not math.isfinite(w[j]):
                    bad = True
            for j in range(n_act):
                x = w[j]
                if x < limits[0, j] or x > limits[1, j]:
                    outside = True
                    if x < limits[2, j] or x > limits[3, j]:
                        bad = True
                if abs(w[n_act + j]) > limits[4, j]:
                    bad = True
            if bad:
                reason = 3
                break
        # ---- computed torque about the reference (the block's feed-forward row)
        for j in range(n_act):
            e[j] = block[bi, 0, j] - w[j]
            e[n_act + j] = block[bi, 1, j] - w[n_act + j]
        finite = True
        for r in range(n_act):
            acc = 0.0
            for c in range(2 * n_act):
                acc += mk[r, c] * e[c]
            acc += ff[crow, r]
            lim = tau_limit[r]
            if acc < -lim:
                acc = -lim
            elif acc > lim:
                acc = lim
            tau[r] = acc
            if not math.isfinite(acc):
                finite = False
        if not finite:
            reason = 4
            break
        # ---- the supervisor: saturation, then the torque rate bound
        if outside:  # soft limits: a spring beyond the range pushes back
            pushed = False
            for j in range(n_act):
                x = w[j]
                lo_pen = limits[0, j] - x
                if not lo_pen >= 0.0:
                    lo_pen = 0.0
                hi_pen = x - limits[1, j]
                if not hi_pen >= 0.0:
                    hi_pen = 0.0
                pen[j] = lo_pen - hi_pen
                if pen[j] != 0.0:
                    pushed = True
            if pushed:
                for j in range(n_act):
                    tau[j] = tau[j] + limits[5, j] * pen[j]
        sat = False
        for j in range(n_act):
            v = tau[j]
            if v < tau_min[j]:
                v = tau_min[j]
            elif v > tau_max[j]:
                v = tau_max[j]
            step = tau_rate[j] * dt
            d = v - tau_prev[j]
            if d < -step:
                d = -step
            elif d > step:
                d = step
            v = tau_prev[j] + d
            sv_tau[j] = v
            if peak_nm[j] < abs(v):
                sat = True
        if sat:  # the device would flag it: the Python tick does
            reason = 4
            break
        # ---- committed from here: record, command, advance
        for j in range(n_act):
            tau_prev[j] = sv_tau[j]
            ctrl_tau[j] = tau[j]
            ctrl_err[0, j] = e[j]
            ctrl_err[1, j] = e[n_act + j]
        for j in range(n_dev):
            a = pat_act[j]
            tau_p[j] = act_force[a] if a >= 0 else 0.0
        row = rows[i]
        row[0] = t
        row[1] = tick_index
        row[2] = lateness
        row[3] = k_f[7]
        row[4] = k_f[8]
        for j in range(n_w):
            row[c_w[j]] = w[j]
        for j in range(n_act):
            row[c_ref[0, j]] = block[bi, 0, j]
            row[c_ref[1, j]] = block[bi, 1, j]
            row[c_tau[j]] = sv_tau[j]
        for j in range(c_tau_undriven.shape[0]):
            row[c_tau_undriven[j]] = 0.0
        for j in range(n_dev):
            row[c_tau_pi[0, j]] = tau_p[j]
            row[c_tau_pi[1, j]] = tau_p[j]
        fl = 0.0
        fr = 0.0
        mxl = 0.0
        myl = 0.0
        mxr = 0.0
        myr = 0.0
        any_force = False
        for j in range(k2):
            f = touch[j]
            row[c_plantar[j]] = f
            if f != 0.0:
                any_force = True
        if any_force or not airborne:
            for j in range(kk):
                f = touch[j]
                fl += f * force_moment[j, 0]
                mxl += f * force_moment[j, 2]
                myl += f * force_moment[j, 3]
            for j in range(kk, k2):
                f = touch[j]
                fr += f * force_moment[j, 1]
                mxr += f * force_moment[j, 4]
                myr += f * force_moment[j, 5]
        il = 1.0 / fl if fl > cop_min else 0.0
        ir = 1.0 / fr if fr > cop_min else 0.0
        row[c_grf[0]] = fl
        row[c_grf[1]] = fr
        row[c_cop[0]] = mxl * il
        row[c_cop[1]] = myl * il
        row[c_cop[2]] = mxr * ir
        row[c_cop[3]] = myr * ir
        row[i_harness] = qfrc_passive[harness_dof] if harness_dof >= 0 else harness_n
        row[i_guidance] = k_f[9]
        tick_index += 1.0
        last_t = t
        bi += 1
        crow += 1
        # the playback clock (steady: rate 1)
        if t_ramp < ramp_s:
            t_ramp += dt
        s[9] = tau_s
        s_outside = 1.0 if outside else 0.0
        tau_s += dt
        # command: the motors' side of the joint torques
        for j in range(n_act):
            ctrl_dev[j] = sv_tau[j] * inv_gear[j]
        # advance: the patient's servo targets, the belt, the knee couplings, one step
        if has_tab:
            if t >= pat_from:
                x = (t - lag) % period / period * pat_rows
                r_i = int(np.rint(x)) % pat_rows
                for j in range(ctrl_pat.shape[0]):
                    ctrl_pat[j] = pat_tab[r_i, j]
            else:
                for j in range(ctrl_pat.shape[0]):
                    ctrl_pat[j] = pat_sched[i, j]
        if belt_d >= 0:
            qvel[belt_d] = v_belt
            if qpos[belt_q] < -belt_wrap:
                qpos[belt_q] += belt_wrap
        for c in range(kd_eq.shape[0]):
            x = qpos[kd_qa[c]]
            if abs(x - kd_xc[c]) > reexpand:
                for p in range(5):
                    eq_data[kd_eq[c], p] = kd_c[p] - kd_c5binom[p] * (-x) ** kd_pow[p]
                kd_xc[c] = x
        _call_step(mj_step, m_ptr, d_ptr)  # type: ignore[call-arg]
        t = t + dt
        done += 1
        _call_get_state(mj_get_state, m_ptr, d_ptr, tstate.ctypes.data, 1)
        if tstate[0] != t:  # MuJoCo reset a diverged state
            reason = 8
            break
    s[0] = t
    s[1] = last_t
    s[2] = tick_index
    s[3] = bi
    s[4] = crow
    s[5] = tau_s
    s[6] = t_ramp
    s[10] = s_outside
    return done, reason


class CompiledTicks:
    """The compiled stretch of one session (kernel + simulated device): `for_session` builds
    it when the set-up is covered, `run` steps up to n ticks and says how many it did."""

    def __init__(self, kernel: Any, device: Any, io: dict[str, Any]) -> None:
        from therapy.control.laws import ComputedTorque
        from therapy.modes import Mode, PassiveMode

        self.kernel = kernel
        self.device = device
        self._mode = kernel.mode
        ctrl = kernel.mode.controller
        if (
            type(kernel.mode) is not PassiveMode
            or type(ctrl) is not ComputedTorque
            or not ctrl.wants_block
            or type(kernel.mode).on_stride is not Mode.on_stride
            or kernel.sets_model_state
            or (isinstance(device, InteractionTorqueSensor) and device.measures_interaction_torque)
        ):
            raise ValueError("not a set-up the compiled tick covers")
        self._ctrl = ctrl
        sv = kernel.supervisor
        n_dev, n_act = io["n_dev"], io["n_act"]
        if len(kernel.joint_names) != n_dev or len(kernel.actuated_joint_names) != n_act:
            raise ValueError("kernel and device joints differ")
        ka = kernel.fast_path_arrays()
        w = ka.w_flat
        sa = sv.fast_path_arrays(w.size)
        step, get_state = _mujoco_c()
        self._step = int(ctypes.cast(step, ctypes.c_void_p).value or 0)
        self._get_state = int(ctypes.cast(get_state, ctypes.c_void_p).value or 0)
        if not (self._step and self._get_state):
            raise RuntimeError("MuJoCo's C functions have no address")
        model, data = io["model"], io["data"]
        self._data = data
        self._m_ptr, self._d_ptr = int(model._address), int(data._address)
        check = np.empty(1)
        get_state(self._m_ptr, self._d_ptr, check.ctypes.data, 1)
        if check[0] != data.time:
            raise RuntimeError("mj_getState does not read the bindings' MjData")
        self._s = np.zeros(11)
        dev_i = np.array(
            [int(io["airborne"]), io["belt_d"], io["belt_q"], io["harness_dof"], io["pat_rows"]],
            dtype=np.int64,
        )
        dev_f = np.array(
            [
                io["pat_tab_from_s"],
                io["pat_period_s"],
                io["pat_lag_s"],
                io["belt_wrap_m"],
                io["kd_reexpand_rad"],
                io["cop_min_force_n"],
                0.0,  # harness force when no harness dof (device's constant)
            ]
        )
        self._dev_f = dev_f
        self._k_f = np.zeros(11)
        self._k_i = np.array([ka.block_ticks, 0, ka.i_harness, ka.i_guidance])
        c_cop = ka.c_cop
        c_plantar = ka.c_plantar
        if c_cop.size != 4 or c_plantar.size != io["touch"].size:
            raise ValueError("plantar layout differs")
        self._device_args: tuple[Any, ...] = (
            io["qpos"],
            io["qvel"],
            io["act_force"],
            io["qfrc_passive"],
            io["eq_data"],
            io["qadr"],
            io["dadr"],
            io["touch"],
            io["force_moment"],
            io["ctrl_dev"],
            io["ctrl_pat"],
            io["inv_gear"],
            io["peak_nm"],
            io["pat_act"],
            io["pat_tab"] if io["pat_tab"].size else np.zeros((0, max(1, io["ctrl_pat"].size))),
            io["kd_eq"],
            io["kd_qa"],
            io["kd_xc"],
            io["kd_c"],
            io["kd_c5binom"],
            io["kd_pow"],
            dev_i,
            dev_f,
        )
        self._sv = sv
        mk, ctrl_tau, ctrl_err = ctrl.block_arrays()
        # the kernel's buffers (written in place, never rebound) around the block's feed-forward
        self._kernel_before_ff: tuple[Any, ...] = (
            w,
            ka.slot_q,
            ka.slot_qd,
            sa.fast_lo,
            sa.fast_hi,
            sa.limits,
            ka.block,
        )
        self._kernel_after_ff: tuple[Any, ...] = (
            mk,
            ctrl.tau_limit_nm,
            ctrl_tau,
            ctrl_err,
            sa.tau_min_nm,
            sa.tau_max_nm,
            sa.tau_rate_nm_s,
            sa.tau_prev_nm,
            sa.tau_nm,
            ka.c_w,
            ka.c_ref,
            ka.c_tau,
            ka.c_tau_undriven,
            ka.c_tau_pi,
            c_plantar,
            ka.c_grf,
            c_cop,
            self._k_f,
            self._k_i,
        )
        self._no_ff = np.zeros((0, len(ctrl.tau_limit_nm)))
        # the session's constants among the scalars (the rest are set per call)
        kf = self._k_f
        kf[0] = kernel.dt_s
        kf[1] = sv.config.max_lateness_s
        kf[3] = kernel.spec.duration_s
        kf[5] = kernel.clock.ramp_s
        kf[6] = MAX_PAUSED_S
        # constant without a harness
        dev_f[6] = device.harness_force_n if isinstance(device, HarnessDevice) else 0.0
        self._late_1 = np.zeros(1)
        self._run: Any = _run_ticks
        self._no_sched = (np.zeros(0), np.zeros((0, max(1, io["ctrl_pat"].size))))
        self.ticks_compiled = 0

    @classmethod
    def for_session(cls, kernel: Any, device: Any) -> CompiledTicks | None:
        """The compiled stretch for this kernel and device, or None (not covered, turned off,
        or numba missing: every tick then runs `control_tick`)."""
        if not enabled():
            return None
        try:
            io = device.compiled_io()
            if io is None:
                return None
            return cls(kernel, device, io)
        except (ValueError, AttributeError, ImportError, RuntimeError, OSError):
            return None

    def warm(self) -> None:
        """Compile (or load the cached build) now, not in the first tick: zero ticks."""
        self.run(np.empty((0, len(self.kernel.columns))), self._late_1[:0], force=True)

    def _ready(self) -> bool:
        k = self.kernel
        sv = self._sv
        return (
            k.mode is self._mode
            and k.in_steady_block()
            and sv.state is SupervisorState.RUNNING
            and self._ctrl.feedforward is not None
            and k.clock.steady
            and k.clock.ramp_from_rate == 1.0
            and self.device.compiled_ready()
        )

    def run_one(self, row_2d: FloatArray, lateness_s: float) -> bool:
        """One tick into ``row_2d`` (a (1, columns) view of the caller's row): True if it ran."""
        self._late_1[0] = lateness_s
        return self.run(row_2d, self._late_1) > 0

    def run(self, rows: FloatArray, late: FloatArray, *, force: bool = False) -> int:
        """Up to ``len(rows)`` ticks (``late``: each tick's lateness, s), each writing its
        telemetry row; returns how many ran (0: the next tick is for `control_tick`)."""
        if not force and not self._ready():
            return 0
        n = rows.shape[0]
        if n == 0 and not force:
            return 0
        k, sv, ctrl, dev = self.kernel, self._sv, self._ctrl, self.device
        s = self._s
        t_dev, belt_v, belt_until = dev.compiled_dynamic()
        clock = k.clock
        s[0] = t_dev
        s[1] = sv.last_state_t_s
        s[2] = k.tick_index
        s[3] = k.block_index
        s[4] = ctrl.block_row
        s[5] = clock.tau_s
        s[6] = clock.ramp_elapsed_s
        s[7] = belt_v
        s[8] = belt_until
        kf = self._k_f
        traj = k.trajectory
        kf[2] = (
            math.inf if k.estop_at_s is None or k.estop_requested_at_s is not None else k.estop_at_s
        )
        kf[4] = traj.duration_s if traj is not None else math.inf
        kf[7] = k.running_mode_code
        kf[8] = sv.fault_code
        kf[9] = k.mode.guidance_pct
        kf[10] = 1.0 if k.stop_requested else 0.0
        n_sched = min(n, k.block_ticks - k.block_index)
        belt_sched, pat_sched = dev.compiled_schedule(n_sched) if n_sched > 0 else self._no_sched
        if n_sched <= 0 and n > 0:
            return 0
        ff = ctrl.feedforward
        if ff is None:
            ff = self._no_ff
        self._k_i[1] = ctrl.feedforward_rows
        done, reason = self._run(
            self._step,
            self._get_state,
            self._m_ptr,
            self._d_ptr,
            n,
            s,
            late,
            rows,
            *self._device_args[:15],
            belt_sched,
            pat_sched,
            *self._device_args[15:],
            *self._kernel_before_ff,
            ff,
            *self._kernel_after_ff,
        )
        if done:
            self.ticks_compiled += done
            sv.after_fast_ticks(float(s[1]), bool(s[10] != 0.0))
            ctrl.block_row = int(s[4])
            clock.tau_s = float(s[5])
            clock.ramp_elapsed_s = float(s[6])
            clock.rate_dot = 0.0
            # the stride the last tick was in (passive: nothing happens on a new stride)
            k.after_fast_ticks(
                tick_index=int(s[2]),
                block_index=int(s[3]),
                state_t_s=float(s[1]),
                stride_t_s=float(s[9]),
            )
        if done or reason == 8:
            dev.compiled_done(float(s[0]), reason == 8, float(s[1]))
        return int(done)


def precompile() -> bool:
    """Build the compiled tick now (its cache: the first session then loads it in ~0.5 s
    instead of compiling for ~6 s): a short legs-free session on the simulator. True when
    the tick ran compiled."""
    import sim
    from therapy.engine import compile_session, run_headless
    from therapy.plan import SessionPlan

    patient = {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "right"}
    dev = sim.SimulatedExo("full-7dof", patient=patient, scenario="suspended", seed=0)
    plan = SessionPlan(device="full-7dof", scenario="suspended", duration_s=1.0, patient=patient)
    run = run_headless(compile_session(plan, dev))
    return run.ticks_compiled > 0


if __name__ == "__main__":
    import sys

    ok = precompile()
    print("compiled tick:", "ready" if ok else "not in use (every tick runs in Python)")
    sys.exit(0)
