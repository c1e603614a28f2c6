"""The safety supervisor: limits, soft/hard joint limits, e-stop categories 0 and 1, watchdog.

Every tick the loop calls, in order:

1. `SafetySupervisor.check_state` — watchdog (NaN/inf state → category-0 stop; a state whose
   time stamp stops advancing; late ticks) and hard limits (joint beyond the patient's range by
   more than ``hard_margin_rad``, joint faster than its fault speed for ``speed_fault_ticks``
   ticks in a row or faster than its hard fault speed once) → category-1 stop;
2. `SafetySupervisor.limit_reference` — the reference the controller sees is finite, inside the
   patient's range of motion (which is never wider than the mechanical limit), moves no faster
   than the joint speed limit; a non-finite reference is a fault (stop);
3. `SafetySupervisor.filter_torque` — adds the soft-limit push-back (a spring beyond the range
   of motion, a speed governor above ``speed_governor_factor`` × the drive's rated speed: a
   joint is slowed smoothly before its speed fault; a governed joint's torque may change
   against its motion at `GOVERNOR_RATE_FACTOR` × the rate bound), replaces the torque by the stopping controller's while stopping, zeroes it after a category-0 stop, saturates at the
   actuator limit and bounds the torque rate (also what makes mode changes smooth).

A stop is latched: nothing but `SafetySupervisor.reset` (explicit, only once the joints are at
rest) returns to RUNNING. Every fault becomes a `therapy.device.FaultEvent` with joint, value,
limit and time.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from therapy.control._base import DynamicsModel
from therapy.control._base import clip_into as _clip  # the clip ufunc: one call, not two
from therapy.device import FaultEvent

FloatArray = NDArray[np.float64]

#: Category 1: the joints decelerate on a minimum-jerk ramp over this fraction of the stop time;
#: the rest of it is margin for the hold to settle (at rest < 0.01 rad/s within the stop time).
STOP_DECEL_FRACTION = 0.4
#: The hold's stiffness floor never raises its bandwidth (on the joint's own inertia) above this
#: multiple of ``stop_bandwidth_rad_s`` (40 → 160 rad/s: 0.16 rad a 1 kHz tick, well damped).
HOLD_MAX_BANDWIDTH_FACTOR = 4.0
#: The speed governor brings a joint back to its rated speed with this time constant on the
#: joint's own inertia (4 ticks at 1 kHz: stiff, yet well inside a discrete damper's stability
#: bound of half a tick); never more damping than the full torque at the speed fault.
GOVERNOR_TIME_S = 0.001
#: A governed joint (above the governor's speed) may change its torque against its motion this
#: many times faster than the torque-rate bound: at the bound (full torque in 20 ms) the governor's push-back
#: arrives after the speed fault's 5 ticks (measured: mirror on loadcarry-2dof overground and
#: hiprot-4dof on the treadmill stopped at 1.06 and 1.11 × the fault speed; with 4× they ran).
GOVERNOR_RATE_FACTOR = 4.0


_lor = np.logical_or.reduce
try:  # the C function behind np.count_nonzero: skips its Python wrapper (≈ 0.25 µs a call)
    from numpy._core.multiarray import count_nonzero as _count_nonzero
except ImportError:  # pragma: no cover - older numpy
    _count_nonzero = np.count_nonzero


def _any(m: NDArray[np.bool_]) -> bool:
    return bool(_lor(m, axis=None))


def _finite(x: FloatArray) -> bool:
    """All entries finite (no overflow warnings, unlike a sum or a dot product)."""
    return int(_count_nonzero(np.isfinite(x))) == x.size


class SupervisorState(enum.IntEnum):
    RUNNING = 0
    STOPPING = 1  # category 1: controlled deceleration
    HOLDING = 2  # category 1 done: at rest, held against gravity
    TORQUE_OFF = 3  # category 0


#: Numeric codes for the telemetry ``fault`` column (0 = none).
FAULT_CODES: dict[str, int] = {
    "estop": 1,
    "joint_limit": 2,
    "joint_speed": 3,
    "torque_limit": 4,
    "nan_state": 5,
    "stale_state": 6,
    "missed_ticks": 7,
    "bad_reference": 8,
    "bad_torque": 9,
    "device_fault": 10,
    "heartbeat_lost": 11,
}


class SafetyError(ValueError):
    """A request the supervisor refuses (e.g. reset while moving)."""


@dataclass
class SafetyConfig:
    """Limits per actuated joint (arrays in ``joint_names`` order)."""

    joint_names: tuple[str, ...]
    rom_lo_rad: FloatArray
    rom_hi_rad: FloatArray
    mech_lo_rad: FloatArray
    mech_hi_rad: FloatArray
    max_speed_rad_s: FloatArray
    tau_limit_nm: FloatArray
    tau_rate_nm_s: FloatArray
    soft_push_fraction: float = 0.5  # of the torque limit, at the hard limit
    hard_margin_rad: float = math.radians(4.0)
    speed_fault_factor: float = 1.25  # measured speed above factor × limit → stop
    speed_governor_factor: float = 1.1  # above factor × limit the speed governor slows it
    # a speed above the fault speed for this many ticks in a row stops (an impact, e.g. a foot
    # meeting the belt, kicks a joint past it for a tick or two: measured 2.3 → 5.0 rad/s in
    # 20 ms on a swinging knee); above ``speed_fault_hard_factor`` × limit at once
    speed_fault_ticks: int = 5
    speed_fault_hard_factor: float = 1.5
    stop_time_s: float = 1.0  # category 1: at rest (< 0.01 rad/s) within this
    stop_bandwidth_rad_s: float = 40.0  # stiffness of the stop/hold controller
    # the hold's stiffness floor: a held joint yields at most this under its drive's peak torque
    # (m_diag·wn² alone is ≈ 160 N·m/rad on a 0.1 kg·m² ankle: a loaded foot rolled it 2.5°)
    hold_yield_rad: float = 0.02
    stale_ticks: int = 20  # same time stamp this many ticks → watchdog
    max_lateness_s: float = 0.02  # a tick later than this → stop
    missed_tick_budget: int = 5  # ... or this many ticks later than 2 periods in a row

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        for name in (
            "rom_lo_rad",
            "rom_hi_rad",
            "mech_lo_rad",
            "mech_hi_rad",
            "max_speed_rad_s",
            "tau_limit_nm",
            "tau_rate_nm_s",
        ):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != (n,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"safety config {name} must be {n} finite values")
            setattr(self, name, arr.copy())
        if np.any(self.mech_lo_rad >= self.mech_hi_rad):
            raise ValueError("mechanical limits must have lo < hi")
        # the patient's range is never wider than the mechanism's
        self.rom_lo_rad = np.maximum(self.rom_lo_rad, self.mech_lo_rad)
        self.rom_hi_rad = np.minimum(self.rom_hi_rad, self.mech_hi_rad)
        bad = np.flatnonzero(self.rom_lo_rad >= self.rom_hi_rad)
        if bad.size:
            raise ValueError(f"range of motion of {self.joint_names[bad[0]]} is empty")
        for name in ("max_speed_rad_s", "tau_limit_nm", "tau_rate_nm_s"):
            if np.any(getattr(self, name) <= 0):
                raise ValueError(f"safety config {name} must be positive")
        if not 0.05 <= self.stop_time_s <= 10.0:
            raise ValueError(f"stop_time_s must be within 0.05..10 s, got {self.stop_time_s}")
        if not 1 <= self.speed_fault_ticks <= 50:
            raise ValueError(
                f"speed_fault_ticks must be within 1..50, got {self.speed_fault_ticks}"
            )
        if not 1e-4 <= self.hold_yield_rad <= 0.5:
            raise ValueError(
                f"hold_yield_rad must be within 1e-4..0.5 rad, got {self.hold_yield_rad}"
            )

    @property
    def decel_time_s(self) -> float:
        """Length of the category-1 deceleration ramp (then the hold): a device's own motion that
        carries a leg (a treadmill belt) must stop on this ramp too, or it drags the held leg."""
        return STOP_DECEL_FRACTION * self.stop_time_s

    @property
    def hard_lo_rad(self) -> FloatArray:
        return np.maximum(self.rom_lo_rad - self.hard_margin_rad, self.mech_lo_rad)

    @property
    def hard_hi_rad(self) -> FloatArray:
        return np.minimum(self.rom_hi_rad + self.hard_margin_rad, self.mech_hi_rad)

    def rom_mapping(self) -> dict[str, tuple[float, float]]:
        return {
            n: (float(lo), float(hi))
            for n, lo, hi in zip(self.joint_names, self.rom_lo_rad, self.rom_hi_rad, strict=True)
        }

    @classmethod
    def from_profile(
        cls,
        profile: Any,
        actuated_joint_names: Sequence[str],
        patient_rom_rad: Mapping[str, Sequence[float]] | None = None,
        **overrides: Any,
    ) -> SafetyConfig:
        """Limits from a `therapy.devices` profile; patient ROM overrides by joint name.

        ``patient_rom_rad`` keys may be device names (``left_knee_flexion``) or leg names
        (``knee_flexion``, both sides).
        """
        spec = {js.name: js for js in profile.joints}
        rom = dict(patient_rom_rad or {})
        arrays: dict[str, list[float]] = {k: [] for k in ("rl", "rh", "ml", "mh", "v", "t")}
        for name in actuated_joint_names:
            leg_name = name.split("_", 1)[1]
            js = spec[leg_name]
            lo, hi = rom.get(name, rom.get(leg_name, js.rom_rad))
            act = js.actuator
            arrays["rl"].append(float(lo))
            arrays["rh"].append(float(hi))
            arrays["ml"].append(float(js.mech_limit_rad[0]))
            arrays["mh"].append(float(js.mech_limit_rad[1]))
            arrays["v"].append(float(act.max_speed_rad_s))
            arrays["t"].append(float(act.peak_torque_nm))
        tau = np.array(arrays["t"])
        return cls(
            joint_names=tuple(actuated_joint_names),
            rom_lo_rad=np.array(arrays["rl"]),
            rom_hi_rad=np.array(arrays["rh"]),
            mech_lo_rad=np.array(arrays["ml"]),
            mech_hi_rad=np.array(arrays["mh"]),
            max_speed_rad_s=np.array(arrays["v"]),
            tau_limit_nm=tau,
            tau_rate_nm_s=overrides.pop("tau_rate_nm_s", tau / 0.02),
            **overrides,
        )


@dataclass(frozen=True)
class SupervisorArrays:
    """The supervisor's arrays a compiled tick checks and limits with, the same objects the
    Python tick uses (written in place, never rebound while a session runs)."""

    #: bounds of the usual tick's state check on [q, q̇, q_extra, q̇_extra]
    fast_lo: FloatArray
    fast_hi: FloatArray
    #: rows: soft lo, soft hi, hard lo, hard hi, governor speed, soft-limit stiffness (per joint)
    limits: FloatArray
    tau_min_nm: FloatArray
    tau_max_nm: FloatArray
    tau_rate_nm_s: FloatArray
    tau_prev_nm: FloatArray
    tau_nm: FloatArray


@dataclass
class _Stop:
    t0_s: float
    q0: FloatArray
    v0: FloatArray
    decel_s: float
    m_diag: FloatArray  # joint-space inertia at the stop: feed-forward and damping scale with it
    kp_nm_rad: FloatArray  # hold stiffness: m_diag·wn², at least peak torque / hold_yield_rad
    kd_nm_s_rad: FloatArray  # critically damped on m_diag
    q_final: FloatArray = field(default_factory=lambda: np.zeros(0))


class SafetySupervisor:
    """Stateful guard between the mode/controller and the device (see module doc)."""

    def __init__(self, config: SafetyConfig, model: DynamicsModel | None = None) -> None:
        self.config = config
        self.model = model
        n = len(config.joint_names)
        self.n = n
        self.state = SupervisorState.RUNNING
        self.events: list[FaultEvent] = []
        self.fault_code = 0
        self._new_events: list[FaultEvent] = []
        c = config
        self._lo, self._hi = c.rom_lo_rad, c.rom_hi_rad
        self._hard_lo, self._hard_hi = c.hard_lo_rad, c.hard_hi_rad
        # soft limits: a spring beyond the patient's range pushes back (the reference never goes
        # there); reaching the hard limit (range + hard margin) stops
        self._soft_lo = c.rom_lo_rad
        self._soft_hi = c.rom_hi_rad
        self._k_soft = c.soft_push_fraction * c.tau_limit_nm / max(c.hard_margin_rad, 1e-3)
        self._vmax = c.max_speed_rad_s
        self._v_fault = c.max_speed_rad_s * c.speed_fault_factor
        # speed governor: damping above this speed (`_governor_gain`, set on first use)
        self._v_gov = c.max_speed_rad_s * min(c.speed_governor_factor, c.speed_fault_factor)
        self._v_fault_now = c.max_speed_rad_s * max(c.speed_fault_hard_factor, c.speed_fault_factor)
        self._overspeed_ticks = 0  # ticks in a row above the fault speed
        self._b_gov: FloatArray | None = None
        self._tau_max = c.tau_limit_nm
        self._tau_min = -c.tau_limit_nm
        self._ref_prev = np.full(n, np.nan)
        self._tau_prev = np.zeros(n)
        self._tau = np.zeros(n)
        self._dtau = np.zeros(n)
        self._tmp = np.zeros(n)
        self._tmp2 = np.zeros(n)
        self._mask = np.zeros(n, dtype=bool)
        self._mask2 = np.zeros(n, dtype=bool)
        self._nmask = np.zeros(n, dtype=bool)
        # the usual tick's state check in three operations on [q, q_extra, q̇, q̇_extra]:
        # clip(x, lo, hi) == x, i.e. inside the range, below the speed fault, and finite (a
        # NaN never equals, ±inf is clipped to ±max): exact comparisons, no rounding; extra
        # entries (other device joints) need only be finite. A joint whose range is empty
        # (lo > hi) gets NaN bounds: always the full path.
        ok_range = c.rom_lo_rad <= c.rom_hi_rad
        self._lo_q = np.where(ok_range, c.rom_lo_rad, np.nan)
        self._hi_q = np.where(ok_range, c.rom_hi_rad, np.nan)
        self._fast_size = -1
        self._fast_extra_last = False
        self._fast_lo = np.zeros(0)
        self._fast_hi = np.zeros(0)
        self._fast_tmp = np.zeros(0)
        self._fast_mask = np.zeros(0, dtype=bool)
        self._own_stack = np.zeros(2 * n)
        self._last_t = -math.inf
        # outside the range of motion or above the rated speed: the soft limits act (until a
        # state was checked: apply them)
        self._outside = True
        self._rate_dt = np.zeros(n)
        self._neg_rate_dt = np.zeros(n)
        self._rate_dt_for = -1.0
        self._stale = 0
        self._late = 0
        self._stop: _Stop | None = None
        self.stop_requested_at_s: float | None = None
        self.at_rest_at_s: float | None = None
        self.torque_clipped = False

    # ---------------------------------------------------------------- events and stops

    @property
    def active(self) -> bool:
        """True while therapy may run (no stop latched)."""
        return self.state == SupervisorState.RUNNING

    def pop_events(self) -> list[FaultEvent]:
        out, self._new_events = self._new_events, []
        return out

    def _fault(
        self,
        code: str,
        message: str,
        t_s: float,
        joint: int | None = None,
        value: float | None = None,
        limit: float | None = None,
    ) -> None:
        ev = FaultEvent(
            code=code,
            message=message,
            t_s=float(t_s),
            joint=None if joint is None else self.config.joint_names[joint],
            value=None if value is None or not math.isfinite(value) else float(value),
            limit=None if limit is None else float(limit),
        )
        self.events.append(ev)
        self._new_events.append(ev)
        self.fault_code = FAULT_CODES.get(code, 99)

    def estop(
        self,
        t_s: float,
        q_rad: FloatArray,
        qd_rad_s: FloatArray,
        *,
        category: int = 1,
        reason: str = "estop",
        message: str = "emergency stop requested",
        joint: int | None = None,
        value: float | None = None,
        limit: float | None = None,
    ) -> None:
        """Category 1: decelerate to rest within the stop time, then hold. Category 0: torque off."""
        if category not in (0, 1):
            raise ValueError(f"e-stop category must be 0 or 1, got {category}")
        if self.state == SupervisorState.TORQUE_OFF:
            return
        if category == 1 and self.state in (SupervisorState.STOPPING, SupervisorState.HOLDING):
            return
        self._fault(reason, message, t_s, joint, value, limit)
        if self.stop_requested_at_s is None:
            self.stop_requested_at_s = float(t_s)
        if category == 0 or not (np.all(np.isfinite(q_rad)) and np.all(np.isfinite(qd_rad_s))):
            self.state = SupervisorState.TORQUE_OFF
            self._stop = None
            return
        c = self.config
        q0 = np.clip(q_rad, self._hard_lo, self._hard_hi)
        v0 = np.clip(qd_rad_s, -self._vmax, self._vmax)
        decel = c.decel_time_s
        # the ramp aims where a minimum-jerk velocity ramp-down takes us (half of v0·T), in range
        q_final = np.clip(q0 + 0.5 * v0 * decel, self._hard_lo, self._hard_hi)
        wn = c.stop_bandwidth_rad_s
        if self.model is not None:
            m_diag = np.clip(np.diag(self.model.mass_matrix(q0)).copy(), 1e-4, None)
        else:
            m_diag = np.full(self.n, 0.05)
        # stiffness: the bandwidth on the joint's inertia, but at least the drive's peak torque
        # at hold_yield_rad (a loaded small-inertia joint, e.g. a standing foot's pronation,
        # must not roll with its load), capped at HOLD_MAX_BANDWIDTH_FACTOR × wn
        kp = np.maximum(m_diag * wn * wn, c.tau_limit_nm / c.hold_yield_rad)
        np.minimum(kp, m_diag * (HOLD_MAX_BANDWIDTH_FACTOR * wn) ** 2, out=kp)
        kd = 2.0 * np.sqrt(kp * m_diag)
        self._stop = _Stop(float(t_s), q0, v0, decel, m_diag, kp, kd, q_final)
        self.state = SupervisorState.STOPPING

    def controlled_stop(self, t_s: float, q_rad: FloatArray, qd_rad_s: FloatArray) -> None:
        """An ordinary stop (not a fault): decelerate and hold like category 1, no event."""
        if self.state != SupervisorState.RUNNING:
            return
        self.estop(t_s, q_rad, qd_rad_s, category=1, reason="stop", message="stop requested")
        self.events.pop()
        self._new_events.pop()
        self.fault_code = 0

    def reset(self, qd_rad_s: FloatArray, *, speed_tol_rad_s: float = 0.05) -> None:
        """Explicit restart after a stop; refused while any joint still moves."""
        if self.state == SupervisorState.RUNNING:
            return
        if not np.all(np.isfinite(qd_rad_s)) or np.any(np.abs(qd_rad_s) > speed_tol_rad_s):
            raise SafetyError("reset refused: the joints are not at rest")
        self.state = SupervisorState.RUNNING
        self._stop = None
        self.fault_code = 0
        self.stop_requested_at_s = None
        self.at_rest_at_s = None
        self._ref_prev.fill(np.nan)
        self._stale = 0
        self._late = 0
        self._overspeed_ticks = 0

    # ---------------------------------------------------------------- the compiled tick's view

    def fast_path_arrays(self, size: int) -> SupervisorArrays:
        """The arrays a compiled tick uses for a stacked state of ``size`` entries laid out
        ``[q, q̇, q_extra, q̇_extra]`` (the kernel's layout)."""
        if size != self._fast_size or not self._fast_extra_last:
            self._fast_bounds(size, True)
        # row 4: the governor's speed; a joint above it is governed by the Python tick
        limits = np.ascontiguousarray(
            np.stack([self._lo, self._hi, self._hard_lo, self._hard_hi, self._v_gov, self._k_soft]),
            dtype=np.float64,
        )
        return SupervisorArrays(
            fast_lo=self._fast_lo,
            fast_hi=self._fast_hi,
            limits=limits,
            tau_min_nm=self._tau_min,
            tau_max_nm=self._tau_max,
            tau_rate_nm_s=self.config.tau_rate_nm_s,
            tau_prev_nm=self._tau_prev,
            tau_nm=self._tau,
        )

    @property
    def last_state_t_s(self) -> float:
        """Time stamp of the last state checked (the watchdog's staleness check)."""
        return self._last_t

    def after_fast_ticks(self, last_state_t_s: float, outside_soft_range: bool) -> None:
        """Take back what a compiled stretch of ticks did: the last state's time stamp (fresh,
        so not stale) and whether it was outside the soft range."""
        self._last_t = last_state_t_s
        self._stale = 0
        self._outside = outside_soft_range
        self._overspeed_ticks = 0  # a compiled stretch ran only below the governor's speed

    # ---------------------------------------------------------------- per tick

    def _fast_bounds(self, size: int, extra_last: bool = False) -> None:
        n = self.n
        extra = (size - 2 * n) // 2
        if size < 2 * n or size != 2 * (n + extra):
            raise ValueError(f"stacked state must have 2·({n} + extra) entries, got {size}")
        big = np.full(extra, np.finfo(np.float64).max)
        if extra_last:  # [q, q̇, q_extra, q̇_extra]
            self._fast_lo = np.concatenate([self._lo_q, -self._v_gov, -big, -big])
            self._fast_hi = np.concatenate([self._hi_q, self._v_gov, big, big])
        else:  # [q, q_extra, q̇, q̇_extra]
            self._fast_lo = np.concatenate([self._lo_q, -big, -self._v_gov, -big])
            self._fast_hi = np.concatenate([self._hi_q, big, self._v_gov, big])
        self._fast_tmp = np.zeros(size)
        self._fast_mask = np.zeros(size, dtype=bool)
        self._fast_size = size
        self._fast_extra_last = extra_last

    def check_state(
        self,
        t_s: float,
        q_rad: FloatArray,
        qd_rad_s: FloatArray,
        lateness_s: float = 0.0,
        q_all_rad: FloatArray | None = None,
        qd_all_rad_s: FloatArray | None = None,
        *,
        stacked: FloatArray | None = None,
        extra_last: bool = False,
    ) -> None:
        """Watchdog and hard limits on the measured state of the actuated joints.

        ``q_all_rad`` / ``qd_all_rad_s``: the whole device state (unactuated joints too, e.g.
        the healthy leg that mirror therapy copies); a non-finite value anywhere stops.
        ``stacked``: optionally the same state laid out flat, ``[q_rad, q_extra, qd_rad_s,
        qd_extra]``, the extra entries being the device joints beyond the actuated ones (all of
        them that ``q_all_rad`` holds); the usual tick is then checked in three operations.
        ``extra_last``: ``stacked`` is ``[q_rad, qd_rad_s, q_extra, qd_extra]`` instead (its
        first 2·n entries then are the actuated state as one contiguous (2, n) block).
        """
        if self.state == SupervisorState.TORQUE_OFF:
            return
        if (
            self.state == SupervisorState.RUNNING
            and self._last_t < t_s <= math.inf
            and lateness_s <= self.config.max_lateness_s
        ):
            # fast path, the usual tick: every joint inside its range and below its speed
            # limit, the whole state finite (comparisons with NaN are False, so a NaN takes
            # the full path below)
            if stacked is None:
                w = self._own_stack
                n = self.n
                w[:n] = q_rad
                w[n:] = qd_rad_s
                others_ok = q_all_rad is None or (
                    _finite(q_all_rad) and _finite(qd_all_rad_s)  # type: ignore[arg-type]
                )
            else:
                w = stacked
                others_ok = True
            if w.size != self._fast_size or extra_last is not self._fast_extra_last:
                self._fast_bounds(w.size, extra_last)
            tmp, ok = self._fast_tmp, self._fast_mask
            _clip(w, self._fast_lo, self._fast_hi, out=tmp)
            np.equal(tmp, w, out=ok)
            if others_ok and _count_nonzero(ok) == w.size:
                self._stale = 0
                self._last_t = t_s
                self._outside = False
                self._overspeed_ticks = 0
                return
        qa = q_rad if q_all_rad is None else q_all_rad
        qda = qd_rad_s if qd_all_rad_s is None else qd_all_rad_s
        if not (_finite(qa) and _finite(qda) and math.isfinite(t_s)):
            bad = ~(np.isfinite(q_rad) & np.isfinite(qd_rad_s))
            j: int | None = int(np.argmax(bad)) if bad.any() else None
            self.estop(
                t_s if math.isfinite(t_s) else self._last_t,
                q_rad,
                qd_rad_s,
                category=0,
                reason="nan_state",
                message="non-finite joint state",
                joint=j,
            )
            return
        if t_s <= self._last_t:
            self._stale += 1
            if self._stale >= self.config.stale_ticks:
                self.estop(
                    t_s,
                    q_rad,
                    qd_rad_s,
                    category=0,
                    reason="stale_state",
                    message=f"state time stamp frozen for {self._stale} ticks",
                )
                return
        else:
            self._stale = 0
        self._last_t = t_s
        if self.state != SupervisorState.RUNNING:
            self._track_rest(t_s, qd_rad_s)
            return
        if lateness_s > self.config.max_lateness_s:
            self.estop(
                t_s,
                q_rad,
                qd_rad_s,
                reason="missed_ticks",
                message=f"tick {lateness_s * 1e3:.1f} ms late",
                value=lateness_s,
                limit=self.config.max_lateness_s,
            )
            return
        m = self._mask
        # outside the patient's range at all? (then soft limits push, hard limits stop)
        np.less(q_rad, self._lo, out=m)
        low = bool(_any(m))
        np.greater(q_rad, self._hi, out=m)
        self._outside = low or bool(_any(m))
        if self._outside:
            np.less(q_rad, self._hard_lo, out=m)
            if _any(m):
                j = int(np.argmax(m))
                self._limit_fault("joint_limit", t_s, j, q_rad, qd_rad_s, float(self._hard_lo[j]))
                return
            np.greater(q_rad, self._hard_hi, out=m)
            if _any(m):
                j = int(np.argmax(m))
                self._limit_fault("joint_limit", t_s, j, q_rad, qd_rad_s, float(self._hard_hi[j]))
                return
        np.abs(qd_rad_s, out=self._tmp)
        np.greater(self._tmp, self._v_fault, out=m)
        if _any(m):
            self._overspeed_ticks += 1
            over_now = self._mask2
            np.greater(self._tmp, self._v_fault_now, out=over_now)
            if _any(over_now) or self._overspeed_ticks >= self.config.speed_fault_ticks:
                j = int(np.argmax(over_now if _any(over_now) else m))
                self._limit_fault(
                    "joint_speed", t_s, j, qd_rad_s, qd_rad_s, float(self._v_fault[j]), q=q_rad
                )
                return
            self._outside = True  # the governor acts meanwhile
            return
        self._overspeed_ticks = 0
        if not self._outside:  # above the governor's speed: it acts
            np.greater(self._tmp, self._v_gov, out=m)
            self._outside = bool(_any(m))

    def _limit_fault(
        self,
        code: str,
        t_s: float,
        j: int,
        values: FloatArray,
        qd_rad_s: FloatArray,
        limit: float,
        q: FloatArray | None = None,
    ) -> None:
        name = self.config.joint_names[j]
        q_rad = values if q is None else q
        self.estop(
            t_s,
            q_rad,
            qd_rad_s,
            reason=code,
            message=f"{name} {code.replace('_', ' ')}: {values[j]:.3f} beyond {limit:.3f}",
            joint=j,
            value=float(values[j]),
            limit=limit,
        )

    def _track_rest(self, t_s: float, qd_rad_s: FloatArray) -> None:
        if self.at_rest_at_s is None and float(np.max(np.abs(qd_rad_s))) < 0.01:
            self.at_rest_at_s = t_s
        elif self.at_rest_at_s is not None and float(np.max(np.abs(qd_rad_s))) >= 0.01:
            self.at_rest_at_s = None

    def check_block(
        self,
        q_ref: FloatArray,
        qd_ref: FloatArray,
        qdd_ref: FloatArray,
        dt_s: float,
        q_rad: FloatArray,
        *,
        rows_within_limits: bool = False,
    ) -> bool:
        """True when a (T, n) block of references needs no limiting at all (all finite, in
        range, within the speed limit, steps within speed × dt). Then the loop may skip
        `limit_reference` for those rows and call `accept_reference` instead.

        ``rows_within_limits``: the rows and the steps between them are already known to pass
        (`references_within_limits` of the table they come from): only the step from the
        last reference is checked."""
        prev = self._ref_prev
        if math.isnan(prev[0]):
            np.clip(np.nan_to_num(q_rad), self._lo, self._hi, out=prev)
        step = self._vmax * dt_s
        if not np.all(np.abs(q_ref[0] - prev) <= step):
            return False
        return rows_within_limits or self.references_within_limits(q_ref, qd_ref, qdd_ref, dt_s)

    def references_within_limits(
        self,
        q_ref: FloatArray,
        qd_ref: FloatArray,
        qdd_ref: FloatArray,
        dt_s: float,
        *,
        cyclic: bool = False,
    ) -> bool:
        """(T, n) references all finite, inside the range of motion, within the speed limit,
        and steps between rows within speed × dt (``cyclic``: the last row to the first too).
        No state is read or changed."""
        if not (_finite(q_ref) and _finite(qd_ref) and _finite(qdd_ref)):
            return False
        if np.any(q_ref < self._lo) or np.any(q_ref > self._hi):
            return False
        if np.any(np.abs(qd_ref) > self._vmax):
            return False
        step = self._vmax * dt_s
        if np.any(np.abs(np.diff(q_ref, axis=0)) > step):
            return False
        return not (cyclic and bool(np.any(np.abs(q_ref[0] - q_ref[-1]) > step)))

    def accept_reference(self, q_ref: FloatArray) -> None:
        """Record a reference already known to be within limits (`check_block`)."""
        self._ref_prev[...] = q_ref

    def limit_reference(
        self,
        t_s: float,
        q_ref: FloatArray,
        qd_ref: FloatArray,
        qdd_ref: FloatArray,
        dt_s: float,
        q_rad: FloatArray,
    ) -> None:
        """In place: a finite, in-range, speed-limited reference (fault on non-finite input)."""
        prev = self._ref_prev
        if math.isnan(prev[0]):  # first tick: start from the measured pose
            np.clip(np.nan_to_num(q_rad), self._lo, self._hi, out=prev)
        if not (_finite(q_ref) and _finite(qd_ref) and _finite(qdd_ref)):
            bad = ~(np.isfinite(q_ref) & np.isfinite(qd_ref) & np.isfinite(qdd_ref))
            j = int(np.argmax(bad))
            if self.state == SupervisorState.RUNNING:
                self.estop(
                    t_s,
                    q_rad,
                    np.zeros(self.n),
                    reason="bad_reference",
                    message=f"non-finite reference for {self.config.joint_names[j]}",
                    joint=j,
                )
            np.copyto(q_ref, prev)
            qd_ref.fill(0.0)
            qdd_ref.fill(0.0)
            return
        # speed-limited step from the last reference, then clip into the range of motion
        step, tmp = self._tmp, self._tmp2
        np.subtract(q_ref, prev, out=step)
        np.multiply(self._vmax, dt_s, out=tmp)
        np.clip(step, -tmp, tmp, out=step)
        np.add(prev, step, out=q_ref)
        np.clip(q_ref, self._lo, self._hi, out=q_ref)
        np.clip(qd_ref, -self._vmax, self._vmax, out=qd_ref)
        np.copyto(prev, q_ref)

    def filter_torque(
        self, t_s: float, tau_nm: FloatArray, q_rad: FloatArray, qd_rad_s: FloatArray, dt_s: float
    ) -> FloatArray:
        """The torque to command (a view of an internal buffer)."""
        tau = self._tau
        state = self.state
        if state == SupervisorState.RUNNING:
            fin = self._nmask
            np.isfinite(tau_nm, out=fin)
            if _count_nonzero(fin) == self.n:  # the usual tick
                if self._outside:
                    tau[...] = tau_nm
                    self._soft_limits(q_rad, qd_rad_s, tau)
                    _clip(tau, self._tau_min, self._tau_max, out=tau)
                else:
                    _clip(tau_nm, self._tau_min, self._tau_max, out=tau)
            else:
                j = int(np.argmax(~np.isfinite(tau_nm)))
                self.estop(
                    t_s,
                    q_rad,
                    qd_rad_s,
                    reason="bad_torque",
                    message=f"non-finite torque for {self.config.joint_names[j]}",
                )
                self._stop_torque(t_s, q_rad, qd_rad_s, tau)
                _clip(tau, self._tau_min, self._tau_max, out=tau)
            step = dt_s
        elif state == SupervisorState.TORQUE_OFF:
            tau.fill(0.0)
            self._tau_prev.fill(0.0)
            return tau
        else:
            self._stop_torque(t_s, q_rad, qd_rad_s, tau)
            _clip(tau, self._tau_min, self._tau_max, out=tau)
            step = dt_s * 4.0  # stopping may change torque faster
        # saturated (above), then bound the torque rate (ufuncs with out=: no wrapper, no
        # allocation). Both the previous and the saturated new torque are within the limits,
        # so is any point between them: no second clip needed.
        if step != self._rate_dt_for:
            np.multiply(self.config.tau_rate_nm_s, step, out=self._rate_dt)
            np.negative(self._rate_dt, out=self._neg_rate_dt)
            self._rate_dt_for = step
        d = self._dtau
        prev = self._tau_prev
        np.subtract(tau, prev, out=d)
        if state == SupervisorState.RUNNING and self._outside:
            # a governed joint's torque may change faster against its motion only (the
            # governor's push-back, `GOVERNOR_RATE_FACTOR`); along it, at the bound
            extra = GOVERNOR_RATE_FACTOR - 1.0
            lo, hi = self._tmp, self._tmp2
            np.greater(qd_rad_s, self._v_gov, out=self._mask2)  # moving up: τ may fall fast
            np.multiply(self._neg_rate_dt, 1.0 + extra * self._mask2, out=lo)
            np.less(qd_rad_s, -self._v_gov, out=self._mask2)  # moving down: τ may rise fast
            np.multiply(self._rate_dt, 1.0 + extra * self._mask2, out=hi)
            np.clip(d, lo, hi, out=d)
        else:
            _clip(d, self._neg_rate_dt, self._rate_dt, out=d)
        np.add(prev, d, out=tau)
        prev[...] = tau
        return tau

    def _soft_limits(self, q_rad: FloatArray, qd_rad_s: FloatArray, tau: FloatArray) -> None:
        # spring pushing back inside the soft zone at each end of the range
        pen, tmp = self._tmp, self._tmp2
        np.subtract(self._soft_lo, q_rad, out=pen)
        np.maximum(pen, 0.0, out=pen)
        np.subtract(q_rad, self._soft_hi, out=tmp)
        np.maximum(tmp, 0.0, out=tmp)
        pen -= tmp
        if pen.any():
            tau += self._k_soft * pen
        # speed governor: damping on the speed above the governor's speed
        np.abs(qd_rad_s, out=tmp)
        np.subtract(tmp, self._v_gov, out=tmp)
        if float(tmp.max()) > 0.0:
            np.maximum(tmp, 0.0, out=tmp)
            tmp *= np.sign(qd_rad_s)
            tau -= self._governor_gain() * tmp

    def _governor_gain(self) -> FloatArray:
        """Damping of the speed governor per joint (N·m·s/rad): the joint's inertia at standing
        over `GOVERNOR_TIME_S`, at most the torque limit over the governor's margin to the
        speed fault."""
        if self._b_gov is None:
            c = self.config
            cap = c.tau_limit_nm / np.maximum(self._v_fault - self._v_gov, 1e-6)
            if self.model is not None:
                m_diag = np.clip(np.diag(self.model.mass_matrix(np.zeros(self.n))), 1e-4, None)
                self._b_gov = np.minimum(m_diag / GOVERNOR_TIME_S, cap)
            else:
                self._b_gov = np.minimum(np.full(self.n, 0.05 / GOVERNOR_TIME_S), cap)
        return self._b_gov

    def _stop_torque(
        self, t_s: float, q_rad: FloatArray, qd_rad_s: FloatArray, tau: FloatArray
    ) -> None:
        st = self._stop
        if st is None:
            tau.fill(0.0)
            return
        x = (t_s - st.t0_s) / st.decel_s
        if x >= 1.0:
            if self.state == SupervisorState.STOPPING:
                self.state = SupervisorState.HOLDING
                # hold where the joints came to a standstill (a safe operating stop), not at the
                # ramp's aim: a stance leg the ground kept short of it would otherwise push the
                # foot into the belt at peak torque for good and settle over seconds through the
                # soft contacts (measured 2.5 s on the treadmill, 0.5 s held where it stopped)
                st.q_final = np.clip(q_rad, self._hard_lo, self._hard_hi)
            q_ref, qd_ref, qdd_ref = st.q_final, 0.0 * st.v0, 0.0 * st.v0
        else:
            x = max(x, 0.0)
            x2 = x * x
            s = x2 * x * (10.0 - 15.0 * x + 6.0 * x2)
            ds = 30.0 * x2 * (1.0 - 2.0 * x + x2) / st.decel_s
            integral = x - 2.5 * x2 * x2 + 3.0 * x2 * x2 * x - x2 * x2 * x2
            q_ref = st.q0 + st.v0 * st.decel_s * integral
            np.minimum(np.maximum(q_ref, self._hard_lo), self._hard_hi, out=q_ref)
            qd_ref = st.v0 * (1.0 - s)
            qdd_ref = -st.v0 * ds
        # critically damped PD (stiffness kp, damping on m_diag) + inertia feed-forward + G(q)
        tau[:] = st.kp_nm_rad * (q_ref - q_rad) + st.kd_nm_s_rad * (qd_ref - qd_rad_s)
        tau += st.m_diag * qdd_ref
        if self.model is not None:
            tau += self.model.gravity_torque(q_rad)
