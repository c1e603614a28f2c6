"""The simulated patient inside the exoskeleton: voluntary torques, intent, spasticity, fatigue.

Voluntary torque per joint is a PD pull toward the patient's *intent* (a reference trajectory
delayed by a phase lag, plus smooth seeded variability), saturated at the patient's maximal
voluntary torque × strength. Spasticity is a velocity-dependent resistance above a stretch-
reflex threshold (a "catch", as felt in a Modified-Ashworth examination). Fatigue lowers the
strength with accumulated effort. Everything random draws from one seeded generator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

Float = NDArray[np.float64]

#: Maximal voluntary joint torque per kg body mass (N·m/kg), a healthy adult, isometric
#: (orders of magnitude from dynamometry: hip/knee ≈ 2–3, ankle ≈ 1.5–2 N·m/kg).
MAX_TORQUE_NM_PER_KG: dict[str, float] = {
    "hip_flexion": 2.0,
    "knee_flexion": 2.0,
    "ankle_dorsiflexion": 1.5,
    "hip_abduction": 1.5,
    "hip_rotation": 0.6,
    "shank_rotation": 0.3,
    "ankle_pronation": 0.4,
    "knee_displacement": 0.0,  # passive: follows the knee angle
}
#: Stiffness of the voluntary PD pull: the torque saturates at ≈ 0.25 rad of error.
_ERROR_AT_SATURATION_RAD = 0.25
#: Rough inertia each joint drives (kg·m² per kg body mass) for the damping ratio.
_INERTIA_PER_KG: dict[str, float] = {
    "hip_flexion": 0.02,
    "knee_flexion": 0.006,
    "ankle_dorsiflexion": 0.0008,
    "hip_abduction": 0.02,
    "hip_rotation": 0.003,
    "shank_rotation": 0.0008,
    "ankle_pronation": 0.0004,
    "knee_displacement": 0.0,
}
SPASTIC_THRESHOLD_RAD_S = 0.4  # stretch-reflex velocity threshold
SPASTIC_GAIN_FRAC_PER_RAD_S = 0.4  # resistance, fraction of max torque per rad/s above it


class Intent(Protocol):
    def sample_into(self, t_s: float, q: Float, qd: Float, qdd: Float) -> None: ...


class HoldPose:
    """Intent that holds a fixed pose."""

    def __init__(self, q_rad: Float) -> None:
        self._q = np.array(q_rad, dtype=float)

    def sample_into(self, t_s: float, q: Float, qd: Float, qdd: Float) -> None:
        q[:] = self._q
        qd[:] = 0.0
        qdd[:] = 0.0


class RecordedIntent:
    """Intent from a recording: joint angles ``q_rad`` (T, n) at times ``t_s`` (T,), linearly
    interpolated (held at the ends); velocity from the samples' finite differences."""

    def __init__(self, t_s: Float, q_rad: Float, *, loop: bool = False) -> None:
        t = np.asarray(t_s, dtype=float)
        q = np.asarray(q_rad, dtype=float)
        if t.ndim != 1 or q.ndim != 2 or q.shape[0] != t.shape[0] or t.shape[0] < 2:
            raise ValueError("RecordedIntent needs t_s (T,) and q_rad (T, n) with T >= 2")
        if not np.all(np.diff(t) > 0) or not np.all(np.isfinite(q)):
            raise ValueError("t_s must increase and q_rad must be finite")
        self._t, self._q = t, q
        self._qd = np.gradient(q, t, axis=0)
        self.period_s = float(t[-1] - t[0]) if loop else None

    def sample_into(self, t_s: float, q: Float, qd: Float, qdd: Float) -> None:
        t = self._t
        x = t_s
        if self.period_s:
            x = t[0] + (t_s - t[0]) % self.period_s
        i = int(np.clip(np.searchsorted(t, x) - 1, 0, t.shape[0] - 2))
        w = min(max((x - t[i]) / (t[i + 1] - t[i]), 0.0), 1.0)
        q[:] = (1.0 - w) * self._q[i] + w * self._q[i + 1]
        qd[:] = (1.0 - w) * self._qd[i] + w * self._qd[i + 1]
        qdd[:] = 0.0


class OffsetIntent:
    """An intent scaled and shifted per joint: ``q = scale·q_inner + offset``."""

    def __init__(self, inner: Intent, offset_rad: Float, scale: Float | None = None) -> None:
        self.inner = inner
        self.offset_rad = np.array(offset_rad, dtype=float)
        self.scale = (
            np.ones_like(self.offset_rad) if scale is None else np.array(scale, dtype=float)
        )
        self.period_s = getattr(inner, "period_s", None)
        self._scaled = bool(np.any(self.scale != 1.0))

    def sample_into(self, t_s: float, q: Float, qd: Float, qdd: Float) -> None:
        self.inner.sample_into(t_s, q, qd, qdd)
        if self._scaled:
            q *= self.scale
            qd *= self.scale
            qdd *= self.scale
        q += self.offset_rad


def patient_gains(joint_names: Sequence[str], mass_kg: float) -> tuple[Float, Float, Float]:
    """(max voluntary torque N·m, kp N·m/rad, kd N·m·s/rad) per device joint."""
    leg = [name.split("_", 1)[1] for name in joint_names]
    max_torque = np.array([MAX_TORQUE_NM_PER_KG.get(j, 0.5) * mass_kg for j in leg])
    kp = max_torque / _ERROR_AT_SATURATION_RAD
    inertia = np.array([_INERTIA_PER_KG.get(j, 0.001) * mass_kg for j in leg])
    kd = 2.0 * 0.8 * np.sqrt(kp * inertia)
    return max_torque, kp, kd


class SimulatedPatient:
    """Voluntary torque of the patient on each device joint.

    ``torque_nm(t, q, qd)`` is the whole model in numpy (the reference). The simulator runs the
    PD part inside MuJoCo instead (one position-servo actuator per joint: ``ctrl_ref(t)`` is its
    target, gains × strength, force range ± max torque × strength) and adds only the extras
    (spasticity, noise: ``extra_torque_nm``) and fatigue (``fatigue_step``) from Python.
    """

    def __init__(
        self,
        joint_names: Sequence[str],
        mass_kg: float,
        *,
        intent: Intent | None,
        strength: Float,
        spasticity: Float,
        rng: np.random.Generator,
        phase_lag_s: float = 0.0,
        variability_rad: float = 0.0,
        fatigue_per_min: float = 0.0,
        torque_noise_nm: float = 0.0,
        dt_s: float = 0.001,
        blend_in_s: float = 0.0,
        q_start_rad: Float | None = None,
    ) -> None:
        self.joint_names = tuple(joint_names)
        n = len(self.joint_names)
        # start walking from the initial pose: a quintic blend from q_start into the intent
        self.blend_in_s = max(float(blend_in_s), 0.0)
        self._q_start = np.zeros(n) if q_start_rad is None else np.array(q_start_rad, dtype=float)
        self._qb = np.zeros(n)
        self._qdb = np.zeros(n)
        self.max_torque_nm, self.kp, self.kd = patient_gains(self.joint_names, mass_kg)
        self._kd_kp = np.divide(self.kd, self.kp, out=np.zeros(n), where=self.kp > 0)
        self._ctrl = np.zeros(n)
        self.intent = intent
        self.strength0 = np.clip(np.asarray(strength, dtype=float), 0.0, 1.0)
        self.spasticity = np.clip(np.asarray(spasticity, dtype=float), 0.0, 1.0)
        self.rng = rng
        self.phase_lag_s = float(phase_lag_s)
        self.variability_rad = float(variability_rad)
        self.fatigue_per_min = float(fatigue_per_min)
        self.torque_noise_nm = float(torque_noise_nm)
        self.dt_s = float(dt_s)
        # state and scratch (preallocated: this runs every tick)
        self.effort_min = np.zeros(n)
        self.strength = self.strength0.copy()
        self._qr = np.zeros(n)
        self._qdr = np.zeros(n)
        self._qddr = np.zeros(n)
        self._var = np.zeros(n)
        self._tau = np.zeros(n)
        self._tmp = np.zeros(n)
        tau_c = 0.3  # s, correlation time of the variability (Ornstein–Uhlenbeck)
        self._ou_a = math.exp(-self.dt_s / tau_c)
        self._ou_b = self.variability_rad * math.sqrt(1.0 - self._ou_a**2)
        self._spas_gain = SPASTIC_GAIN_FRAC_PER_RAD_S * self.max_torque_nm * self.spasticity
        self._has_spas = bool(np.any(self._spas_gain > 0))
        self._neg_max = -self.max_torque_nm
        self._tabulate()

    def _tabulate(self) -> None:
        """A periodic intent (gait) is sampled once per control period over one stride, so the
        1 kHz loop reads a row instead of evaluating the Fourier series (±dt/2 in phase)."""
        self._table_q: Float | None = None
        self._table_qd: Float | None = None
        period = getattr(self.intent, "period_s", None)
        if self.intent is None or not period or not math.isfinite(period):
            return
        rows = int(round(period / self.dt_s))
        if rows < 2 or rows > 20000:
            return
        n = len(self.joint_names)
        tq, tqd = np.empty((rows, n)), np.empty((rows, n))
        scratch = np.empty(n)
        for i in range(rows):
            self.intent.sample_into(i * period / rows, tq[i], tqd[i], scratch)
        self._table_q, self._table_qd = tq, tqd
        self._table_ctrl = tq + self._kd_kp * tqd
        self._period = float(period)
        self._rows = rows

    def reference(self, t_s: float) -> tuple[Float, Float]:
        """The patient's intended pose and velocity at ``t_s`` (with lag and variability),
        blended in from the start pose over ``blend_in_s``."""
        qr, qdr = self._reference_raw(t_s)
        if self.intent is not None and t_s < self.blend_in_s:
            return self._blended(t_s, qr, qdr)
        return qr, qdr

    def _reference_raw(self, t_s: float) -> tuple[Float, Float]:
        if self.intent is None:
            return self._qr, self._qdr
        t = max(0.0, t_s - self.phase_lag_s)
        if self._table_q is not None and self._table_qd is not None:
            i = int(round((t % self._period) / self._period * self._rows)) % self._rows
            if self._ou_b <= 0.0:
                return self._table_q[i], self._table_qd[i]  # read-only rows, no copy
            self._qr[:] = self._table_q[i]
            self._qdr[:] = self._table_qd[i]
        else:
            self.intent.sample_into(t, self._qr, self._qdr, self._qddr)
        if self._ou_b > 0.0:
            self._var *= self._ou_a
            self._var += self._ou_b * self.rng.standard_normal(self._var.shape[0])
            self._qr += self._var
        return self._qr, self._qdr

    def _blended(self, t_s: float, qr: Float, qdr: Float) -> tuple[Float, Float]:
        x = min(max(t_s / self.blend_in_s, 0.0), 1.0)
        sb = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)
        dsb = 30.0 * x * x * (1.0 - x) ** 2 / self.blend_in_s
        q0 = self._q_start
        np.subtract(qr, q0, out=self._qdb)
        self._qdb *= dsb  # ds/dt · (q_intent − q_start)
        self._qdb += sb * qdr
        np.multiply(qr, sb, out=self._qb)
        self._qb += (1.0 - sb) * q0
        return self._qb, self._qdb

    def ctrl_table(self) -> tuple[Float, float, int, float, float] | None:
        """``(table, period_s, rows, phase_lag_s, from_s)`` when ``ctrl_ref(t)`` is a row of a
        fixed table for every ``t >= from_s`` (a periodic intent without variability): row
        ``int(round(((t - lag) % period) / period * rows)) % rows``, as ``ctrl_ref`` picks it."""
        if self.intent is None or self._table_q is None or self._ou_b > 0.0:
            return None
        return (
            self._table_ctrl,
            self._period,
            self._rows,
            self.phase_lag_s,
            max(self.blend_in_s, self.phase_lag_s),
        )

    @property
    def constant_ctrl(self) -> bool:
        """``ctrl_ref(t)`` never changes: no intent, or a held pose without variability."""
        if self.intent is None:
            return True
        return isinstance(self.intent, HoldPose) and self._ou_b <= 0.0 and self.blend_in_s <= 0.0

    @property
    def has_extras(self) -> bool:
        return self._has_spas or self.torque_noise_nm > 0.0

    def ctrl_ref(self, t_s: float) -> Float:
        """Target of the joint servos: q_ref + (kd/kp)·qd_ref, so kp·(target − q) − kd·qd is
        the PD pull kp·(q_ref − q) + kd·(qd_ref − qd)."""
        if self.intent is None:
            return self._ctrl
        if self._table_q is not None and self._ou_b <= 0.0 and t_s >= self.blend_in_s:
            t = max(0.0, t_s - self.phase_lag_s)
            i = int(round((t % self._period) / self._period * self._rows)) % self._rows
            return self._table_ctrl[i]
        qr, qdr = self.reference(t_s)
        np.multiply(qdr, self._kd_kp, out=self._ctrl)
        self._ctrl += qr
        return self._ctrl

    def extra_torque_nm(self, q: Float, qd: Float) -> Float:
        """Spasticity and torque noise (added to the servo torque)."""
        tau = self._tau
        tau[:] = 0.0
        if self._has_spas:
            np.abs(qd, out=self._tmp)
            self._tmp -= SPASTIC_THRESHOLD_RAD_S
            np.maximum(self._tmp, 0.0, out=self._tmp)
            self._tmp *= np.sign(qd)
            self._tmp *= self._spas_gain
            tau -= self._tmp
        if self.torque_noise_nm > 0.0:
            tau += self.torque_noise_nm * self.rng.standard_normal(tau.shape[0])
        return tau

    def fatigue_step(self, voluntary_abs_nm: Float) -> None:
        """Accumulate effort from the voluntary torque produced; update ``strength``."""
        np.divide(voluntary_abs_nm, np.maximum(self.max_torque_nm, 1e-9), out=self._tmp)
        self.effort_min += self._tmp * (self.dt_s / 60.0)
        np.multiply(
            self.strength0,
            np.maximum(0.2, 1.0 - self.fatigue_per_min * self.effort_min),
            out=self.strength,
        )

    def torque_nm(self, t_s: float, q: Float, qd: Float) -> Float:
        tau = self._tau
        if self.intent is not None:
            qr, qdr = self.reference(t_s)
            np.subtract(qr, q, out=tau)
            tau *= self.kp
            np.subtract(qdr, qd, out=self._tmp)
            self._tmp *= self.kd
            tau += self._tmp
            np.minimum(tau, self.max_torque_nm, out=tau)
            np.maximum(tau, self._neg_max, out=tau)
            tau *= self.strength  # strength scales the whole voluntary drive
        else:
            tau[:] = 0.0
        if self._has_spas:
            # resistance to fast stretch: −g·(|qd| − v_th)⁺·sign(qd), not scaled by strength
            np.abs(qd, out=self._tmp)
            self._tmp -= SPASTIC_THRESHOLD_RAD_S
            np.maximum(self._tmp, 0.0, out=self._tmp)
            self._tmp *= np.sign(qd)
            self._tmp *= self._spas_gain
            tau -= self._tmp
        if self.fatigue_per_min > 0.0:
            # effort: minutes at full voluntary torque (of the torque produced, so a sustained
            # maximal pull decays as exp(−rate·t)); strength falls linearly with it, floor 20 %
            np.divide(np.abs(tau), np.maximum(self.max_torque_nm, 1e-9), out=self._tmp)
            self.effort_min += self._tmp * (self.dt_s / 60.0)
            np.multiply(
                self.strength0,
                np.maximum(0.2, 1.0 - self.fatigue_per_min * self.effort_min),
                out=self.strength,
            )
        if self.torque_noise_nm > 0.0:
            tau += self.torque_noise_nm * self.rng.standard_normal(tau.shape[0])
        return tau

    def describe(self) -> dict[str, Any]:
        return {
            "joint_names": self.joint_names,
            "max_torque_nm": self.max_torque_nm.tolist(),
            "strength": self.strength.tolist(),
            "spasticity": self.spasticity.tolist(),
            "phase_lag_s": self.phase_lag_s,
            "variability_rad": self.variability_rad,
            "fatigue_per_min": self.fatigue_per_min,
        }
