"""Therapy modes (thesis 002 §3.8, Table 5; paper 003's mirror therapy).

A mode turns the measured state and the trajectory's reference into the device torque of the
actuated joints. ``Mode.torque(state, ref, dt_s)`` returns a view of the mode's buffer.

- `PassiveMode`: the controller tracks the trajectory (patient relaxed).
- `ActiveMode`: transparent — the device cancels its own gravity, friction and (part of) its
  reflected rotor inertia; the patient leads.
- `ActiveAssistMode`: assist-as-needed. No correction inside a tolerance band around the
  reference; outside it the controller pulls back, weighted by the guidance (0–100 %, like
  Lokomat's guidance force: 100 % = position control, 0 % = transparent). With ``adaptive``,
  the guidance moves stride by stride: up when the stride's error outside the band was large,
  down when the patient stayed inside.
- `ActiveResistMode`: transparent plus viscous (−B·q̇) and/or elastic (−K·(q − q_rest))
  resistance set by the therapist.
- `MirrorMode`: the healthy leg's measured angles and speeds, delayed by a phase offset (0 for
  exercises, half a cycle for walking), are the affected leg's reference.

Every parameter change ramps at a bounded rate and the supervisor bounds the torque rate, so
changes during a session are smooth; `ModeCrossfade` blends the torques of two modes when the
mode itself changes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from therapy.codes import MODES
from therapy.control import Controller, ControlState, DynamicsModel, Reference
from therapy.control._base import FloatArray, clip_into
from therapy.control.laws import PID, PDGravity
from therapy.friction import StribeckFriction
from therapy.parameters import retired_spelling_error
from therapy.tracking_warning import PARAMETER_RANGES as TRACKING_WARNING_RANGES
from therapy.tracking_warning import WATCHED_MODES
from therapy.trajectories import min_jerk

_SQRT_2E = math.sqrt(2.0 * math.e)
#: Active-assist: the error beyond the band at which the controller's pull reaches the drive's
#: peak torque. The PD's own spring (Kp = I·ω², ω = 10 rad/s) is soft against a loaded limb:
#: a 10 %-strength patient's knee buckled to 53° off its reference at 100 % guidance
#: (hemiplegic-2dof, treadmill); the pull beyond the band stiffens so that it does not.
ASSIST_FULL_PULL_RAD = math.radians(15.0)


#: The numeric parameters of the modes and their accepted ranges (``mode_parameters``), with
#: the tracking-warning settings (judged from the telemetry, ``therapy.tracking_warning``).
PARAMETER_RANGES: dict[str, tuple[float, float]] = {
    "guidance_pct": (0.0, 100.0),
    "band_deg": (0.0, 30.0),
    "resistance": (0.0, 200.0),
    "stiffness_nm_per_rad": (0.0, 1000.0),
    "phase_offset": (0.0, 1.0),
    **TRACKING_WARNING_RANGES,
}
#: The unit of each of `PARAMETER_RANGES` (as the dashboard shows it).
PARAMETER_UNITS: dict[str, str] = {
    "guidance_pct": "%",
    "band_deg": "°",
    "resistance": "N·m·s/rad",
    "stiffness_nm_per_rad": "N·m/rad",
    "phase_offset": "cycles",
    "tracking_warning_deg": "°",
    "tracking_warning_hold_s": "s",
}
#: The modes each of `PARAMETER_RANGES` acts in (the tracking warnings: the watched modes).
PARAMETER_MODES: dict[str, tuple[str, ...]] = {
    "guidance_pct": ("active-assist",),
    "band_deg": ("active-assist",),
    "resistance": ("active-resist",),
    "stiffness_nm_per_rad": ("active-resist",),
    "phase_offset": ("mirror",),
    "tracking_warning_deg": tuple(m for m in MODES if m in WATCHED_MODES),
    "tracking_warning_hold_s": tuple(m for m in MODES if m in WATCHED_MODES),
}

# the ufuncs of the fused assist tick, looked up once
_absolute = np.absolute
_add, _subtract, _multiply, _exp, _tanh, _dot = (
    np.add,
    np.subtract,
    np.multiply,
    np.exp,
    np.tanh,
    np.dot,
)


class _Ramp:
    """A scalar parameter that follows its target at a bounded rate (units per second)."""

    def __init__(self, value: float, rate_per_s: float, lo: float, hi: float, name: str) -> None:
        self.name, self.lo, self.hi, self.rate = name, lo, hi, rate_per_s
        self.value = self.target = self._check(value)

    def _check(self, value: float) -> float:
        v = float(value)
        if not math.isfinite(v) or not self.lo <= v <= self.hi:
            raise ValueError(f"{self.name} must be within {self.lo}..{self.hi}, got {value}")
        return v

    def set(self, value: float) -> None:
        self.target = self._check(value)

    def step(self, dt_s: float) -> float:
        d = self.target - self.value
        if d:
            lim = self.rate * dt_s
            self.value += min(max(d, -lim), lim)
        return self.value


class Transparency:
    """Cancels the device's own dynamics: gravity of the exo links, joint friction, and a
    fraction of the reflected rotor inertia (acceleration from a filtered speed derivative)."""

    def __init__(
        self,
        n: int,
        exo_model: DynamicsModel | None = None,
        *,
        friction: Callable[[FloatArray], FloatArray] | None = None,
        armature_kgm2: FloatArray | None = None,
        inertia_fraction: float = 0.5,
        accel_cutoff_hz: float = 20.0,
    ) -> None:
        self.n = n
        self.exo_model = exo_model
        self.friction = friction
        self.armature = np.zeros(n) if armature_kgm2 is None else np.asarray(armature_kgm2, float)
        self.inertia_fraction = inertia_fraction
        self._alpha_c = 2.0 * math.pi * accel_cutoff_hz
        self._qd_prev = np.full(n, np.nan)
        self._acc = np.zeros(n)
        self._tau = np.zeros(n)
        self._tmp = np.zeros(n)
        self._inertia_gain = inertia_fraction * self.armature
        self._filter_for_dt = -1.0
        self._c_acc = np.zeros(n)  # c·acc, c = inertia_fraction · armature (fast path)
        self._g_qd_prev = np.full(n, np.nan)  # c·(a/dt)·q̇ of the last tick
        self._keep = 0.0  # 1 − a
        self._a_per_dt = 0.0  # a / dt
        owner = getattr(friction, "__self__", None)
        self._stribeck = (
            _StribeckInPlace(owner)
            if isinstance(owner, StribeckFriction)
            and getattr(friction, "__func__", None) is StribeckFriction.torque_nm
            and owner.n == n
            else None
        )

    def reset(self) -> None:
        self._qd_prev.fill(np.nan)
        self._acc.fill(0.0)
        self._g_qd_prev.fill(np.nan)
        self._c_acc.fill(0.0)

    def compute(self, state: ControlState, dt_s: float) -> FloatArray:
        tau = self._tau
        qd = state.qd_rad_s
        fast = self._stribeck
        if self.exo_model is not None:
            tau[...] = self.exo_model.gravity_torque(state.q_rad)
        else:
            tau.fill(0.0)
        if fast is not None and self.inertia_fraction:
            if dt_s != self._filter_for_dt:
                self._set_filter(dt_s)
                fast.set_extra_row(self._inertia_gain * self._a_per_dt)
            # friction, and c·(a/dt)·q̇ for the inertia filter, from one product
            g_qd = fast.add_to(qd, tau)
            # c·acc = (1 − a)·c·acc + c·(a/dt)·(q̇ − q̇_prev): the filter on c·acc directly
            cacc, prev = self._c_acc, self._g_qd_prev
            if math.isnan(prev[0]):
                prev[...] = g_qd
            cacc *= self._keep
            cacc += g_qd
            cacc -= prev
            prev[...] = g_qd
            tau += cacc
            return tau
        if fast is not None:
            fast.add_to(qd, tau)
        elif self.friction is not None:
            tau += self.friction(qd)
        if self.inertia_fraction:
            self._filtered_acc(qd, dt_s)
            np.multiply(self._inertia_gain, self._acc, out=self._tmp)
            tau += self._tmp
        return tau

    def _set_filter(self, dt_s: float) -> None:
        a = min(self._alpha_c * dt_s, 1.0)
        self._keep, self._a_per_dt, self._filter_for_dt = 1.0 - a, a / dt_s, dt_s

    def _filtered_acc(self, qd: FloatArray, dt_s: float) -> None:
        """acc += a·((q̇ − q̇_prev)/dt − acc), i.e. acc = (1 − a)·acc + (a/dt)·(q̇ − q̇_prev)."""
        prev = self._qd_prev
        if math.isnan(prev[0]):
            prev[...] = qd
        if dt_s != self._filter_for_dt:
            self._set_filter(dt_s)
        d, acc = self._tmp, self._acc
        np.subtract(qd, prev, out=d)
        d *= self._a_per_dt
        acc *= self._keep
        acc += d
        prev[...] = qd


class _StribeckInPlace:
    """`StribeckFriction.torque_nm` (paper 002 (56)–(58)) into preallocated buffers, with its
    constants folded: A·e^(−x²)·x + T_C·tanh(ω/ω_Coul) + f·ω, x = ω/ω_St. One extra row of
    the same product gives the caller ``extra ∘ ω``."""

    def __init__(self, fr: StribeckFriction) -> None:
        n = int(np.size(fr.t_brk))
        one = np.ones(n)
        # rows: x = ω/ω_St, y = ω/ω_Coul, f·ω, −x, extra·ω
        self._scale = np.stack(
            [one / fr.w_st, one / fr.w_coul, one * fr.f, -one / fr.w_st, np.zeros(n)]
        )
        self._gain = np.stack([_SQRT_2E * (fr.t_brk - fr.t_c) * one, fr.t_c * one])
        self._terms = np.zeros((5, n))
        self._x, self._y, self._v, self._nx, self._extra = (self._terms[i] for i in range(5))
        self._xy = self._terms[:2]
        self._e = np.zeros(n)

    def set_extra_row(self, extra: FloatArray) -> None:
        self._scale[4] = extra

    def gained_into(self, w: FloatArray, out2: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The two nonlinear terms at speeds ``w``, [A·e^(−x²)·x; T_C·tanh(y)], into the (2, n)
        ``out2`` (any strides: the fused assist writes them between the PD rows); returns the
        views (f ∘ w, extra ∘ w)."""
        x, e = self._x, self._e
        np.multiply(w, self._scale, out=self._terms)
        np.multiply(x, self._nx, out=e)
        np.exp(e, out=e)
        x *= e
        np.tanh(self._y, out=self._y)
        np.multiply(self._xy, self._gain, out=out2)
        return self._v, self._extra

    def add_to(self, w: FloatArray, out: FloatArray) -> FloatArray:
        """``out`` += friction torque at speeds ``w``; returns ``extra ∘ w`` (a view)."""
        x, y, e = self._x, self._y, self._e
        np.multiply(w, self._scale, out=self._terms)
        np.multiply(x, self._nx, out=e)
        np.exp(e, out=e)
        x *= e
        np.tanh(y, out=y)
        self._xy *= self._gain
        out += x
        out += y
        out += self._v
        return self._extra


class Mode:
    """Base of the therapy modes."""

    name = "mode"

    def __init__(self, n: int) -> None:
        self.n = n
        self._tau = np.zeros(n)
        self.guidance_pct = 100.0

    def reset(self) -> None:
        self._tau.fill(0.0)

    def set_parameter(self, name: str, value: Any) -> None:
        raise ValueError(f"mode {self.name} has no parameter {name!r}")

    def update_reference(
        self, t_s: float, q_all: FloatArray, qd_all: FloatArray, ref: Reference, dt_s: float
    ) -> None:
        """Modes that make their own reference (mirror) write it here; others leave it."""

    def on_stride(self, stride: int) -> None:
        """Called by the loop when the trajectory enters a new stride/repetition."""

    #: True for modes that make their own reference each tick (no block of references).
    makes_reference = False

    @property
    def block_controller(self) -> Any:
        """The controller that takes `prepare_block` feed-forward, if any."""
        if self.makes_reference:  # its reference is only known tick by tick
            return None
        ctrl = getattr(self, "controller", None)
        return ctrl if getattr(ctrl, "wants_block", False) else None

    def torque(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        raise NotImplementedError


class PassiveMode(Mode):
    name = "passive"

    def __init__(self, controller: Controller) -> None:
        super().__init__(controller.n)
        self.controller = controller

    def reset(self) -> None:
        super().reset()
        self.controller.reset()

    def torque(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        return self.controller.compute(state, ref, dt_s)


class ActiveMode(Mode):
    name = "active"

    def __init__(self, transparency: Transparency) -> None:
        super().__init__(transparency.n)
        self.transparency = transparency
        self.guidance_pct = 0.0

    def reset(self) -> None:
        super().reset()
        self.transparency.reset()

    def torque(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        return self.transparency.compute(state, dt_s)


class ActiveAssistMode(Mode):
    """τ = (1 − g)·τ_transparent + g·τ_controller(reference pulled to the band's edge)."""

    name = "active-assist"

    def __init__(
        self,
        controller: Controller,
        transparency: Transparency,
        *,
        guidance_pct: float = 100.0,
        band_rad: float = math.radians(5.0),
        adaptive: bool = True,
        guidance_min_pct: float = 0.0,
        guidance_max_pct: float = 100.0,
        step_pct: float = 5.0,
        target_error_rad: float | None = None,
        guidance_rate_pct_s: float = 20.0,
        full_pull_rad: float = ASSIST_FULL_PULL_RAD,
    ) -> None:
        super().__init__(controller.n)
        self.controller = controller
        self.transparency = transparency
        self._g = _Ramp(guidance_pct, guidance_rate_pct_s, 0.0, 100.0, "guidance_pct")
        self._band = _Ramp(band_rad, math.radians(10.0), 0.0, math.radians(30.0), "band_rad")
        self.adaptive = adaptive
        if not 0.0 <= guidance_min_pct <= guidance_max_pct <= 100.0:
            raise ValueError("guidance_min_pct ≤ guidance_max_pct within 0..100 required")
        self.g_min, self.g_max, self.step_pct = guidance_min_pct, guidance_max_pct, step_pct
        self.target_error_rad = target_error_rad
        self.guidance_pct = guidance_pct
        self._ref = Reference.zeros(self.n)
        self._e = np.zeros(self.n)
        self._e_in = np.zeros(self.n)
        self._excess = np.zeros(self.n)
        self._stride_err2 = 0.0
        self._stride_ticks = 0
        self.stride_errors_rad: list[float] = []  # RMS error outside the band, per stride
        self._assist = np.zeros(self.n)
        self._g_last = 0.0
        # the band as ±vectors (a ufunc with an array operand costs less than with a scalar),
        # refreshed only when the band moves
        self._band_hi, self._band_lo = np.zeros(self.n), np.zeros(self.n)
        self._band_for = math.nan
        # assist-as-needed: beyond the band the pull grows faster than the PD's spring, as
        # Kp·e + K2·e·|e| (e the error beyond the band), K2 such that the pull reaches the
        # drive's peak torque at `full_pull_rad`; the controller sees it as its reference pulled
        # a further (K2/Kp)·e·|e| (controllers with a torque-per-radian Kp: PD, PID)
        self.full_pull_rad = float(full_pull_rad)
        self._k2_nm = np.zeros(self.n)
        kp = getattr(controller, "kp", None)
        if self.full_pull_rad > 0.0 and kp is not None and isinstance(controller, (PDGravity, PID)):
            kp_arr = np.broadcast_to(np.asarray(kp, float), (self.n,))
            ef = self.full_pull_rad
            self._k2_nm = np.maximum(controller.tau_limit_nm - kp_arr * ef, 0.0) / (ef * ef)
        self._shift_per_e2 = np.divide(
            self._k2_nm,
            np.broadcast_to(np.asarray(kp if kp is not None else 1.0, float), (self.n,)),
            out=np.zeros(self.n),
            where=self._k2_nm > 0.0,
        )
        self._stiffen = bool(np.any(self._k2_nm > 0.0))
        self._e2 = np.zeros(self.n)
        self._fused = _FusedAssist.for_pair(controller, transparency)
        if self._fused is not None:
            self._fused.k2_nm = self._k2_nm if self._stiffen else None

    def reset(self) -> None:
        super().reset()
        self.controller.reset()
        self.transparency.reset()
        if self._fused is not None:
            self._fused.reset()

    @property
    def assist_tau_nm(self) -> FloatArray:
        """The last tick's assistance, g·(τ_controller − τ_transparent) (N·m, a copy)."""
        f = self._fused
        if f is not None and f.used:
            return self._g_last * (f.tau_c - f.tau_t)
        return self._assist.copy()

    def set_parameter(self, name: str, value: Any) -> None:
        if name == "guidance_pct":
            self._g.set(value)
        elif name == "band_deg":
            self._band.set(math.radians(float(value)))
        elif name == "adaptive":
            self.adaptive = bool(value)
        else:
            super().set_parameter(name, value)

    def on_stride(self, stride: int) -> None:
        if self._stride_ticks == 0:
            return
        rms = math.sqrt(self._stride_err2 / self._stride_ticks)
        self.stride_errors_rad.append(rms)
        self._stride_err2, self._stride_ticks = 0.0, 0
        if not self.adaptive:
            return
        target = (
            self.target_error_rad if self.target_error_rad is not None else 0.3 * self._band.value
        )
        g = self._g.target + (self.step_pct if rms > target else -self.step_pct)
        self._g.set(min(max(g, self.g_min), self.g_max))

    def torque(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        gr, br = self._g, self._band  # (a settled ramp is read, not stepped: no call)
        g = (gr.value if gr.value == gr.target else gr.step(dt_s)) / 100.0
        band = br.value if br.value == br.target else br.step(dt_s)
        self.guidance_pct = 100.0 * g
        fused = self._fused
        x, r = state.stacked, ref.q_qd
        if fused is not None and x is not None and r is not None:
            if band != self._band_for:
                self._band_hi.fill(band)
                self._band_lo.fill(-band)
                self._band_for = band
            tau = self._tau
            err2 = fused.torque(x, r, state, dt_s, g, self._band_hi, self._band_lo, tau)
            self._stride_err2 += err2 / self.n
            self._stride_ticks += 1
            self._g_last = g
            return tau
        if fused is not None:
            fused.used = False
        e, inside, excess = self._e, self._e_in, self._excess
        np.subtract(ref.q_rad, state.q_rad, out=e)
        np.minimum(e, band, out=inside)
        np.maximum(inside, -band, out=inside)
        # the controller sees only the error beyond the band: its reference is pulled to the
        # band's edge (same velocity and acceleration)
        mine = self._ref
        np.subtract(ref.q_rad, inside, out=mine.q_rad)
        if ref.stacked is not None and mine.stacked is not None:
            mine.stacked[1:] = ref.stacked[1:]
        else:
            mine.qd_rad_s[...] = ref.qd_rad_s
            mine.qdd_rad_s2[...] = ref.qdd_rad_s2
        np.subtract(e, inside, out=excess)  # error outside the band
        if self._stiffen:  # the pull grows beyond the band (see __init__)
            e2 = self._e2
            np.abs(excess, out=e2)
            e2 *= excess
            e2 *= self._shift_per_e2
            mine.q_rad += e2
        self._stride_err2 += float(excess.dot(excess)) / self.n
        self._stride_ticks += 1
        tau_c = self.controller.compute(state, mine, dt_s)
        tau_t = self.transparency.compute(state, dt_s)
        assist = self._assist
        np.subtract(tau_c, tau_t, out=assist)
        assist *= g
        np.add(tau_t, assist, out=self._tau)
        return self._tau


class _FusedAssist:
    """`ActiveAssistMode`'s tick for its usual pair — a `PDGravity` controller and a
    `Transparency` on the in-place Stribeck friction with the inertia filter — on the rows of
    one slab: the same law in ~20 ufunc calls instead of ~40 (each costs ~0.3 µs on 14 joints).

    - The inertia filter runs on h = c·acc − c·(a/dt)·ω instead of c·acc: with
      c·acc_k = (1 − a)·c·acc_{k−1} + c·(a/dt)·(ω_k − ω_{k−1}) this is
      h_k = (1 − a)·h_{k−1} − a·c·(a/dt)·ω_{k−1}, and f·ω + c·acc = (f + c·a/dt)·ω + h: both
      speed terms come from the friction's product, and no previous speed is kept.
    - One product of [h; e_out; ė; x·e^(−x²); tanh y] with [1 − a; Kp; Kd; A; T_C] gives every
      gained term, (1 − a)·h for the next tick's filter included.
    - τ = g·τ_controller + (1 − g)·(transparent terms) is one product of a coefficient vector
      with a block of rows (the friction's intermediate rows in it weigh 0).

    Slab rows (``_z``): 0 (1 − a)·h, 1 Kp·e_out then the controller's torque before its clip,
    2 Kd·ė then τ_controller, 3 A·x·e^(−x²),
    4 T_C·tanh y, 5 G_exo, 6 (f + c·a/dt)·ω, 7 x = ω/ω_St, 8 y = ω/ω_Coul, 9 −x,
    10 −a·c·(a/dt)·ω, 11 h, 12 e_out, 13 ė, 14 x·e^(−x²), 15 tanh y.

    Differences from the plain path are rounding only (sums in another order; the PD error
    beyond the band is (q_ref − q) − clip(q_ref − q), exactly 0 inside the band); the mode's
    test checks that both paths agree on random input.
    """

    @classmethod
    def for_pair(cls, controller: Controller, transparency: Transparency) -> _FusedAssist | None:
        tr = transparency
        if (
            type(controller) is PDGravity
            and tr._stribeck is not None
            and tr.inertia_fraction
            and controller.n == tr.n
        ):
            return cls(controller, tr)
        return None

    def __init__(self, controller: PDGravity, transparency: Transparency) -> None:
        n = controller.n
        self.ctrl, self.tr = controller, transparency
        fr = transparency._stribeck
        assert fr is not None
        z = self._z = np.zeros((16, n))
        controller._unclipped = z[1]  # its saturation flags come from this path's torque
        # the friction's product: ω times rows [(f + c·a/dt), 1/ω_St, 1/ω_Coul, −1/ω_St,
        # −a·c·(a/dt)] (the dt-dependent ones set by `_set_dt`)
        self._scale = np.zeros((5, n))
        self._scale[1:3] = fr._scale[:2]
        self._scale[3] = fr._scale[3]
        self._f = fr._scale[2].copy()
        # gains of rows 11–15: [1 − a (set by `_set_dt`); Kp; Kd; A; T_C]
        self._gain = np.concatenate([np.zeros((1, n)), controller._k2, fr._gain])
        self._neg_cad = np.zeros(n)  # −c·(a/dt): h of the first tick is −c·(a/dt)·ω
        self._coef = np.zeros(10)  # rows 2–11: [g, (1 − g) × 4, 0 × 4, 1 − g]
        self._coef_for = math.nan
        self._primed = False
        self._dt_for = -1.0
        self._dt_changed = False  # `_set_dt` made this tick's h already
        self.used = False  # the last tick took this path
        self.k2_nm: FloatArray | None = None  # the growing pull beyond the band (the mode's)
        self._e2 = np.zeros(n)
        # views made once (unpacked per tick: one lookup instead of ~20)
        self._views = (
            z[12:14],  # [e; ė] ← r − x
            z[12],  # e
            np.zeros(n),  # scratch: the band-clipped error, |τ_c|
            z[6:11],  # the friction's product
            z[7],  # x
            z[9],  # −x
            np.zeros(n),  # −x², then e^(−x²)
            z[14],  # x·e^(−x²)
            z[8],  # y
            z[15],  # tanh y
            z[11:16],  # the gained product's input ...
            z[0:5],  # ... and output
            z[1],  # Kp·e_out → the controller's torque before its clip
            z[2],  # Kd·ė → τ_controller
            z[5],  # G_exo
            z[2:12],  # the blend's rows
            z[0],  # (1 − a)·h
            z[10],  # −a·c·(a/dt)·ω
            z[11],  # h
        )

    @property
    def tau_c(self) -> FloatArray:
        """The controller's (saturated) torque of the last tick (a view)."""
        return self._z[2]

    @property
    def tau_t(self) -> FloatArray:
        """The transparent torque of the last tick (a new array)."""
        z = self._z
        return z[3] + z[4] + z[5] + z[6] + z[11]

    def reset(self) -> None:
        self._primed = False
        self._dt_changed = False

    def _set_dt(self, dt_s: float) -> None:
        tr = self.tr
        keep_old = float(self._gain[0, 0])
        tr._set_filter(dt_s)
        cad = tr._inertia_gain * tr._a_per_dt  # c·(a/dt)
        a = 1.0 - tr._keep
        self._gain[0] = tr._keep
        self._scale[0] = self._f + cad
        self._scale[4] = -a * cad
        np.negative(cad, out=self._neg_cad)
        if self._primed:  # h of the coming tick from the last one's, with the new constant a
            z = self._z
            z[11] = tr._keep * z[11] + (a / (1.0 - keep_old)) * z[10]
            self._dt_changed = True
        self._dt_for = dt_s

    def torque(
        self,
        x: FloatArray,
        r: FloatArray,
        state: ControlState,
        dt_s: float,
        g: float,
        band_hi: FloatArray,
        band_lo: FloatArray,
        out: FloatArray,
    ) -> float:
        """``out`` = g·τ_controller(error beyond ``band_lo..band_hi``) + (1 − g)·τ_transparent,
        from the stacked state ``x`` = [q; q̇] and reference ``r`` = [q_ref; q̇_ref]
        (``state.stacked``, ``ref.q_qd``); returns the squared norm of the error beyond the
        band (the stride statistic)."""
        (
            err, e, tmp, terms, xs, nx, expo, xe, ys, tanh_y,
            b, gained, kp_e, tc, gx, blend, keep_h, w_next, h,
        ) = self._views  # fmt: skip
        # (outputs passed positionally and ufuncs bound to locals: ~30 ns a call less)
        mul, add = _multiply, _add
        self.used = True
        _subtract(r, x, err)
        clip_into(e, band_lo, band_hi, tmp)
        e -= tmp  # the error beyond the band: the reference pulled to the band's edge
        err2 = float(e.dot(e))
        qd = state.qd_rad_s
        if dt_s != self._dt_for:
            self._set_dt(dt_s)
        if not self._primed:  # c·acc starts at 0 (Transparency: the first ω_prev is ω)
            mul(qd, self._neg_cad, h)
            self._primed = True
        elif self._dt_changed:
            self._dt_changed = False
        else:  # h of this tick from the last one's (rows 0 and 10 still hold them)
            add(keep_h, w_next, h)
        # friction (paper 002 (56)–(58)): A·e^(−x²)·x + T_C·tanh(y) + f·ω
        mul(qd, self._scale, terms)
        mul(xs, nx, expo)
        _exp(expo, expo)
        mul(xs, expo, xe)
        _tanh(ys, tanh_y)
        mul(b, self._gain, gained)
        k2 = self.k2_nm
        if k2 is not None:  # + K2·e·|e| beyond the band (ActiveAssistMode)
            e2 = self._e2
            _absolute(e, e2)
            e2 *= e
            e2 *= k2
            kp_e += e2
        q = state.q_rad
        ctrl = self.ctrl
        add(kp_e, tc, kp_e)  # Kp·e_out + Kd·ė (row 1: the torque before the clip)
        kp_e += ctrl.model.gravity_torque(q)
        exo = self.tr.exo_model
        if exo is not None:
            gx[...] = exo.gravity_torque(q)
        # the controller's saturation, into row 2 (row 1 gives ``ctrl.saturated`` on demand)
        clip_into(kp_e, ctrl._neg_limit, ctrl.tau_limit_nm, tc)
        c = self._coef
        if g != self._coef_for:
            c[:5] = 1.0 - g
            c[0] = g
            c[9] = 1.0 - g
            self._coef_for = g
        _dot(c, blend, out)
        return err2


class ActiveResistMode(Mode):
    """τ = τ_transparent − B·q̇ − K·(q − q_rest): the patient works against the device."""

    name = "active-resist"

    def __init__(
        self,
        transparency: Transparency,
        *,
        viscous_nm_s_per_rad: float = 5.0,
        stiffness_nm_per_rad: float = 0.0,
        q_rest_rad: FloatArray | None = None,
        rate_per_s: float = 20.0,
    ) -> None:
        super().__init__(transparency.n)
        self.transparency = transparency
        self._b = _Ramp(viscous_nm_s_per_rad, rate_per_s, 0.0, 200.0, "resistance")
        self._k = _Ramp(stiffness_nm_per_rad, 5.0 * rate_per_s, 0.0, 1000.0, "stiffness_nm_per_rad")
        self.q_rest = np.zeros(self.n) if q_rest_rad is None else np.asarray(q_rest_rad, float)
        self.guidance_pct = 0.0
        self._tmp = np.zeros(self.n)

    def reset(self) -> None:
        super().reset()
        self.transparency.reset()

    def set_parameter(self, name: str, value: Any) -> None:
        if name == "resistance":
            self._b.set(value)
        elif name == "stiffness_nm_per_rad":
            self._k.set(value)
        else:
            super().set_parameter(name, value)

    def torque(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        b, k = self._b.step(dt_s), self._k.step(dt_s)
        tau = self._tau
        np.multiply(state.qd_rad_s, -b, out=tau)
        tau += self.transparency.compute(state, dt_s)
        if k:
            np.subtract(state.q_rad, self.q_rest, out=self._tmp)
            self._tmp *= k
            tau -= self._tmp
        return tau


class MirrorMode(Mode):
    """The affected leg follows the healthy leg's measured motion, delayed by a phase offset.

    ``pairs``: (actuated index of an affected joint, device index of its healthy twin).
    Actuated joints without a twin (the healthy leg, when it is actuated) are transparent.
    The mirrored reference blends in from the affected leg's own pose over ``blend_s``.
    """

    name = "mirror"
    makes_reference = True

    def __init__(
        self,
        controller: Controller,
        transparency: Transparency,
        pairs: Sequence[tuple[int, int]],
        *,
        dt_s: float,
        period_s: float = 1.14,
        phase_offset: float = 0.0,
        blend_s: float = 1.0,
        max_delay_s: float = 5.0,
        estimate_period: bool = True,
        hip_indices: Sequence[int] = (),
    ) -> None:
        super().__init__(controller.n)
        self.controller = controller
        self.transparency = transparency
        if not pairs:
            raise ValueError("mirror mode needs an affected leg with a healthy twin")
        self.affected = np.array([a for a, _ in pairs], dtype=np.intp)
        self.healthy = np.array([h for _, h in pairs], dtype=np.intp)
        self.others = np.setdiff1d(np.arange(self.n), self.affected)
        self.dt_s = dt_s
        self._size = int(math.ceil(max_delay_s / dt_s)) + 2
        self._hist_q = np.zeros((self._size, self.affected.size))
        self._hist_qd = np.zeros((self._size, self.affected.size))
        self._count = 0
        # the delay follows the patient's own cadence (paper 003: the healthy leg's speed):
        # cycle time between successive maxima of the healthy hip's flexion
        self._period = _Ramp(period_s, 0.5, 0.3, 10.0, "period_s")
        self.estimate_period = estimate_period
        hips = [k for k, (a, _) in enumerate(pairs) if a in hip_indices] if hip_indices else []
        self._hip = hips[0] if hips else 0
        self._qd_hip_prev: float | None = None
        self._above = False
        self._last_cross_s: float | None = None
        self.measured_periods_s: list[float] = []
        self._phase = _Ramp(phase_offset, 0.25, 0.0, 1.0, "phase_offset")
        self.blend_s = blend_s
        self._t0: float | None = None
        self._q0 = np.zeros(self.affected.size)
        self._qd_prev = np.zeros(self.affected.size)

    def reset(self) -> None:
        super().reset()
        self.controller.reset()
        self.transparency.reset()
        self._count = 0
        self._t0 = None

    def set_parameter(self, name: str, value: Any) -> None:
        if name == "phase_offset":
            self._phase.set(value)
        elif name == "period_s":
            self._period.set(value)
        else:
            super().set_parameter(name, value)

    def _track_cadence(self, t_s: float, hip_rad_s: float, dt_s: float) -> None:
        """Cycle time between maxima of healthy hip flexion: the hip speed crossing zero
        downward (after exceeding +0.3 rad/s), interpolated between the two ticks."""
        prev = self._qd_hip_prev
        self._qd_hip_prev = hip_rad_s
        if prev is None:
            return
        if hip_rad_s > 0.3:
            self._above = True
        elif self._above and prev > 0.0 >= hip_rad_s:
            self._above = False
            t_cross = t_s - dt_s * (-hip_rad_s) / (prev - hip_rad_s) if prev != hip_rad_s else t_s
            if self._last_cross_s is not None:
                period = t_cross - self._last_cross_s
                if 0.5 <= period <= 4.0:
                    self.measured_periods_s.append(period)
                    self._period.set(period)
            self._last_cross_s = t_cross

    @property
    def delay_s(self) -> float:
        return self._phase.value * self._period.value

    def update_reference(
        self, t_s: float, q_all: FloatArray, qd_all: FloatArray, ref: Reference, dt_s: float
    ) -> None:
        self._period.step(dt_s)
        self._phase.step(dt_s)
        if self.estimate_period:
            self._track_cadence(t_s, float(qd_all[self.healthy[self._hip]]), dt_s)
        i = self._count % self._size
        self._hist_q[i] = q_all[self.healthy]
        self._hist_qd[i] = qd_all[self.healthy]
        self._count += 1
        lag = min(int(round(self.delay_s / self.dt_s)), self._size - 3, self._count - 1)
        # discrete-consistent reference from the recorded samples (see therapy.loop): with a
        # delay of ≥ 1 tick the next sample is known, else backward differences
        size, dt = self._size, self.dt_s
        c = self._count - 1
        j = (c - lag) % size
        if lag >= 1 and self._count > lag + 1:
            qn, q0, qp = self._hist_q[(j + 1) % size], self._hist_q[j], self._hist_q[(j - 1) % size]
            mq, mqd, mqdd = q0, (q0 - qp) / dt, (qn - 2.0 * q0 + qp) / (dt * dt)
        elif self._count > lag + 2:
            q0, qp, qpp = (
                self._hist_q[j],
                self._hist_q[(j - 1) % size],
                self._hist_q[(j - 2) % size],
            )
            mq, mqd, mqdd = q0, (q0 - qp) / dt, (q0 - 2.0 * qp + qpp) / (dt * dt)
        else:
            mq, mqd, mqdd = self._hist_q[j], self._hist_qd[j], 0.0 * self._hist_qd[j]
        if self._t0 is None:
            self._t0 = t_s
            self._q0[:] = ref.q_rad[self.affected]
        s, ds, dds = min_jerk((t_s - self._t0) / self.blend_s)
        ds /= self.blend_s
        dds /= self.blend_s**2
        d = mq - self._q0
        ref.q_rad[self.affected] = self._q0 + s * d
        ref.qd_rad_s[self.affected] = s * mqd + ds * d
        ref.qdd_rad_s2[self.affected] = s * mqdd + 2.0 * ds * mqd + dds * d

    def torque(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        tau = self._tau
        tau[:] = self.controller.compute(state, ref, dt_s)
        if self.others.size:
            tau[self.others] = self.transparency.compute(state, dt_s)[self.others]
        return tau


class ModeCrossfade:
    """Blends the torque of the outgoing mode into the incoming one over ``duration_s``."""

    def __init__(self, old: Mode, new: Mode, duration_s: float = 1.0) -> None:
        self.old, self.new, self.duration_s = old, new, max(duration_s, 1e-3)
        self.t_s = 0.0
        self._tau = np.zeros(new.n)

    @property
    def done(self) -> bool:
        return self.t_s >= self.duration_s

    def torque(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        self.t_s += dt_s
        w = min_jerk(self.t_s / self.duration_s)[0]
        tau_old = self.old.torque(state, ref, dt_s)
        self._tau[:] = tau_old
        self._tau *= 1.0 - w
        self._tau += w * self.new.torque(state, ref, dt_s)
        return self._tau


def mirror_pairs(
    joint_names: Sequence[str], actuated_joint_names: Sequence[str], affected_side: str
) -> list[tuple[int, int]]:
    """(actuated index of the affected joint, device index of the healthy twin)."""
    if affected_side not in ("left", "right"):
        raise ValueError(f"mirror mode needs affected_side left or right, got {affected_side!r}")
    healthy = "left" if affected_side == "right" else "right"
    dev = {n: i for i, n in enumerate(joint_names)}
    out = []
    for i, name in enumerate(actuated_joint_names):
        side, _, joint = name.partition("_")
        twin = f"{healthy}_{joint}"
        if side == affected_side and twin in dev:
            out.append((i, dev[twin]))
    return out


def mode_parameters(mode: str, params: Mapping[str, Any]) -> dict[str, Any]:
    """Validate and normalise the therapist's parameters of a mode (ValueError naming a field)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    out: dict[str, Any] = {}
    for key, value in params.items():
        retired = retired_spelling_error(key)
        if retired is not None:
            raise ValueError(retired)
        if key in PARAMETER_RANGES:
            lo, hi = PARAMETER_RANGES[key]
            try:
                v = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"{key} must be a number, got {value!r}") from None
            if not math.isfinite(v) or not lo <= v <= hi:
                raise ValueError(f"{key} must be within {lo}..{hi}, got {value}")
            out[key] = v
        else:
            out[key] = value
    return out
