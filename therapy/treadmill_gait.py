"""Treadmill-adapted (belt-synchronised) gait, as Lokomat's trajectories are.

With the pelvis held by a body-weight-support frame, the normative joint curves move the
stance foot backward at an uneven speed (≈ 0.9–1.3 m/s over stance), so on a constant-speed
belt it slips, and the sliding friction (≈ μ·N at ≈ 0.9 m from the hip) saturates the hip and
knee drives. `TreadmillGait` keeps the normative swing and replaces the stance by planar leg IK
(the patient's segment lengths) so that the foot's contact point moves backward at exactly the
belt speed at belt height:

- heel contact (heel-strike pitch → flat), foot flat, then heel-off rolling over the toes; the
  contact point (heel taxel, then hallux) is fixed to the belt; the foot pitch follows a
  minimum-jerk profile (devices with an ankle) or is whatever the rigid foot gets (no ankle:
  the leg rolls over the heel, then the toes, solved by Newton on the two joints);
- quintic blends to the normative swing after toe-off and back before heel strike (the foot
  already moves at belt speed when it lands: ground-speed matching);
- the whole cycle is fitted back into a truncated Fourier series per joint (the normative
  gait's representation), so it is periodic and velocity / acceleration are analytic (C∞).

Geometry (hip frame, x forward, z up; clinical signs): knee = l₁(sin θh, −cos θh), shank angle
θh − θk, foot pitch (toes up) ψ = θh − θk + θa. The hip is held ``hip_drop_m`` below standing
height (the frame's walking height). Units: SI, radians.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from therapy.kinematics import planar_2link_ik
from therapy.trajectories import (
    DEFAULT_STRIDE_PERIOD_S,
    GAIT_SPEEDS,
    MIN_JERK_PEAK_SPEED_FACTOR,
    Blended,
    PeriodicGait,
    Trajectory,
    fourier_block,
    fourier_matrix,
    min_jerk,
)

FloatArray = NDArray[np.float64]

#: Toe-off at 60 % of the cycle (Perry; Schwartz 2008); heel strike at 0 %.
TOE_OFF_PHASE = 0.6
#: A pelvis held upright by the frame: the source's hip angle is pelvis-relative and walking
#: pelvises tilt forward ~12°, so the thigh's angle to the vertical is hip − 12° (else the
#: leading heel lands ≈ 10 cm high); +8° dorsiflexion gives the swing foot toe clearance.
UPRIGHT_PELVIS_OFFSETS_RAD: dict[str, float] = {
    "hip_flexion": math.radians(-12.0),
    "ankle_dorsiflexion": math.radians(8.0),
}
#: Contact points on the sole, as fractions of foot length from the ankle's projection (x toward
#: the toes): the heel and the hallux (the simulator's taxel layout, sim/_mjcf.py).
HEEL_CONTACT_FRAC = -0.14
TOE_CONTACT_FRAC = 0.68
CONTACT_RADIUS_M = 0.012  # the taxel spheres' radius: their centres sit this far above the sole
#: The frame holds the hip this far below standing height (sim: HARNESS_WALK_DROP_M).
DEFAULT_HIP_DROP_M = 0.02
#: Phases (fraction of the cycle) of the stance pattern.
BLEND_OUT = (0.56, 0.70)  # stance → normative swing
BLEND_IN = (0.84, 1.0)  # normative swing → belt-matched stance (the foot lands at belt speed)
LANDING_CLEARANCE_M = 0.02
#: The loaded sole (shoe, heel pad; the simulator's soft taxel contacts) compresses a few mm
#: under the body's weight (measured ≈ 3.5 mm at 600 N on one foot): the loaded stance puts
#: the contact points this far below the belt surface, so that the stance leg holds the pelvis
#: at its planned height and the swing foot's clearance is what the plan says.
SOLE_COMPRESSION_M = 0.004
#: Lowest point of the swing foot above the belt at least this much in mid-swing (a half-sine
#: from toe-off over ``SWING_LIFT_SPAN``; adults clear ≈ 1–2 cm, the exo's cuffed foot and
#: the tracking error under load want more); the stance IK's landing takes over after it.
SWING_CLEARANCE_M = 0.025
SWING_LIFT_SPAN = (TOE_OFF_PHASE, 0.90)
#: Mid-stance (foot flat, ankle under the hip); the pelvis height follows the stance leg with
#: its normative knee angle (a harnessed pelvis still rises and falls a few cm).
MID_STANCE_PHASE = 0.22
PELVIS_RISE_M = 0.015
DIP_STEPS = 11  # pelvis dips tried, 0 .. 2·PELVIS_RISE_M
KNEE_MIN_RAD = math.radians(10.0)
#: Feasibility (belt speed) is judged up to the other foot's heel strike; after it, in
#: double support, the trailing foot's contact is kept as well as it can be.
FEASIBLE_UNTIL_PHASE = 0.5
FOOT_FLAT_PHASE = 0.12
#: Heel-off late in single support: a heel lifted while the foot carries the body needs the
#: plantarflexors' push-off moment (GRF at the toes ≈ 0.17 m ahead of the ankle: ≈ 90 N·m at
#: 550 N), which a passive patient does not give and a 30 N·m exo ankle (paper 000) cannot;
#: the heel rises as the other leg takes the weight (Lokomat-like flat-footed stance).
HEEL_OFF_PHASE = 0.45
MAX_HEEL_PITCH_RAD = math.radians(15.0)
MAX_TOE_PITCH_RAD = math.radians(45.0)
#: The stance ankle's peak rate stays within this fraction of its drive's maximum speed
#: (`PeriodicGait`'s ``speed_fraction`` for the normative swing).
SPEED_FRACTION = 0.8
DEFAULT_HARMONICS = 48
_SAMPLES = 480


#: `TreadmillGait`'s whole plans, per set of inputs (its ``__init__``).
_GAIT_CACHE: dict[Any, Any] = {}
_GAIT_CACHE_SIZE = 32


def gait_cache_entries() -> list[tuple[Any, Any]]:
    """The belt-adapted gaits this process has made, as (inputs, gait) pairs: for a process
    that is about to need the same ones — a session's loop process, handed them by the server
    that checked the session's plan (0.2 s to build the session instead of 1–3 s)."""
    return list(_GAIT_CACHE.items())


def add_gait_cache_entries(entries: Sequence[tuple[Any, Any]]) -> None:
    """Take gaits another process made (`gait_cache_entries`): each is the pure function of its
    inputs, so a gait made there is the one this process would make."""
    for key, gait in entries:
        if len(_GAIT_CACHE) >= _GAIT_CACHE_SIZE:
            break
        if isinstance(gait, TreadmillGait):
            _GAIT_CACHE.setdefault(key, gait)


@dataclass(frozen=True)
class LegGeometry:
    """Sagittal leg of a device on a patient (m): thigh, shank, ankle height, foot length,
    walking hip height above the belt; ``knee_displacement`` (paper 002) lengthens the shank."""

    thigh_m: float
    shank_m: float
    ankle_height_m: float
    foot_m: float
    hip_height_m: float
    knee_displacement: Callable[[Any], Any] | None = None

    @classmethod
    def of(
        cls, profile: Any, patient: Any = None, *, hip_drop_m: float = DEFAULT_HIP_DROP_M
    ) -> LegGeometry:
        lengths = profile.segment_lengths_m(patient)
        thigh, shank = float(lengths["thigh"]), float(lengths["shank"])
        ankle_h, foot = float(lengths["ankle_height"]), float(lengths["foot"])
        kd = None
        if "knee_displacement" in getattr(profile, "leg_joint_names", ()):
            kd = profile.knee_displacement_m
        return cls(thigh, shank, ankle_h, foot, thigh + shank + ankle_h - hip_drop_m, kd)

    def shank_at(self, knee_rad: float) -> float:
        return self.shank_m + (
            float(self.knee_displacement(knee_rad)) if self.knee_displacement else 0.0
        )

    def ankle_xz(self, hip: float, knee: float) -> tuple[float, float]:
        ls = self.shank_at(knee)
        s = hip - knee
        return (
            self.thigh_m * math.sin(hip) + ls * math.sin(s),
            -self.thigh_m * math.cos(hip) - ls * math.cos(s),
        )

    def contact_xz(self, hip: float, knee: float, pitch: float, frac: float) -> tuple[float, float]:
        """Lowest point of the contact sphere at ``frac`` of the foot (hip frame)."""
        ax, az = self.ankle_xz(hip, knee)
        px, pz = frac * self.foot_m, CONTACT_RADIUS_M - self.ankle_height_m
        c, s = math.cos(pitch), math.sin(pitch)
        return ax + c * px - s * pz, az + s * px + c * pz - CONTACT_RADIUS_M

    def contact_xz_v(
        self, hip: FloatArray, knee: FloatArray, pitch: FloatArray, frac: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """`contact_xz` on arrays."""
        ls = self.shank_m + (self.knee_displacement(knee) if self.knee_displacement else 0.0)
        sh = hip - knee
        ax = self.thigh_m * np.sin(hip) + ls * np.sin(sh)
        az = -self.thigh_m * np.cos(hip) - ls * np.cos(sh)
        px, pz = frac * self.foot_m, CONTACT_RADIUS_M - self.ankle_height_m
        c, s = np.cos(pitch), np.sin(pitch)
        return ax + c * px - s * pz, az + s * px + c * pz - CONTACT_RADIUS_M

    def ankle_from_contact(
        self, x: FloatArray, z: FloatArray, pitch: FloatArray, frac: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """The ankle of a foot at ``pitch`` whose contact sphere at ``frac`` touches (x, z)."""
        px, pz = frac * self.foot_m, CONTACT_RADIUS_M - self.ankle_height_m
        c, s = np.cos(pitch), np.sin(pitch)
        return x - (c * px - s * pz), z + CONTACT_RADIUS_M - (s * px + c * pz)

    def leg_ik_v(self, ax: FloatArray, az: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Vectorised `leg_ik` (law of cosines, knee ≥ 0): hip, knee, shortfall (m)."""
        l1 = self.thigh_m
        knee = np.zeros_like(ax)
        r0 = np.hypot(ax, az)
        for _ in range(3):
            ls = self.shank_m + (self.knee_displacement(knee) if self.knee_displacement else 0.0)
            r = np.clip(r0, np.abs(l1 - ls) + 1e-9, l1 + ls - 1e-9)
            c2 = np.clip((r * r - l1 * l1 - ls * ls) / (2.0 * l1 * ls), -1.0, 1.0)
            knee = np.arccos(c2)
        q2 = -knee
        q1 = np.arctan2(az, ax) - np.arctan2(ls * np.sin(q2), l1 + ls * np.cos(q2))
        return q1 + 0.5 * np.pi, knee, np.maximum(r0 - (l1 + ls), 0.0)

    def leg_ik(self, ax: float, az: float) -> tuple[float, float, float]:
        """Hip and knee flexion (knee ≥ 0) putting the ankle at (ax, az), and how far (m) the
        point lies beyond the straight leg's reach (0 when reachable)."""
        knee, short = 0.0, 0.0
        q1 = 0.0
        for _ in range(3):  # the knee displacement lengthens the shank a little
            ls = self.shank_at(knee)
            r0 = math.hypot(ax, az)
            r = min(r0, self.thigh_m + ls - 1e-9)
            short = r0 - r
            k = r / r0 if r0 else 1.0
            _, (q1, q2) = planar_2link_ik(ax * k, az * k, self.thigh_m, ls)
            knee = -q2
        return q1 + 0.5 * math.pi, knee, short


def _unit_ramp(x: float) -> float:
    return min_jerk(x)[0]


def _ramp_v(x: FloatArray) -> FloatArray:
    """Quintic 0 → 1 on [0, 1] (clipped outside)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


class TreadmillGait(Trajectory):
    """Belt-synchronised gait for a pelvis held on a treadmill (see the module docstring).

    ``joint_names``: device joints (``left_hip_flexion``…); sagittal hip/knee (and ankle where
    present) are adapted per leg, the others follow `PeriodicGait` (hold). ``belt_speed_m_s``
    None: the normative stance's own speed (`stance_speed_m_s`), which the simulator's
    synchronised belt uses too. ``offsets_rad`` None: `UPRIGHT_PELVIS_OFFSETS_RAD`.
    """

    def __init__(
        self,
        joint_names: Sequence[str],
        geometry: LegGeometry,
        *,
        speed: str = "Free",
        period_s: float | None = None,
        belt_speed_m_s: float | None = None,
        rom_rad: Mapping[str, tuple[float, float]] | None = None,
        amplitude_scale: float = 1.0,
        offsets_rad: Mapping[str, float] | None = None,
        max_speed_rad_s: Mapping[str, float] | None = None,
        rom_margin_rad: float = math.radians(2.0),
        harmonics: int = DEFAULT_HARMONICS,
    ) -> None:
        # the whole plan is a pure function of its inputs (~0.1 s to make): made once per
        # process, then shared the way `shifted` shares it (arrays are never written)
        try:
            whole_key: Any = (
                tuple(joint_names),
                geometry,
                speed,
                period_s,
                belt_speed_m_s,
                tuple(sorted((k, tuple(v)) for k, v in (rom_rad or {}).items())),
                float(amplitude_scale),
                None if offsets_rad is None else tuple(sorted(offsets_rad.items())),
                None if max_speed_rad_s is None else tuple(sorted(max_speed_rad_s.items())),
                float(rom_margin_rad),
                int(harmonics),
            )
            made = _GAIT_CACHE.get(whole_key)
        except (TypeError, ValueError):  # unhashable or odd input: made here (and checked)
            whole_key, made = None, None
        if made is not None:
            self.__dict__.update(made.__dict__)
            return
        self._make(
            joint_names,
            geometry,
            speed=speed,
            period_s=period_s,
            belt_speed_m_s=belt_speed_m_s,
            rom_rad=rom_rad,
            amplitude_scale=amplitude_scale,
            offsets_rad=offsets_rad,
            max_speed_rad_s=max_speed_rad_s,
            rom_margin_rad=rom_margin_rad,
            harmonics=harmonics,
        )
        if whole_key is not None:
            if len(_GAIT_CACHE) >= _GAIT_CACHE_SIZE:
                _GAIT_CACHE.clear()
            _GAIT_CACHE[whole_key] = copy.copy(self)

    def _make(
        self,
        joint_names: Sequence[str],
        geometry: LegGeometry,
        *,
        speed: str,
        period_s: float | None,
        belt_speed_m_s: float | None,
        rom_rad: Mapping[str, tuple[float, float]] | None,
        amplitude_scale: float,
        offsets_rad: Mapping[str, float] | None,
        max_speed_rad_s: Mapping[str, float] | None,
        rom_margin_rad: float,
        harmonics: int,
    ) -> None:
        if speed not in GAIT_SPEEDS:
            raise ValueError(f"speed must be one of {', '.join(GAIT_SPEEDS)}, got {speed!r}")
        period = DEFAULT_STRIDE_PERIOD_S[speed] if period_s is None else float(period_s)
        if not math.isfinite(period) or not 0.3 <= period <= 10.0:
            raise ValueError(f"period_s must be within 0.3..10 s, got {period_s}")
        if belt_speed_m_s is not None and not (
            math.isfinite(belt_speed_m_s) and 0.0 < belt_speed_m_s <= 3.0
        ):
            raise ValueError(f"belt_speed_m_s must be within 0..3 m/s, got {belt_speed_m_s!r}")
        self.joint_names = tuple(joint_names)
        self.duration_s = math.inf
        self.period_s = period
        self.speed = speed
        self.geometry = geometry
        self.harmonics = int(harmonics)
        offsets = dict(UPRIGHT_PELVIS_OFFSETS_RAD if offsets_rad is None else offsets_rad)
        rom = dict(rom_rad or {})
        self._rom = rom
        self._margin = rom_margin_rad
        self._vmax = dict(max_speed_rad_s or {})
        normative = PeriodicGait(
            self.joint_names,
            speed=speed,
            period_s=period,
            rom_rad=rom,
            amplitude_scale=amplitude_scale,
            offsets_rad=offsets,
            max_speed_rad_s=max_speed_rad_s,
            rom_margin_rad=rom_margin_rad,
        )
        phase = np.arange(_SAMPLES) / _SAMPLES
        q_norm, _, _ = normative.sample_many(phase * period)
        self._normative = normative
        q = q_norm.copy()
        legs = [
            (idx, int(round(lag * _SAMPLES)), side)
            for idx, lag, side in (
                (self._leg_idx("right"), 0.0, "right"),
                (self._leg_idx("left"), 0.5, "left"),
            )
            if idx is not None
        ]
        if not legs:
            raise ValueError(f"no sagittal hip and knee among {self.joint_names}")
        hip_name = self.joint_names[legs[0][0][0]]
        self._hip_lo = rom.get(hip_name, (-math.inf, math.inf))[0] + rom_margin_rad
        # right-leg phase order (0 = this leg's heel strike)
        legs_norm = [
            (idx, sh, side, np.roll(q_norm[:, list(idx)], -sh, axis=0)) for idx, sh, side in legs
        ]
        self.pelvis_dip_m = 2.0 * PELVIS_RISE_M
        # feasibility (speed, dip, knee off the straight leg) on the uncompressed geometry;
        # the plan itself with the loaded sole's compression (`contact_height_m`)
        self._compress = False
        self.feasible_speed_m_s = self._feasible_speed(legs_norm, phase)
        v = self.feasible_speed_m_s if belt_speed_m_s is None else float(belt_speed_m_s)
        self.belt_speed_m_s = v
        self.pelvis_dip_m = self._least_dip(legs_norm, phase, v)
        self.infeasibility = 0.0
        for idx, sh, side, leg_norm in legs_norm:
            self._compress = False
            self.infeasibility = max(self.infeasibility, self._stance(leg_norm, phase, v, side)[1])
            self._compress = True
            leg, _ = self._stance(leg_norm, phase, v, side)
            leg = self._lift_swing(self._swing_ankle(leg, phase), phase)
            q[:, list(idx)] = np.roll(leg, sh, axis=0)
        # within the patient's range (the IK's straight-knee end, the ankle at the ends of stance)
        for j, name in enumerate(self.joint_names):
            lo, hi = rom.get(name, (-math.inf, math.inf))
            if hi - lo > 2.0 * rom_margin_rad:
                np.clip(q[:, j], lo + rom_margin_rad, hi - rom_margin_rad, out=q[:, j])
        self._limit_rates(q, period)
        # fit back into a truncated Fourier series per joint (analytic derivatives)
        k = np.arange(1, self.harmonics + 1, dtype=np.float64)
        theta = 2.0 * np.pi * phase
        basis = np.hstack(
            [np.ones((_SAMPLES, 1)), np.cos(np.outer(theta, k)), np.sin(np.outer(theta, k))]
        )
        coef, *_ = np.linalg.lstsq(basis, q, rcond=None)
        self._a0 = coef[0].copy()
        self._a = coef[1 : self.harmonics + 1].T.copy()  # (n, K)
        self._b = coef[self.harmonics + 1 :].T.copy()
        self._k = k
        self.fit_residual_rad = float(np.max(np.abs(basis @ coef - q)))
        self._samples = q
        self._build()

    # -- construction -------------------------------------------------------------------------
    def _leg_idx(self, side: str) -> tuple[int, ...] | None:
        names = self.joint_names
        hip, knee = f"{side}_hip_flexion", f"{side}_knee_flexion"
        if hip not in names or knee not in names:
            return None
        out = [names.index(hip), names.index(knee)]
        ankle = f"{side}_ankle_dorsiflexion"
        if ankle in names:
            out.append(names.index(ankle))
        return tuple(out)

    def _pelvis_height(self) -> Callable[[FloatArray], FloatArray]:
        """Pelvis height above the belt at leg phase ``s`` (half-cycle periodic: the same for
        both legs at any instant): highest in mid-stance (``PELVIS_RISE_M`` above the frame's
        walking height), lowest in double support, ``pelvis_dip_m`` lower (`_least_dip`)."""
        top = self.geometry.hip_height_m + PELVIS_RISE_M
        dip = self.pelvis_dip_m

        def height(s: FloatArray) -> FloatArray:
            c = np.cos(4.0 * np.pi * (s - MID_STANCE_PHASE))
            return np.asarray(top - 0.5 * dip * (1.0 - c))

        return height

    @staticmethod
    def contact_height_m(s: FloatArray) -> FloatArray:
        """Planned height (m) of the stance foot's contact point relative to the belt surface
        at leg phase ``s`` (0 = heel strike): ``−SOLE_COMPRESSION_M`` while the foot carries
        load (in over the loading response, out from the other heel strike to toe-off), 0 at
        heel strike and toe-off; less where the leg's reach ends
        (`_compression_within_reach`; the feasibility is judged uncompressed)."""
        s = np.asarray(s, dtype=np.float64)
        load = _ramp_v(s / FOOT_FLAT_PHASE) * (
            1.0 - _ramp_v((s - FEASIBLE_UNTIL_PHASE) / (TOE_OFF_PHASE - FEASIBLE_UNTIL_PHASE))
        )
        return np.where((s >= 0.0) & (s <= TOE_OFF_PHASE), -SOLE_COMPRESSION_M * load, 0.0)

    def _compression_within_reach(
        self, ax: FloatArray, az: FloatArray, s: FloatArray
    ) -> FloatArray:
        """`contact_height_m` (≤ 0), less where the leg could not reach that much lower
        without straightening the knee past ``KNEE_MIN_RAD / 2`` (at the ends of stance the
        leg is near its full reach: there the sole is pressed less)."""
        g = self.geometry
        l1, l2 = g.thigh_m, g.shank_m
        k = 0.5 * KNEE_MIN_RAD
        r_max = math.sqrt(l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * math.cos(k))
        r = np.hypot(ax, az)
        allow = np.maximum(r_max - r, 0.0) * r / np.maximum(np.abs(az), 1e-6)
        return -np.minimum(-self.contact_height_m(s), allow)

    def swing_clearance_m(self, leg: FloatArray, phase: FloatArray) -> FloatArray:
        """Lowest point of the foot (heel, midfoot, met, hallux contact spheres) above the belt
        for one leg's samples (columns hip, knee[, ankle]; right-leg phase)."""
        g = self.geometry
        hip, knee = leg[:, 0], leg[:, 1]
        pitch = hip - knee + (leg[:, 2] if leg.shape[1] > 2 else 0.0)
        low = np.full(phase.size, np.inf)
        for frac in (HEEL_CONTACT_FRAC, 0.22, 0.5, TOE_CONTACT_FRAC):
            _, z = g.contact_xz_v(hip, knee, pitch, np.full(phase.size, frac))
            low = np.minimum(low, z)
        return low + self._pelvis_height()(phase)

    def _limit_rates(self, q: FloatArray, period: float) -> None:
        """Within each drive's speed budget (``SPEED_FRACTION`` of its maximum speed) in swing:
        where a joint's swing moves faster (the knee's extension after the lifted swing, the
        blends), smooth it locally (circular 3-point average on a dilated mask of the excess,
        repeated); elsewhere the samples are kept. In place, (samples, joints)."""
        n_s = q.shape[0]
        dt = period / n_s
        w = max(int(round(0.02 * n_s)), 1)
        phase = np.arange(n_s) / n_s
        box = np.ones(2 * w + 1)
        for j, name in enumerate(self.joint_names):
            vmax = self._vmax.get(name)
            if vmax is None:
                continue
            # swing only: the stance is the belt's (its ankle rate is `_stance`'s constraint)
            lag = 0.5 if name.startswith("left_") else 0.0
            swing = np.mod(phase - lag, 1.0) >= BLEND_OUT[0]
            budget = SPEED_FRACTION * vmax
            col = q[:, j]
            for _ in range(3000):
                rate = np.abs(np.roll(col, -1) - np.roll(col, 1)) / (2.0 * dt)
                over = (rate > budget) & swing
                if not over.any():
                    break
                ext = np.concatenate([over[-w:], over, over[:w]]).astype(np.float64)
                mask = np.convolve(ext, box, mode="valid") > 0.0
                smooth = 0.25 * np.roll(col, 1) + 0.5 * col + 0.25 * np.roll(col, -1)
                mask &= swing
                col[mask] = smooth[mask]

    @staticmethod
    def _swing_ankle(leg: FloatArray, phase: FloatArray) -> FloatArray:
        """In swing the ankle goes from its toe-off angle to its heel-strike angle on one
        minimum-jerk move (as a Lokomat's foot lifter holds the foot up) instead of the
        normative plantarflexion and back, which a passive foot does not need and a slow
        ankle drive (paper 000: 1.87 rad/s) cannot follow; the foot's clearance is
        `_lift_swing`'s. No ankle: unchanged."""
        if leg.shape[1] < 3:
            return leg
        out = leg.copy()
        i0 = int(round(TOE_OFF_PHASE * phase.size))
        a0, a1 = float(leg[i0, 2]), float(leg[0, 2])
        sw = phase >= TOE_OFF_PHASE
        x = (phase[sw] - TOE_OFF_PHASE) / (1.0 - TOE_OFF_PHASE)
        out[sw, 2] = a0 + (a1 - a0) * _ramp_v(x)
        return out

    def _lift_swing(self, leg: FloatArray, phase: FloatArray) -> FloatArray:
        """Raise the swing foot where the normative swing (or its blend with the stance)
        would pass lower than `SWING_CLEARANCE_M`'s half-sine over `SWING_LIFT_SPAN`: the
        ankle goes up by the shortfall (dilated and smoothed over ±3 % of the cycle), hip and
        knee by the leg's IK, the foot's pitch kept (the ankle angle follows)."""
        a, b = SWING_LIFT_SPAN
        x = np.clip((phase - a) / (b - a), 0.0, 1.0)
        target = SWING_CLEARANCE_M * np.sin(np.pi * x)
        need = np.maximum(target - self.swing_clearance_m(leg, phase), 0.0)
        need[(phase < a) | (phase > b)] = 0.0
        if not np.any(need > 1e-5):
            return leg
        w = max(int(round(0.03 * phase.size)), 1)
        dil = np.max([np.roll(need, k) for k in range(-w, w + 1)], axis=0)
        hann = np.hanning(2 * w + 3)[1:-1]
        hann /= hann.sum()
        lift = np.convolve(np.concatenate([dil[-w:], dil, dil[:w]]), hann, mode="valid")
        g = self.geometry
        out = leg.copy()
        hip, knee = leg[:, 0], leg[:, 1]
        pitch = hip - knee + (leg[:, 2] if leg.shape[1] > 2 else 0.0)
        ax, az = np.empty(phase.size), np.empty(phase.size)
        for i in range(phase.size):
            ax[i], az[i] = g.ankle_xz(float(hip[i]), float(knee[i]))
        h2, k2, _ = g.leg_ik_v(ax, az + lift)
        on = lift > 1e-6
        out[on, 0], out[on, 1] = h2[on], k2[on]
        if leg.shape[1] > 2:
            out[on, 2] = (pitch - h2 + k2)[on]
        return out

    def _least_dip(self, legs_norm: Sequence[Any], phase: FloatArray, v: float) -> float:
        """The smallest double-support dip of the pelvis (m, one of `DIP_STEPS` up to
        ``2·PELVIS_RISE_M``) with which the stance at belt speed ``v`` is feasible (`_stance`),
        else the least infeasible one: the stance knees stay as straight as the reach allows.
        Near the straight leg the knee angle grows fast with the hip's drop (2·acos(1 − d/L):
        3.5 cm on an 0.8 m leg is 34°); a flexed knee under the body's weight costs the knee
        drive ≈ F·(l₁l₂/L)·sin k, and a crouched leg tilts the shank over the flat foot into
        the ankle's dorsiflexion limit. A higher pelvis also gives the swing foot clearance."""
        best, best_bad = 0.0, math.inf
        for dip in np.linspace(0.0, 2.0 * PELVIS_RISE_M, DIP_STEPS):
            self.pelvis_dip_m = float(dip)
            bad = max(self._stance(ln, phase, v, side)[1] for _, _, side, ln in legs_norm)
            if bad <= 0.0:
                return float(dip)
            if bad < best_bad:
                best, best_bad = float(dip), bad
        self.pelvis_dip_m = best
        return best

    def _feasible_speed(self, legs_norm: Sequence[Any], phase: FloatArray) -> float:
        """The fastest belt the held pelvis's legs can follow with some pelvis dip
        (`_least_dip`): bisection on the speed until the stance needs no straighter knee
        than ``KNEE_MIN_RAD`` (off the singular straight leg), keeps hip and ankle inside
        their ranges and the ankle within its drive's speed."""
        lo, hi = 0.05, 2.5

        def bad(v: float) -> float:
            self._least_dip(legs_norm, phase, v)
            return max(self._stance(ln, phase, v, side)[1] for _, _, side, ln in legs_norm)

        for _ in range(16):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if bad(mid) > 0.0 else (mid, hi)
        return lo

    def _stance(
        self, leg_norm: FloatArray, phase: FloatArray, v: float, side: str = "right"
    ) -> tuple[FloatArray, float]:
        """One leg's samples (right-leg phase: 0 = heel strike), stance replaced by IK, and
        the worst infeasibility (rad, or rad/s over the ankle's budget, 10 rad per m out of
        reach). Vectorised over the samples.

        Contact: the heel's belt point moves back at ``v`` and passes under its mid-stance
        place (foot flat, ankle under the hip) at `MID_STANCE_PHASE`; the heel carries the
        foot until then (pitched up at heel strike, rolling flat by `FOOT_FLAT_PHASE`), the
        toes (the heel's belt point + the sole's span) after it (the heel rising from
        `HEEL_OFF_PHASE`). The pitch fixes the ankle's place from the contact point; hip and
        knee by the law of cosines; the ankle angle = pitch − hip + knee."""
        g = self.geometry
        T = float(self.period_s or 1.0)
        has_ankle = leg_norm.shape[1] > 2
        span = (TOE_CONTACT_FRAC - HEEL_CONTACT_FRAC) * g.foot_m
        s_all = np.where(phase >= BLEND_IN[0], phase - 1.0, phase)  # late swing: before HS
        sel = s_all < BLEND_OUT[1]
        s = s_all[sel]
        z = -self._pelvis_height()(s)
        # the foot lands (and leaves) with a little clearance
        lift_in = _ramp_v(s / (BLEND_IN[0] - 1.0))
        lift_out = _ramp_v((s - TOE_OFF_PHASE) / (BLEND_OUT[1] - TOE_OFF_PHASE))
        z = z + LANDING_CLEARANCE_M * np.where(s < 0.0, lift_in, lift_out)
        if self._compress and not has_ankle:
            z = z + self.contact_height_m(s)
        # before heel strike the foot comes up to the belt's speed from rest (relative to the
        # hip) at the start of the blend-in: x' = −v·(1 − s/s_in) for s in [s_in, 0]
        s_in = BLEND_IN[0] - 1.0
        s_eff = np.where(s < 0.0, s - 0.5 * s * s / s_in, s)
        x_heel = HEEL_CONTACT_FRAC * g.foot_m - v * T * (s_eff - MID_STANCE_PHASE)
        heel = s < MID_STANCE_PHASE
        frac = np.where(heel, HEEL_CONTACT_FRAC, TOE_CONTACT_FRAC)
        x = np.where(heel, x_heel, x_heel + span)
        core = (s >= 0.0) & (s <= TOE_OFF_PHASE)
        if has_ankle:
            pitch_n = leg_norm[:, 0] - leg_norm[:, 1] + leg_norm[:, 2]
            heel_max, toe_max = self._pitch_limits(side)
            pitch_hs = min(max(float(pitch_n[0]), 0.0), heel_max)
            i_to = int(round(TOE_OFF_PHASE * _SAMPLES))
            pitch_to = max(min(float(pitch_n[i_to]), 0.0), -toe_max)
            pitch = np.where(
                s < FOOT_FLAT_PHASE,
                pitch_hs * (1.0 - _ramp_v(s / FOOT_FLAT_PHASE)),
                pitch_to * _ramp_v((s - HEEL_OFF_PHASE) / (TOE_OFF_PHASE - HEEL_OFF_PHASE)),
            )
            ax, az = g.ankle_from_contact(x, z, pitch, frac)
            if self._compress:
                az = az + self._compression_within_reach(ax, az, s)
            hip, knee, short = g.leg_ik_v(ax, az)
            ankle = pitch - hip + knee
            ik = np.stack([hip, knee, ankle], axis=1)
            a_lo, a_hi = self._rom.get(f"{side}_ankle_dorsiflexion", (-math.inf, math.inf))
            vmax = self._vmax.get(f"{side}_ankle_dorsiflexion", math.inf)
            rate = np.abs(np.gradient(ankle, s * T))
            flat = core & (s <= BLEND_OUT[0])
            extra = [
                (a_lo + self._margin - ankle)[flat],
                (ankle - a_hi + self._margin)[flat],
                (rate - SPEED_FRACTION * vmax)[flat] * 0.1,
            ]
        else:
            hip, knee, short = self._contact_ik(
                x_heel, z, np.zeros_like(s), np.asarray(leg_norm[sel, 0]), leg_norm[sel, 1]
            )
            ik = np.stack([hip, knee], axis=1)
            extra = []
        bad = float(
            np.max(
                np.concatenate(
                    [
                        (KNEE_MIN_RAD - knee)[core],
                        (self._hip_lo - hip)[core],
                        10.0 * short[core],
                        *extra,
                        [0.0],
                    ]
                )
            )
        )
        w = np.where(
            s < BLEND_IN[1] - 1.0,
            _ramp_v((s - (BLEND_IN[0] - 1.0)) / (BLEND_IN[1] - BLEND_IN[0])),
            1.0 - _ramp_v((s - BLEND_OUT[0]) / (BLEND_OUT[1] - BLEND_OUT[0])),
        )[:, None]
        out = leg_norm.copy()
        out[sel] = w * ik + (1.0 - w) * leg_norm[sel]
        return out, bad

    def _pitch_limits(self, side: str) -> tuple[float, float]:
        """Largest heel-strike and toe-off foot pitch (rad): `MAX_HEEL_PITCH_RAD` /
        `MAX_TOE_PITCH_RAD`, less for a slow ankle drive so that rolling onto the flat foot
        and off it takes at most half of ``SPEED_FRACTION`` of its maximum speed (the other
        half is the flat foot's own knee − hip rate); minimum-jerk peak rate 1.875·Δ/T."""
        vmax = self._vmax.get(f"{side}_ankle_dorsiflexion")
        if vmax is None:
            return MAX_HEEL_PITCH_RAD, MAX_TOE_PITCH_RAD
        T = float(self.period_s or 1.0)
        budget = 0.5 * SPEED_FRACTION * vmax / MIN_JERK_PEAK_SPEED_FACTOR
        return (
            min(MAX_HEEL_PITCH_RAD, budget * FOOT_FLAT_PHASE * T),
            min(MAX_TOE_PITCH_RAD, budget * (TOE_OFF_PHASE - HEEL_OFF_PHASE) * T),
        )

    def _contact_ik(
        self, x_heel: FloatArray, z: FloatArray, ankle: FloatArray, h0: FloatArray, k0: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Rigid foot (pitch = hip − knee + ankle): hip and knee putting the heel on its belt
        point while the toes are up, else the toes on theirs; batch damped Newton from the
        previous sample's solution (continuation along the stance). Returns hip, knee and the
        residual (m)."""
        g = self.geometry
        span = (TOE_CONTACT_FRAC - HEEL_CONTACT_FRAC) * g.foot_m
        n = x_heel.size
        hip, knee, res = np.empty(n), np.empty(n), np.empty(n)
        h, k = float(h0[0]), max(float(k0[0]), KNEE_MIN_RAD)
        on_toes = False
        for i in range(n):
            for toes in (on_toes, not on_toes):
                frac = TOE_CONTACT_FRAC if toes else HEEL_CONTACT_FRAC
                xc = float(x_heel[i]) + (span if toes else 0.0)
                hh, kk = h, k
                for _ in range(8):
                    fx, fz = g.contact_xz(hh, kk, hh - kk + float(ankle[i]), frac)
                    ex, ez = fx - xc, fz - float(z[i])
                    if abs(ex) + abs(ez) < 1e-9:
                        break
                    e = 1e-6
                    ax_, az_ = g.contact_xz(hh + e, kk, hh + e - kk + float(ankle[i]), frac)
                    bx_, bz_ = g.contact_xz(hh, kk + e, hh - kk - e + float(ankle[i]), frac)
                    j11, j12, j21, j22 = (
                        (ax_ - fx) / e,
                        (bx_ - fx) / e,
                        (az_ - fz) / e,
                        (bz_ - fz) / e,
                    )
                    det = j11 * j22 - j12 * j21
                    if abs(det) < 1e-9:
                        break
                    hh -= max(-0.1, min(0.1, (j22 * ex - j12 * ez) / det))
                    kk = max(kk - max(-0.1, min(0.1, (-j21 * ex + j11 * ez) / det)), 0.0)
                pitch = hh - kk + float(ankle[i])
                fx, fz = g.contact_xz(hh, kk, pitch, frac)
                r = math.hypot(fx - xc, fz - float(z[i]))
                if (pitch <= 1e-4) == toes or toes != on_toes:
                    break
            on_toes = on_toes or (toes and pitch <= 1e-4)
            h, k = hh, kk
            hip[i], knee[i], res[i] = hh, kk, r
        return hip, knee, res

    def _build(self) -> None:
        self._omega, self._w = fourier_matrix(self._a, self._b, self._k, self.period_s)
        n = len(self.joint_names)
        self._offset = np.concatenate([self._a0, np.zeros(2 * n)])
        self.time_shift_s = 0.0

    def shifted(self, time_shift_s: float) -> TreadmillGait:
        """The same gait started ``time_shift_s`` into its cycle: ``g'(t) = g(t + shift)``
        (shares the fitted series)."""
        out = copy.copy(self)
        out.time_shift_s = float(time_shift_s)
        return out

    # -- evaluation ---------------------------------------------------------------------------
    def sample_block(self, t_s: FloatArray, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> None:
        t = np.asarray(t_s, dtype=np.float64) + self.time_shift_s
        fourier_block(t, self._omega, self._k, self._w, self._offset, q, qd, qdd)

    def sample_into(self, t_s: float, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> None:
        ang = self._k * (self._omega * (t_s + self.time_shift_s))
        out = self._w @ np.concatenate([np.cos(ang), np.sin(ang)]) + self._offset
        n = q.shape[0]
        q[:] = out[:n]
        qd[:] = out[n : 2 * n]
        qdd[:] = out[2 * n :]

    def stride_index(self, t_s: float) -> int:
        return int((t_s + self.time_shift_s) // float(self.period_s or 1.0))

    # -- checks -------------------------------------------------------------------------------
    def contact_speed_m_s(
        self, side: str = "right", samples: int = 600
    ) -> tuple[FloatArray, FloatArray]:
        """Backward speed (m/s) and height above the belt (m) of the fitted trajectory's contact
        point (the lower of heel and toes; for the toes, their belt point less the sole's
        span) over the belt-matched stance (2 % .. ``BLEND_OUT[0]``), hip frame."""
        idx = self._leg_idx(side)
        if idx is None:
            raise ValueError(f"no {side} leg in {self.joint_names}")
        lag = 0.0 if side == "right" else 0.5
        T = float(self.period_s or 1.0)
        p = np.linspace(0.02, BLEND_OUT[0], samples)
        q, _, _ = self.sample_many((p + lag) * T)
        g = self.geometry
        hip, knee = q[:, idx[0]], q[:, idx[1]]
        pitch = hip - knee + (q[:, idx[2]] if len(idx) > 2 else 0.0)
        hx, hz = g.contact_xz_v(hip, knee, pitch, np.full(samples, HEEL_CONTACT_FRAC))
        tx, tz = g.contact_xz_v(hip, knee, pitch, np.full(samples, TOE_CONTACT_FRAC))
        span = (TOE_CONTACT_FRAC - HEEL_CONTACT_FRAC) * g.foot_m
        x = np.where(hz <= tz, hx, tx - span)
        z = np.minimum(hz, tz) + self._pelvis_height()(p)
        return -np.gradient(x, p * T), z


#: The session starts the gait at the right leg's mid-stance: that leg stands on its foot flat
#: under the hip (nearly the standing pose, so it need not move on the belt), the left one is
#: in mid-swing (it lifts off the belt: nothing is dragged while the belt is at rest).
START_PHASE = MID_STANCE_PHASE
#: Standing → the start pose with the belt at rest (min-jerk); then the gait clock and the
#: belt speed up together (`BeltStart`). The simulator's ``belt_start_s`` is this time.
DEFAULT_POSE_BLEND_S = 1.0


def _ramp_integral(x: FloatArray) -> FloatArray:
    """∫₀ˣ of the quintic ramp (x ≥ 0): 2.5x⁴ − 3x⁵ + x⁶ up to 1, then ½ + (x − 1)."""
    xc = np.clip(x, 0.0, 1.0)
    return xc**4 * (2.5 - 3.0 * xc + xc * xc) + np.maximum(x - 1.0, 0.0)


def belt_schedule(
    duration_s: float,
    period_s: float,
    *,
    pose_s: float = DEFAULT_POSE_BLEND_S,
    ramp_s: float = 2.0,
) -> float | None:
    """When the gait clock and the belt start slowing down (s) so that the gait comes to rest
    in a start-like pose (one leg in mid-stance, the other in mid-swing: the clock stops a
    whole number of half cycles after it started) and the patient is back at standing, belt at
    rest, by ``duration_s``: the latest ``pose_s + k·T/2`` with ``+ ramp_s + pose_s`` ≤
    ``duration_s``, after the ramp-up. None: the session is too short for it (the belt then
    runs until the device is stopped)."""
    half = 0.5 * float(period_s)
    k = math.floor((duration_s - 2.0 * pose_s - ramp_s) / half + 1e-9)
    stop = pose_s + k * half
    if k < 0 or stop < pose_s + ramp_s - 1e-9:
        return None
    return stop


def belt_timing(
    sim_options: Mapping[str, Any] | None, duration_s: float, period_s: float
) -> tuple[float, float, float | None]:
    """(pose_s, ramp_s, stop_s) of a belt-adapted session: the simulator's ``belt_start_s``
    (default `DEFAULT_POSE_BLEND_S`), ``gait_blend_in_s`` (2 s) and ``belt_stop_at_s``
    (default `belt_schedule`). The loop's trajectory and the session's device
    (backend.services.device_factory) both take them from here, so belt and clock agree."""
    o = dict(sim_options or {})
    pose = float(o.get("belt_start_s", DEFAULT_POSE_BLEND_S))
    ramp = float(o.get("gait_blend_in_s", 2.0))
    if "belt_stop_at_s" in o:
        stop = None if o["belt_stop_at_s"] is None else float(o["belt_stop_at_s"])
    else:
        stop = belt_schedule(duration_s, period_s, pose_s=pose, ramp_s=ramp)
    return pose, ramp, stop


class BeltStart(Blended):
    """A belt-adapted session as a treadmill therapist runs it: the patient is moved from
    standing into the gait's start pose (`START_PHASE`) with the belt at rest, then the gait
    clock and the belt speed up together from rest; at the end they slow down together and
    the patient is moved back to standing with the belt at rest.

    - ``0 ≤ t < pose_s``: min-jerk from the measured pose (``Blended``'s settling start) to the
      held start pose ``g(τ₀)``;
    - ``pose_s ≤ t < pose_s + ramp_s``: gait time ``τ = τ₀ + ramp_s·P((t − pose_s)/ramp_s)``
      with ``P`` the integral of the quintic ramp ``R``: the clock's rate is ``R``, the quintic
      the simulator's belt speed follows (`sim` ``belt_start_s`` = ``pose_s``,
      ``gait_blend_in_s`` = ``ramp_s``), so the stance foot, which moves at the belt speed
      at rate 1, moves at ``R·v`` = the belt's speed all through the ramp;
    - then the periodic gait, ``inner(t) = g(t + τ₀ − pose_s − ramp_s/2)`` (rate 1), on which
      the kernel's cycle table holds;
    - from ``stop_s`` (`belt_schedule`, the simulator's ``belt_stop_at_s``): rate ``1 − R``
      over ``ramp_s`` (the belt brakes on the same ramp), the clock stopping a whole number
      of half cycles after ``τ₀`` (a start-like pose), then `Blended`'s blend-out to
      ``q_rest`` over ``pose_s``. ``stop_s`` None: blend-out from the running gait at
      ``end_s`` (as `Blended`).

    ``q̇ = g'(τ)·r``, ``q̈ = g''(τ)·r² + g'(τ)·ṙ`` (chain rule). A stop command
    (`request_end`) blends out from wherever the plan is then (the belt brakes with the
    supervisor's stop, `therapy.engine.connect_device`).
    """

    def __init__(
        self,
        gait: TreadmillGait,
        q0_rad: FloatArray,
        qd0_rad_s: FloatArray | None = None,
        *,
        pose_s: float = DEFAULT_POSE_BLEND_S,
        ramp_s: float = 2.0,
        end_s: float,
        blend_out_s: float = 2.0,
        q_rest_rad: FloatArray | None = None,
        start_phase: float = START_PHASE,
        stop_s: float | None = None,
    ) -> None:
        if not (math.isfinite(pose_s) and pose_s > 0.0):
            raise ValueError(f"pose_s must be > 0, got {pose_s!r}")
        if not (math.isfinite(ramp_s) and ramp_s >= 0.0):
            raise ValueError(f"ramp_s must be >= 0, got {ramp_s!r}")
        if stop_s is not None and not stop_s >= pose_s + ramp_s - 1e-9:
            raise ValueError(f"stop_s must be >= pose_s + ramp_s, got {stop_s!r}")
        period = float(gait.period_s or 1.0)
        self.gait = gait
        self.pose_s = float(pose_s)
        self.ramp_s = float(ramp_s)
        self.tau0_s = float(start_phase) * period
        self.stop_s = None if stop_s is None else float(stop_s)
        inner = gait.shifted(self.tau0_s - self.pose_s - 0.5 * self.ramp_s)
        if self.stop_s is not None:
            end_s, blend_out_s = self.stop_s + self.ramp_s, self.pose_s
        super().__init__(
            inner,
            q0_rad,
            qd0_rad_s,
            blend_in_s=self.pose_s + self.ramp_s,
            end_s=max(float(end_s), self.pose_s + self.ramp_s),
            blend_out_s=blend_out_s,
            q_rest_rad=q_rest_rad,
        )
        self._planned_end_s = self.end_s

    def _stopping(self) -> bool:
        """The planned slow-down is still the plan (no earlier stop was requested)."""
        return self.stop_s is not None and self.end_s >= self._planned_end_s - 1e-9

    def clock(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Gait time τ(t) of the unshifted gait, its rate r and ṙ."""
        t = np.asarray(t_s, dtype=np.float64)
        ramp = self.ramp_s
        if ramp <= 0.0:
            on = (t >= self.pose_s).astype(np.float64)
            tau = self.tau0_s + np.maximum(t - self.pose_s, 0.0)
            if self._stopping():
                assert self.stop_s is not None
                on = on * (t < self.stop_s)
                tau = np.minimum(tau, self.tau0_s + self.stop_s - self.pose_s)
            return tau, on, np.zeros_like(t)
        x = (t - self.pose_s) / ramp
        xc = np.clip(x, 0.0, 1.0)
        rate = xc**3 * (10.0 - 15.0 * xc + 6.0 * xc * xc)
        rate_dot = 30.0 * xc * xc * (1.0 - 2.0 * xc + xc * xc) / ramp
        tau = self.tau0_s + ramp * _ramp_integral(np.maximum(x, 0.0))
        if self._stopping():
            assert self.stop_s is not None
            y = np.maximum((t - self.stop_s) / ramp, 0.0)
            yc = np.minimum(y, 1.0)
            tau = tau - ramp * _ramp_integral(y)
            rate = rate - yc**3 * (10.0 - 15.0 * yc + 6.0 * yc * yc)
            rate_dot = rate_dot - 30.0 * yc * yc * (1.0 - 2.0 * yc + yc * yc) / ramp
        return tau, rate, rate_dot

    def steady_between(self, t0_s: float, t1_s: float) -> bool:
        if self._stopping():
            assert self.stop_s is not None
            return t0_s >= self.blend_in_s and t1_s < self.stop_s
        return super().steady_between(t0_s, t1_s)

    def _warped(self, t_s: float, t1_s: float | None = None) -> bool:
        """Whether rows from ``t_s`` (to ``t1_s``) need the clock formula (exact for any t;
        it equals ``inner`` between the ramps; a stop during the start blends out from it)."""
        t1 = t_s if t1_s is None else t1_s
        if t_s < self.blend_in_s or self.end_s < self.blend_in_s:
            return True
        return self._stopping() and self.stop_s is not None and t1 >= self.stop_s

    def _clock_block(self, t: FloatArray, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> None:
        """The gait on the warped clock, blended in from the start pose (see the class)."""
        tau, r, rd = self.clock(t)
        g = self.gait
        gq, gd, gdd = np.empty_like(q), np.empty_like(q), np.empty_like(q)
        g.sample_block(tau, gq, gd, gdd)
        r2 = r[:, None]
        f = gq
        fd = gd * r2
        fdd = gdd * r2 * r2 + gd * rd[:, None]
        x = np.clip(t / self.pose_s, 0.0, 1.0)[:, None]
        s = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)
        ds = 30.0 * x * x * (1.0 - 2.0 * x + x * x) / self.pose_s
        dds = 60.0 * x * (1.0 - 3.0 * x + 2.0 * x * x) / self.pose_s**2
        tau_s = self.settle_s
        e = np.exp(-np.minimum(t, 50.0 * tau_s) / tau_s)[:, None]
        p = self.q0 + self.v0 * tau_s * (1.0 - e)
        pd = self.v0 * e
        pdd = -self.v0 * e / tau_s
        q[:] = (1.0 - s) * p + s * f
        qd[:] = (1.0 - s) * pd + s * fd + ds * (f - p)
        qdd[:] = (1.0 - s) * pdd + s * fdd + 2.0 * ds * (fd - pd) + dds * (f - p)

    def sample_block(self, t_s: FloatArray, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> None:
        t = np.asarray(t_s, dtype=np.float64)
        if t.size == 0 or not self._warped(float(t[0]), float(t[-1])):
            super().sample_block(t, q, qd, qdd)
            return
        self._clock_block(t, q, qd, qdd)
        self._blend_out_rows(t, q, qd, qdd)

    def _blend_out_rows(
        self, t: FloatArray, q: FloatArray, qd: FloatArray, qdd: FloatArray
    ) -> None:
        late = t > self.end_s
        if not late.any():
            return
        x = np.clip((t - self.end_s) / self.blend_out_s, 0.0, 1.0)[:, None]
        s = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)
        ds = 30.0 * x * x * (1.0 - 2.0 * x + x * x) / self.blend_out_s
        dds = 60.0 * x * (1.0 - 3.0 * x + 2.0 * x * x) / self.blend_out_s**2
        d = self.q_rest - q
        q_new = q + s * d
        qd_new = (1.0 - s) * qd + ds * d
        qdd_new = (1.0 - s) * qdd - 2.0 * ds * qd + dds * d
        q[late], qd[late], qdd[late] = q_new[late], qd_new[late], qdd_new[late]
        done = t >= self.end_s + self.blend_out_s
        q[done], qd[done], qdd[done] = self.q_rest, 0.0, 0.0

    def sample_into(self, t_s: float, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> None:
        if not self._warped(t_s):
            super().sample_into(t_s, q, qd, qdd)
            return
        t = np.array([t_s])
        bq, bd, bdd = np.empty((1, q.size)), np.empty((1, q.size)), np.empty((1, q.size))
        self._clock_block(t, bq, bd, bdd)
        self._blend_out_rows(t, bq, bd, bdd)
        q[:], qd[:], qdd[:] = bq[0], bd[0], bdd[0]


def _rom_both_legs(profile: Any, patient: Any) -> dict[str, tuple[float, float]]:
    rom = profile.rom_rad(patient)
    return {f"{s}_{k}": tuple(v) for s in ("left", "right") for k, v in rom.items()}


@lru_cache(maxsize=64)
def _stance_speed_cached(
    profile_name: str, height_m: float, mass_kg: float, patient_key: str, speed: str, period: float
) -> float:
    import json

    from therapy.devices import load_device

    profile = load_device(profile_name)
    patient = json.loads(patient_key)
    names = tuple(profile.device_joint_names())
    vmax = {
        f"{side}_{j.name}": float(j.actuator.max_speed_rad_s)
        for side in ("left", "right")
        for j in profile.joints
        if j.actuated and j.actuator is not None
    }
    gait = TreadmillGait(
        names,
        LegGeometry.of(profile, patient),
        speed=speed,
        period_s=period,
        rom_rad=_rom_both_legs(profile, patient),
        max_speed_rad_s=vmax,
    )
    return gait.belt_speed_m_s


def stance_speed_m_s(
    profile: Any, patient: Any = None, *, speed: str = "Free", period_s: float | None = None
) -> float:
    """The belt speed that carries the belt-adapted stance of this device on this patient:
    the fastest stroke the held pelvis's legs can follow (`TreadmillGait.feasible_speed_m_s`).
    `treadmill_trajectory` and the simulator's synchronised belt both use it, so the belt and
    the stance foot move at one speed."""
    import json

    period = DEFAULT_STRIDE_PERIOD_S[speed] if period_s is None else float(period_s)
    if isinstance(profile, str):
        from therapy.devices import load_device

        profile = load_device(profile)
    raw = (
        dict(patient)
        if isinstance(patient, Mapping)
        else {k: getattr(patient, k) for k in ("height_m", "mass_kg") if hasattr(patient, k)}
    )
    keep = {k: raw[k] for k in ("height_m", "mass_kg", "rom_rad", "anthropometrics") if k in raw}
    key = json.dumps(keep, sort_keys=True, default=list)
    return _stance_speed_cached(
        profile.name,
        float(keep.get("height_m", 0.0)),
        float(keep.get("mass_kg", 0.0)),
        key,
        speed,
        period,
    )


def uses_treadmill_gait(trajectory: str, scenario: str, options: Mapping[str, Any] | None) -> bool:
    """A walking plan on the treadmill gets the belt-adapted gait (``trajectory_options``
    ``{"belt_adapted": false}`` keeps the plain normative curves)."""
    if trajectory != "gait" or scenario != "treadmill":
        return False
    return bool((options or {}).get("belt_adapted", False))


def treadmill_trajectory(
    profile: Any,
    patient: Mapping[str, Any],
    joint_names: Sequence[str],
    q0_rad: FloatArray,
    qd0_rad_s: FloatArray | None = None,
    *,
    duration_s: float,
    speed: str = "Free",
    period_s: float | None = None,
    belt_speed_m_s: float | None = None,
    rom_rad: Mapping[str, tuple[float, float]] | None = None,
    amplitude_scale: float = 1.0,
    blend_s: float = 2.0,
    max_speed_rad_s: Mapping[str, float] | None = None,
    offsets_rad: Mapping[str, float] | None = None,
    pose_s: float = DEFAULT_POSE_BLEND_S,
    ramp_s: float | None = None,
    stop_s: float | None = None,
) -> BeltStart:
    """The session trajectory of a belt-adapted gait: `BeltStart` (standing → start pose with
    the belt at rest over ``pose_s``, then gait clock and belt up to speed together over
    ``ramp_s``, default ``blend_s``); from ``stop_s`` (`belt_schedule`) the reverse, else a
    blend-out to standing over ``blend_s`` from the running gait. The belt speed defaults to
    `stance_speed_m_s` (what the simulator's synchronised belt runs at)."""
    if belt_speed_m_s is None:
        belt_speed_m_s = stance_speed_m_s(profile, patient, speed=speed, period_s=period_s)
    names = tuple(joint_names)
    rom = dict(rom_rad or {})
    inner = TreadmillGait(
        names,
        LegGeometry.of(profile, patient),
        speed=speed,
        period_s=period_s,
        belt_speed_m_s=belt_speed_m_s,
        rom_rad=rom,
        amplitude_scale=amplitude_scale,
        offsets_rad=offsets_rad or None,
        max_speed_rad_s=max_speed_rad_s,
    )
    margin = math.radians(2.0)
    q_rest = np.zeros(len(names))
    for j, name in enumerate(names):
        lo, hi = rom.get(name, (-math.inf, math.inf))
        q_rest[j] = min(max(0.0, lo + margin), hi - margin)
    return BeltStart(
        inner,
        np.asarray(q0_rad, dtype=np.float64),
        qd0_rad_s,
        pose_s=pose_s,
        ramp_s=blend_s if ramp_s is None else ramp_s,
        end_s=duration_s - blend_s,
        blend_out_s=blend_s,
        q_rest_rad=q_rest,
        stop_s=stop_s,
    )
