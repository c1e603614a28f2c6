"""Reference trajectories for therapy: normative gait, exercises, sit-to-stand, step-up.

Every trajectory maps time (s) to reference angle, velocity and acceleration (rad, rad/s,
rad/s²) for a fixed tuple of device joint names. All are C² continuous: the gait is a truncated
Fourier series fitted to the normative samples (analytic derivatives), the exercises are
minimum-jerk segments (zero velocity and acceleration at every waypoint), and `Blended` joins
them to the patient's current pose and velocity at the start and to a rest pose at the end with a
quintic (minimum-jerk) weight, whose first two derivatives vanish at both ends.

Hot path: ``sample_into(t_s, q, qd, qdd)`` writes into caller-owned arrays with a handful of
vectorised numpy calls and no per-joint Python loop.
"""

from __future__ import annotations

import copy
import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

GAIT_SPEEDS: tuple[str, ...] = ("VerySlow", "Slow", "Free", "Fast", "VeryFast")
GAIT_JOINTS: tuple[str, ...] = ("hip_flexion", "knee_flexion", "ankle_dorsiflexion")
#: Default stride (gait-cycle) period per speed class; the CSV carries no timing. Typical adult
#: cadences of ~75, 92, 105, 115, 125 steps/min (period = 120 / cadence).
DEFAULT_STRIDE_PERIOD_S: dict[str, float] = {
    "VerySlow": 1.6,
    "Slow": 1.3,
    "Free": 1.14,
    "Fast": 1.04,
    "VeryFast": 0.96,
}
#: Paper 000: an ankle dorsi/plantar-flexion excursion takes no less than 6 s.
ANKLE_MIN_EXCURSION_S = 6.0
DEFAULT_MIN_EXCURSION_S = 2.0
DEFAULT_FOURIER_HARMONICS = 10


# --------------------------------------------------------------------------------------------
# Normative data
# --------------------------------------------------------------------------------------------


@lru_cache(maxsize=1)
def load_normative_gait() -> dict[str, dict[str, FloatArray]]:
    """Schwartz 2008 mean sagittal angles (rad) per speed: ``{speed: {"pct": .., joint: ..}}``."""
    path = resources.files("therapy") / "data" / "normative_gait" / "schwartz2008_sagittal.csv"
    rows: dict[str, list[list[float]]] = {s: [] for s in GAIT_SPEEDS}
    with path.open("r", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            rows[row["speed"]].append(
                [
                    float(row["gait_cycle_pct"]),
                    float(row["hip_flexion_deg_mean"]),
                    float(row["knee_flexion_deg_mean"]),
                    float(row["ankle_dorsiflexion_deg_mean"]),
                ]
            )
    out: dict[str, dict[str, FloatArray]] = {}
    for speed, data in rows.items():
        arr = np.array(sorted(data), dtype=np.float64)
        out[speed] = {"pct": arr[:, 0]} | {
            j: np.deg2rad(arr[:, i + 1]) for i, j in enumerate(GAIT_JOINTS)
        }
    return out


def fit_fourier(samples: FloatArray, harmonics: int) -> tuple[float, FloatArray, FloatArray]:
    """Least-squares Fourier fit of one period sampled uniformly (last sample = first + period).

    Returns ``(a0, a, b)`` with ``f(θ) = a0 + Σ a_k cos kθ + b_k sin kθ``, θ ∈ [0, 2π).
    """
    y = np.asarray(samples, dtype=np.float64)
    n = y.size - 1  # 0 % and 100 % are the same instant: average them
    y = y[:n].copy()
    y[0] = 0.5 * (samples[0] + samples[-1])
    if not 1 <= harmonics < n / 2:
        raise ValueError(f"harmonics must be in 1..{(n - 1) // 2}, got {harmonics}")
    theta = 2.0 * np.pi * np.arange(n) / n
    k = np.arange(1, harmonics + 1)
    basis = np.hstack([np.ones((n, 1)), np.cos(np.outer(theta, k)), np.sin(np.outer(theta, k))])
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    return float(coef[0]), coef[1 : harmonics + 1], coef[harmonics + 1 :]


# --------------------------------------------------------------------------------------------
# Minimum-jerk primitives
# --------------------------------------------------------------------------------------------


def min_jerk(x: float) -> tuple[float, float, float]:
    """Quintic blend s(x) = 10x³ − 15x⁴ + 6x⁵ and its first two derivatives, x clipped to [0, 1]."""
    if x <= 0.0:
        return 0.0, 0.0, 0.0
    if x >= 1.0:
        return 1.0, 0.0, 0.0
    x2 = x * x
    x3 = x2 * x
    return (
        x3 * (10.0 - 15.0 * x + 6.0 * x2),
        30.0 * x2 * (1.0 - 2.0 * x + x2),
        60.0 * x * (1.0 - 3.0 * x + 2.0 * x2),
    )


def _min_jerk_v(x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """`min_jerk` on an array already clipped to [0, 1]."""
    x2 = x * x
    return (
        x2 * x * (10.0 - 15.0 * x + 6.0 * x2),
        30.0 * x2 * (1.0 - 2.0 * x + x2),
        60.0 * x * (1.0 - 3.0 * x + 2.0 * x2),
    )


#: Peak velocity of a minimum-jerk move of amplitude Δ over T is 1.875 Δ / T.
MIN_JERK_PEAK_SPEED_FACTOR = 1.875


# --------------------------------------------------------------------------------------------
# Trajectories
# --------------------------------------------------------------------------------------------


class Trajectory:
    """Base: a reference for ``joint_names``; ``duration_s`` is when it is at rest for good."""

    joint_names: tuple[str, ...]
    duration_s: float
    period_s: float | None = None  # periodic part (gait): stride period

    def sample_into(self, t_s: float, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> None:
        raise NotImplementedError

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        n = len(self.joint_names)
        q, qd, qdd = np.empty(n), np.empty(n), np.empty(n)
        self.sample_into(t_s, q, qd, qdd)
        return q, qd, qdd

    def sample_many(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(T, n) arrays; for plots and tests (loops over time)."""
        t = np.asarray(t_s, dtype=np.float64)
        n = len(self.joint_names)
        q, qd, qdd = np.empty((t.size, n)), np.empty((t.size, n)), np.empty((t.size, n))
        for i, ti in enumerate(t):
            self.sample_into(float(ti), q[i], qd[i], qdd[i])
        return q, qd, qdd

    def sample_block(self, t_s: FloatArray, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> None:
        """Samples at the times ``t_s`` (T,) into (T, n) arrays (vectorised where it pays)."""
        for i, ti in enumerate(t_s):
            self.sample_into(float(ti), q[i], qd[i], qdd[i])

    def stride_index(self, t_s: float) -> int:
        """Index of the stride (periodic trajectories) or repetition containing ``t_s``."""
        return 0


def fourier_matrix(
    a: FloatArray, b: FloatArray, k: FloatArray, period_s: float | None
) -> tuple[float, FloatArray]:
    """(ω, W) of a Fourier series ``q(t) = a0 + Σ a_k cos kωt + b_k sin kωt``: ``W`` maps
    ``[cos kωt; sin kωt]`` to the stacked ``[q − a0; q̇; q̈]`` (analytic derivatives)."""
    w = 2.0 * np.pi / float(period_s or 1.0)
    kw = k * w
    rows = np.vstack(
        [
            np.hstack([a, b]),
            np.hstack([b * kw, -a * kw]),
            np.hstack([-a * kw**2, -b * kw**2]),
        ]
    )
    return w, rows


def fourier_block(
    t_s: FloatArray,
    omega: float,
    k: FloatArray,
    w: FloatArray,
    offset: FloatArray,
    q: FloatArray,
    qd: FloatArray,
    qdd: FloatArray,
) -> None:
    """Evaluate a `fourier_matrix` series at the times ``t_s`` into rows of q, q̇, q̈."""
    n = q.shape[1]
    ang = np.multiply.outer(t_s * omega, k)
    out = np.hstack([np.cos(ang), np.sin(ang)]) @ w.T
    out += offset
    q[:] = out[:, :n]
    qd[:] = out[:, n : 2 * n]
    qdd[:] = out[:, 2 * n :]


class PeriodicGait(Trajectory):
    """Normative gait as a Fourier series per joint; both legs half a cycle apart.

    ``joint_names`` are device joints (``left_knee_flexion``…). Sagittal gait joints follow the
    curve (left leg shifted by half a cycle: 0 % = right initial contact); all others hold
    ``hold_rad`` (0 = standing, clipped into range). ``rom_rad`` maps device joint → (lo, hi);
    a curve that does not fit is scaled (then shifted) into ``[lo + margin, hi − margin]``.
    """

    def __init__(
        self,
        joint_names: Sequence[str],
        *,
        speed: str = "Free",
        period_s: float | None = None,
        rom_rad: Mapping[str, tuple[float, float]] | None = None,
        amplitude_scale: float = 1.0,
        rom_margin_rad: float = math.radians(2.0),
        harmonics: int = DEFAULT_FOURIER_HARMONICS,
        left_phase_offset: float = 0.5,
        max_speed_rad_s: Mapping[str, float] | None = None,
        speed_fraction: float = 0.8,
        offsets_rad: Mapping[str, float] | None = None,
    ) -> None:
        if speed not in GAIT_SPEEDS:
            raise ValueError(f"speed must be one of {', '.join(GAIT_SPEEDS)}, got {speed!r}")
        period = DEFAULT_STRIDE_PERIOD_S[speed] if period_s is None else float(period_s)
        if not math.isfinite(period) or not 0.3 <= period <= 10.0:
            raise ValueError(f"period_s must be within 0.3..10 s, got {period_s}")
        if not math.isfinite(amplitude_scale) or not 0.0 <= amplitude_scale <= 1.5:
            raise ValueError(f"amplitude_scale must be within 0..1.5, got {amplitude_scale}")
        self.joint_names = tuple(joint_names)
        self.duration_s = math.inf
        self.period_s = period
        self.speed = speed
        self.harmonics = harmonics
        data = load_normative_gait()[speed]
        n, k_max = len(self.joint_names), harmonics
        a0 = np.zeros(n)
        a = np.zeros((n, k_max))
        b = np.zeros((n, k_max))
        k = np.arange(1, k_max + 1, dtype=np.float64)
        dense = np.linspace(0.0, 2.0 * np.pi, 4097)
        for j, name in enumerate(self.joint_names):
            side, _, joint = name.partition("_")
            lo, hi = (rom_rad or {}).get(name, (-math.inf, math.inf))
            if joint in GAIT_JOINTS:
                c0, ca, cb = fit_fourier(data[joint], harmonics)
                # a clinical offset per joint (e.g. hip −12° for a pelvis held upright)
                c0 += float((offsets_rad or {}).get(joint, 0.0))
                if side == "left" and left_phase_offset:
                    d = 2.0 * np.pi * left_phase_offset * k  # f(θ + Δ): rotate the coefficients
                    ca, cb = ca * np.cos(d) + cb * np.sin(d), cb * np.cos(d) - ca * np.sin(d)
                # amplitude scale about the mean, then fit into the patient's range
                ca, cb = ca * amplitude_scale, cb * amplitude_scale
                curve = c0 + np.cos(np.outer(dense, k)) @ ca + np.sin(np.outer(dense, k)) @ cb
                c0, gain = _fit_into_range(curve, c0, lo + rom_margin_rad, hi - rom_margin_rad)
                vmax = (max_speed_rad_s or {}).get(name)
                if vmax is not None:  # a drive too slow for this cadence: smaller excursion
                    w = 2.0 * np.pi / period
                    rate = w * (
                        -np.sin(np.outer(dense, k)) @ (ca * k)
                        + np.cos(np.outer(dense, k)) @ (cb * k)
                    )
                    peak = gain * float(np.max(np.abs(rate)))
                    if peak > speed_fraction * vmax:
                        gain *= speed_fraction * vmax / peak
                a0[j], a[j], b[j] = c0, ca * gain, cb * gain
            else:
                a0[j] = min(max(0.0, lo + rom_margin_rad), hi - rom_margin_rad)
        self._a0, self._a, self._b = a0, a, b
        self._k = k
        self._ang = np.empty(k_max)
        self._basis = np.empty(2 * k_max)
        self._out = np.empty(3 * n)
        self._offset = np.concatenate([a0, np.zeros(2 * n)])
        self._build_matrix()

    def _build_matrix(self) -> None:
        self._omega, self._w = fourier_matrix(self._a, self._b, self._k, self.period_s)

    def set_period(self, period_s: float) -> None:
        """Change the cadence (between strides: the loop calls it at a stride boundary)."""
        if not math.isfinite(period_s) or not 0.3 <= period_s <= 10.0:
            raise ValueError(f"period_s must be within 0.3..10 s, got {period_s}")
        self.period_s = float(period_s)
        self._build_matrix()

    def sample_into(self, t_s: float, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> None:
        n = q.shape[0]
        np.multiply(self._k, self._omega * t_s, out=self._ang)
        np.cos(self._ang, out=self._basis[: self.harmonics])
        np.sin(self._ang, out=self._basis[self.harmonics :])
        np.dot(self._w, self._basis, out=self._out)
        self._out += self._offset
        q[:] = self._out[:n]
        qd[:] = self._out[n : 2 * n]
        qdd[:] = self._out[2 * n :]

    def sample_block(self, t_s: FloatArray, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> None:
        fourier_block(
            np.asarray(t_s, dtype=np.float64),
            self._omega,
            self._k,
            self._w,
            self._offset,
            q,
            qd,
            qdd,
        )

    def stride_index(self, t_s: float) -> int:
        return int(t_s // float(self.period_s or 1.0))


def _fit_into_range(curve: FloatArray, c0: float, lo: float, hi: float) -> tuple[float, float]:
    """New mean and gain so that ``c0' + gain·(curve − c0)`` lies in [lo, hi]."""
    cmin, cmax = float(curve.min()), float(curve.max())
    if hi <= lo:  # degenerate range: hold the middle
        return 0.5 * (lo + hi) if math.isfinite(lo + hi) else c0, 0.0
    gain = 1.0
    if cmax - cmin > hi - lo:
        gain = (hi - lo) / (cmax - cmin)
    new_min = c0 + gain * (cmin - c0)
    new_max = c0 + gain * (cmax - c0)
    shift = max(0.0, lo - new_min) - max(0.0, new_max - hi)
    return c0 + shift, gain


class MinJerkPath(Trajectory):
    """Piecewise minimum-jerk path through waypoints (rest at each), optionally with dwells.

    ``waypoints`` (m+1, n) with ``durations_s`` (m,): segment i goes from waypoint i to i+1.
    Future segments can be replaced while running (`replace_after`).
    """

    def __init__(
        self,
        joint_names: Sequence[str],
        waypoints: FloatArray,
        durations_s: Sequence[float] | FloatArray,
        *,
        rep_starts: Sequence[int] = (),
    ) -> None:
        self.joint_names = tuple(joint_names)
        wp = np.asarray(waypoints, dtype=np.float64)
        dur = np.asarray(durations_s, dtype=np.float64)
        if wp.ndim != 2 or wp.shape[1] != len(self.joint_names) or wp.shape[0] != dur.size + 1:
            raise ValueError("waypoints must be (segments + 1, joints)")
        if not np.all(np.isfinite(wp)) or not np.all(np.isfinite(dur)) or np.any(dur <= 0):
            raise ValueError("waypoints and durations_s must be finite, durations positive")
        self._wp = wp
        self._dur = dur
        self._t0 = np.concatenate([[0.0], np.cumsum(dur)])
        self.duration_s = float(self._t0[-1])
        self._rep_starts = tuple(rep_starts)
        self._delta = np.diff(wp, axis=0)

    @property
    def waypoints(self) -> FloatArray:
        return self._wp

    def segment_at(self, t_s: float) -> int:
        return int(np.searchsorted(self._t0, t_s, side="right")) - 1

    def sample_into(self, t_s: float, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> None:
        i = self.segment_at(t_s)
        if i < 0:
            q[:] = self._wp[0]
            qd.fill(0.0)
            qdd.fill(0.0)
            return
        if i >= self._dur.size:
            q[:] = self._wp[-1]
            qd.fill(0.0)
            qdd.fill(0.0)
            return
        tseg = self._dur[i]
        s, ds, dds = min_jerk((t_s - self._t0[i]) / tseg)
        d = self._delta[i]
        np.multiply(d, s, out=q)
        q += self._wp[i]
        np.multiply(d, ds / tseg, out=qd)
        np.multiply(d, dds / (tseg * tseg), out=qdd)

    def stride_index(self, t_s: float) -> int:
        seg = self.segment_at(t_s)
        return sum(1 for r in self._rep_starts if r <= seg) - 1 if self._rep_starts else 0

    def replace_after(
        self, t_s: float, waypoints: FloatArray, durations_s: Sequence[float]
    ) -> None:
        """Replace every segment that starts after ``t_s``: the current one is kept (continuity)."""
        i = max(self.segment_at(t_s), 0) + 1  # first waypoint index that may change
        keep_wp = self._wp[: i + 1]
        new_wp = np.vstack([keep_wp, np.asarray(waypoints, dtype=np.float64)])
        new_dur = np.concatenate([self._dur[:i], np.asarray(durations_s, dtype=np.float64)])
        MinJerkPath.__init__(self, self.joint_names, new_wp, new_dur, rep_starts=self._rep_starts)


def excursion_duration_s(
    joint_names: Sequence[str],
    delta_rad: FloatArray,
    *,
    max_speed_rad_s: float | FloatArray = 0.5,
    min_excursion_s: Mapping[str, float] | None = None,
    requested_s: float = 0.0,
) -> float:
    """Shortest allowed duration of a minimum-jerk move: speed limit and per-joint minimum time."""
    mins = {"ankle_dorsiflexion": ANKLE_MIN_EXCURSION_S} | dict(min_excursion_s or {})
    t = max(requested_s, 0.0)
    d = np.abs(np.asarray(delta_rad, dtype=np.float64))
    vmax = np.broadcast_to(np.asarray(max_speed_rad_s, dtype=np.float64), d.shape)
    t = max(t, float(np.max(MIN_JERK_PEAK_SPEED_FACTOR * d / vmax, initial=0.0)))
    for name, dj in zip(joint_names, d, strict=True):
        if dj > 1e-9:
            base = name.split("_", 1)[1] if name.startswith(("left_", "right_")) else name
            t = max(t, mins.get(base, DEFAULT_MIN_EXCURSION_S))
    return t


def _clip_rom(q: FloatArray, names: Sequence[str], rom: Mapping[str, tuple[float, float]]) -> None:
    for j, name in enumerate(names):
        if name in rom:
            lo, hi = rom[name]
            q[..., j] = np.clip(q[..., j], lo, hi)


def exercise(
    joint_names: Sequence[str],
    q_start_rad: FloatArray,
    targets: Sequence[Mapping[str, float]],
    *,
    repetitions: int = 1,
    rom_rad: Mapping[str, tuple[float, float]] | None = None,
    max_speed_rad_s: float = 0.5,
    min_excursion_s: Mapping[str, float] | None = None,
    duration_s: float = 0.0,
    dwell_s: float = 0.5,
) -> MinJerkPath:
    """Single- or multi-joint exercise: from the current pose through ``targets`` and back, × reps.

    ``targets``: list of {device joint: angle rad}; joints not named keep their start angle. Every
    excursion lasts at least the paper-000 minimum (6 s for the ankle) and respects the speed
    limit. Targets are clipped into ``rom_rad`` (a min-jerk move between in-range points stays
    in range). The path ends back at the start pose, at rest.
    """
    names = tuple(joint_names)
    q0 = np.asarray(q_start_rad, dtype=np.float64).copy()
    _clip_rom(q0, names, rom_rad or {})
    if repetitions < 1:
        raise ValueError(f"repetitions must be ≥ 1, got {repetitions}")
    pts: list[FloatArray] = []
    for tgt in targets:
        p = q0.copy()
        for k, v in tgt.items():
            if k not in names:
                raise ValueError(f"target joint {k!r} is not one of {names}")
            if not math.isfinite(v):
                raise ValueError(f"target for {k} must be finite")
            p[names.index(k)] = v
        _clip_rom(p, names, rom_rad or {})
        pts.append(p)
    if not pts:
        raise ValueError("targets must name at least one pose")
    wps = [q0]
    starts = []
    for _ in range(repetitions):
        starts.append(len(wps) - 1)
        wps.extend(pts + [q0])
    return _path_with_dwells(
        names, wps, starts, max_speed_rad_s, min_excursion_s, duration_s, dwell_s
    )


def _path_with_dwells(
    names: tuple[str, ...],
    wps: list[FloatArray],
    rep_starts: list[int],
    max_speed_rad_s: float,
    min_excursion_s: Mapping[str, float] | None,
    duration_s: float,
    dwell_s: float,
) -> MinJerkPath:
    out_wp = [wps[0]]
    out_dur: list[float] = []
    out_starts: list[int] = []
    for i in range(len(wps) - 1):
        if i in rep_starts:
            out_starts.append(len(out_dur))
        delta = wps[i + 1] - wps[i]
        out_dur.append(
            excursion_duration_s(
                names,
                delta,
                max_speed_rad_s=max_speed_rad_s,
                min_excursion_s=min_excursion_s,
                requested_s=duration_s,
            )
            if np.any(np.abs(delta) > 1e-9)
            else max(dwell_s, 1e-3)
        )
        out_wp.append(wps[i + 1])
        if dwell_s > 0 and i < len(wps) - 2:
            out_dur.append(dwell_s)
            out_wp.append(wps[i + 1])
    return MinJerkPath(names, np.array(out_wp), out_dur, rep_starts=out_starts)


def _leg_pose(names: Sequence[str], legs: Sequence[str], angles: Mapping[str, float]) -> dict:
    out = {}
    for name in names:
        side, _, joint = name.partition("_")
        if side in legs and joint in angles:
            out[name] = angles[joint]
    return out


SEATED_POSE_RAD = {
    "hip_flexion": math.radians(90),
    "knee_flexion": math.radians(90),
    "ankle_dorsiflexion": 0.0,
}
LEAN_POSE_RAD = {
    "hip_flexion": math.radians(105),
    "knee_flexion": math.radians(90),
    "ankle_dorsiflexion": math.radians(10),
}
STAND_POSE_RAD = {"hip_flexion": 0.0, "knee_flexion": 0.0, "ankle_dorsiflexion": 0.0}


def sit_to_stand(
    joint_names: Sequence[str],
    q_start_rad: FloatArray,
    *,
    repetitions: int = 1,
    rom_rad: Mapping[str, tuple[float, float]] | None = None,
    rise_s: float = 3.0,
    max_speed_rad_s: float = 1.0,
    dwell_s: float = 1.0,
) -> MinJerkPath:
    """Seated → forward lean → stand (→ back to seated for the next repetition), both legs."""
    names = tuple(joint_names)
    legs = ("left", "right")
    seated = _leg_pose(names, legs, SEATED_POSE_RAD)
    lean = _leg_pose(names, legs, LEAN_POSE_RAD)
    stand = _leg_pose(names, legs, STAND_POSE_RAD)
    targets: list[Mapping[str, float]] = []
    for r in range(repetitions):
        targets += [seated, lean, stand] if r == 0 else [lean, stand]
        if r < repetitions - 1:
            targets.append(seated)
    return _chain_targets(names, q_start_rad, targets, rom_rad, max_speed_rad_s, rise_s, dwell_s)


def step_up(
    joint_names: Sequence[str],
    q_start_rad: FloatArray,
    peaks_rad: Sequence[Mapping[str, float]],
    *,
    leg: str = "right",
    rom_rad: Mapping[str, tuple[float, float]] | None = None,
    max_speed_rad_s: float = 1.0,
    step_s: float = 1.5,
    dwell_s: float = 0.3,
) -> StepUp:
    """Step up (stairs, kerbs; paper 003): per repetition peak hip/knee/ankle angles.

    ``peaks_rad``: one mapping per repetition, e.g. ``{"hip_flexion": 1.0, "knee_flexion": 1.4}``
    (leg joint names without side). Use `StepUp.set_peaks` to change the coming repetitions.
    """
    return StepUp(
        joint_names, q_start_rad, peaks_rad, leg, rom_rad, max_speed_rad_s, step_s, dwell_s
    )


class StepUp(MinJerkPath):
    """Lift (peak) → place on the step (lower) → extend to standing, once per repetition."""

    def __init__(
        self,
        joint_names: Sequence[str],
        q_start_rad: FloatArray,
        peaks_rad: Sequence[Mapping[str, float]],
        leg: str,
        rom_rad: Mapping[str, tuple[float, float]] | None,
        max_speed_rad_s: float,
        step_s: float,
        dwell_s: float,
    ) -> None:
        if leg not in ("left", "right"):
            raise ValueError(f"leg must be 'left' or 'right', got {leg!r}")
        if not peaks_rad:
            raise ValueError("peaks_rad must hold at least one repetition")
        self._leg = leg
        self._rom = dict(rom_rad or {})
        self._vmax = max_speed_rad_s
        self._step_s = step_s
        self._dwell_s = dwell_s
        names = tuple(joint_names)
        q0 = np.asarray(q_start_rad, dtype=np.float64).copy()
        wp, dur = self._segments(names, q0, list(peaks_rad))
        MinJerkPath.__init__(self, names, wp, dur, rep_starts=self._starts(0, len(peaks_rad)))

    def _starts(self, seg0: int, reps: int) -> list[int]:
        per_rep = 6 if self._dwell_s > 0 else 3  # 3 moves, each followed by a dwell
        return [seg0 + per_rep * k for k in range(reps)]

    def _segments(
        self, names: tuple[str, ...], q_from: FloatArray, peaks: list[Mapping[str, float]]
    ) -> tuple[FloatArray, list[float]]:
        targets: list[Mapping[str, float]] = []
        for pk in peaks:
            for k, v in pk.items():
                if k not in GAIT_JOINTS or not math.isfinite(v):
                    raise ValueError(f"peak {k}={v} must be a finite hip/knee/ankle angle")
            place = {k: 0.5 * v for k, v in pk.items() if k != "ankle_dorsiflexion"}
            targets += [
                _leg_pose(names, (self._leg,), pk),
                _leg_pose(names, (self._leg,), place),
                _leg_pose(names, (self._leg,), STAND_POSE_RAD),
            ]
        path = _chain_targets(
            names, q_from, targets, self._rom, self._vmax, self._step_s, self._dwell_s
        )
        return path.waypoints, list(path._dur)

    def set_peaks(self, t_s: float, peaks_rad: Sequence[Mapping[str, float]]) -> None:
        """Replace the repetitions not yet begun at ``t_s`` (the current one is finished)."""
        seg = self.segment_at(t_s)
        later = [s for s in self._rep_starts if s > seg]
        i = later[0] if later else self._dur.size  # waypoint where the new reps start
        q_from = self._wp[i]
        wp, dur = self._segments(self.joint_names, q_from, list(peaks_rad))
        if not later and self._dwell_s > 0:  # a dwell between the old end and the new reps
            wp = np.vstack([q_from, wp])
            dur = [self._dwell_s, *dur]
        starts = [s for s in self._rep_starts if s < i]
        starts += self._starts(i + (1 if not later and self._dwell_s > 0 else 0), len(peaks_rad))
        new_wp = np.vstack([self._wp[: i + 1], wp[1:]])
        new_dur = np.concatenate([self._dur[:i], dur])
        MinJerkPath.__init__(self, self.joint_names, new_wp, new_dur, rep_starts=starts)


def _chain_targets(
    names: tuple[str, ...],
    q_start_rad: FloatArray,
    targets: Sequence[Mapping[str, float]],
    rom_rad: Mapping[str, tuple[float, float]] | None,
    max_speed_rad_s: float,
    move_s: float,
    dwell_s: float,
) -> MinJerkPath:
    q0 = np.asarray(q_start_rad, dtype=np.float64).copy()
    wps = [q0]
    for tgt in targets:
        p = wps[-1].copy()
        for k, v in tgt.items():
            p[names.index(k)] = v
        _clip_rom(p, names, rom_rad or {})
        wps.append(p)
    return _path_with_dwells(names, wps, [0], max_speed_rad_s, None, move_s, dwell_s)


class Blended(Trajectory):
    """Wraps a trajectory: starts at the current pose and velocity, ends at rest.

    Blend-in over ``blend_in_s`` from ``p(t) = q0 + v0·τ·(1 − e^(−t/τ))`` (position q0 and
    velocity v0 at t = 0, settling) to the inner trajectory; from ``end_s`` the inner trajectory
    blends out to ``q_rest`` over ``blend_out_s``. Weights are quintic, so the result is C².
    `request_end` moves the end earlier while running (stop), keeping continuity.
    """

    def __init__(
        self,
        inner: Trajectory,
        q0_rad: FloatArray,
        qd0_rad_s: FloatArray | None = None,
        *,
        blend_in_s: float = 2.0,
        end_s: float | None = None,
        blend_out_s: float = 2.0,
        q_rest_rad: FloatArray | None = None,
        settle_s: float = 0.2,
    ) -> None:
        n = len(inner.joint_names)
        self.inner = inner
        self.joint_names = inner.joint_names
        self.period_s = inner.period_s
        self.q0 = np.array(q0_rad, dtype=np.float64).reshape(n)
        v0 = np.zeros(n) if qd0_rad_s is None else np.array(qd0_rad_s, dtype=np.float64)
        self.v0 = np.nan_to_num(v0.reshape(n), nan=0.0, posinf=0.0, neginf=0.0)
        if not np.all(np.isfinite(self.q0)):
            raise ValueError("q0_rad must be finite")
        self.blend_in_s = max(float(blend_in_s), 0.0)
        self.blend_out_s = max(float(blend_out_s), 1e-3)
        self._blend_out_nominal = self.blend_out_s
        inner_end = inner.duration_s
        self.end_s = float(end_s) if end_s is not None else inner_end
        if not math.isfinite(self.end_s):
            raise ValueError("a periodic trajectory needs an end_s")
        if math.isfinite(inner_end) and end_s is None:
            self.end_s = inner_end  # inner ends at rest already: blend over its final hold
        self.q_rest = (
            self.q0.copy() if q_rest_rad is None else np.array(q_rest_rad, dtype=np.float64)
        )
        self.settle_s = settle_s
        self.duration_s = self.end_s + self.blend_out_s
        self._p = np.empty(n)
        self._pd = np.empty(n)
        self._tmp = np.empty(n)

    def blend_out_needed_s(self, t_s: float, blend_speed_rad_s: float = 0.5) -> float:
        """How long a blend-out starting at ``t_s`` must last so that the move to rest stays
        slow: the minimum-jerk peak speed 1.875·Δq/T ≤ ``blend_speed_rad_s``."""
        q, _, _ = self.inner.sample(max(t_s, 0.0))
        dist = float(np.max(np.abs(q - self.q_rest), initial=0.0))
        return max(self._blend_out_nominal, MIN_JERK_PEAK_SPEED_FACTOR * dist / blend_speed_rad_s)

    def request_end(self, t_s: float, blend_speed_rad_s: float = 0.5) -> None:
        """Start blending out to rest at ``t_s`` (no later than already planned); the blend
        lasts long enough to keep the move to rest slow (`blend_out_needed_s`)."""
        if t_s < self.end_s:
            self.end_s = max(float(t_s), 0.0)
            self.blend_out_s = self.blend_out_needed_s(self.end_s, blend_speed_rad_s)
            self.duration_s = self.end_s + self.blend_out_s

    def end_by(self, t_s: float) -> None:
        """Be at rest by ``t_s``: the latest end whose (slow) blend-out fits before it."""
        end = t_s - self.blend_out_s
        for _ in range(4):
            end = max(t_s - self.blend_out_needed_s(end), 0.0)
        self.request_end(end)

    def restarted_from(self, q0_rad: FloatArray, qd0_rad_s: FloatArray | None = None) -> Blended:
        """The same trajectory (inner part shared, same end and blends) blending in from another
        start pose and velocity: what a plan built from that pose would be, when the inner
        part does not depend on the start pose (a periodic gait)."""
        out = copy.copy(self)
        n = len(self.inner.joint_names)
        out.q0 = np.array(q0_rad, dtype=np.float64).reshape(n)
        v0 = np.zeros(n) if qd0_rad_s is None else np.array(qd0_rad_s, dtype=np.float64)
        out.v0 = np.nan_to_num(v0.reshape(n), nan=0.0, posinf=0.0, neginf=0.0)
        if not np.all(np.isfinite(out.q0)):
            raise ValueError("q0_rad must be finite")
        out.q_rest = self.q_rest.copy()
        out._p, out._pd, out._tmp = np.empty(n), np.empty(n), np.empty(n)
        return out

    def stride_index(self, t_s: float) -> int:
        return self.inner.stride_index(t_s)

    def steady_between(self, t0_s: float, t1_s: float) -> bool:
        """True when [t0, t1] lies in the inner trajectory's own part (no blending)."""
        return t0_s >= self.blend_in_s and t1_s <= self.end_s

    def sample_block(self, t_s: FloatArray, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> None:
        t = np.asarray(t_s, dtype=np.float64)
        self.inner.sample_block(t, q, qd, qdd)
        if t.size == 0 or self.steady_between(float(t[0]), float(t[-1])):
            return
        done = t >= self.end_s + self.blend_out_s
        if self.blend_in_s > 0 and t[0] < self.blend_in_s:
            x = np.clip(t / self.blend_in_s, 0.0, 1.0)[:, None]
            s, ds, dds = _min_jerk_v(x)
            ds = ds / self.blend_in_s
            dds = dds / self.blend_in_s**2
            tau = self.settle_s
            e = np.exp(-t / tau)[:, None]
            p = self.q0 + self.v0 * tau * (1.0 - e)
            pd = self.v0 * e
            pdd = -self.v0 * e / tau
            f, fd, fdd = q.copy(), qd.copy(), qdd.copy()
            q[:] = (1.0 - s) * p + s * f
            qd[:] = (1.0 - s) * pd + s * fd + ds * (f - p)
            qdd[:] = (1.0 - s) * pdd + s * fdd + 2.0 * ds * (fd - pd) + dds * (f - p)
        if t[-1] > self.end_s:
            x = np.clip((t - self.end_s) / self.blend_out_s, 0.0, 1.0)[:, None]
            s, ds, dds = _min_jerk_v(x)
            ds = ds / self.blend_out_s
            dds = dds / self.blend_out_s**2
            f, fd, fdd = q.copy(), qd.copy(), qdd.copy()
            d = self.q_rest - f
            q[:] = f + s * d
            qd[:] = (1.0 - s) * fd + ds * d
            qdd[:] = (1.0 - s) * fdd - 2.0 * ds * fd + dds * d
        if done.any():
            q[done] = self.q_rest
            qd[done] = 0.0
            qdd[done] = 0.0

    def sample_into(self, t_s: float, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> None:
        if t_s >= self.end_s + self.blend_out_s:
            q[:] = self.q_rest
            qd.fill(0.0)
            qdd.fill(0.0)
            return
        self.inner.sample_into(t_s, q, qd, qdd)
        if t_s < self.blend_in_s:
            # q = (1-s) p + s f ; derivatives by the product rule
            s, ds, dds = min_jerk(t_s / self.blend_in_s) if self.blend_in_s > 0 else (1, 0, 0)
            ds /= self.blend_in_s or 1.0
            dds /= (self.blend_in_s or 1.0) ** 2
            tau = self.settle_s
            e = math.exp(-t_s / tau)
            p, pd, tmp = self._p, self._pd, self._tmp
            np.multiply(self.v0, tau * (1.0 - e), out=p)
            p += self.q0
            np.multiply(self.v0, e, out=pd)
            # pdd = -v0 e / tau
            np.subtract(q, p, out=tmp)  # f - p
            qdd *= s
            qdd += tmp * dds
            qdd += (1.0 - s) * (-e / tau) * self.v0
            qdd += 2.0 * ds * (qd - pd)
            qd *= s
            qd += tmp * ds
            qd += (1.0 - s) * pd
            q *= s
            q += (1.0 - s) * p
        if t_s > self.end_s:
            s, ds, dds = min_jerk((t_s - self.end_s) / self.blend_out_s)
            ds /= self.blend_out_s
            dds /= self.blend_out_s**2
            tmp = self._tmp
            np.subtract(self.q_rest, q, out=tmp)  # rest - f
            qdd *= 1.0 - s
            qdd += tmp * dds
            qdd -= 2.0 * ds * qd
            qd *= 1.0 - s
            qd += tmp * ds
            q *= 1.0 - s
            q += s * self.q_rest


@dataclass
class PlaybackClock:
    """Trajectory time τ advancing at a smoothly varying rate r ∈ [0, 1] (pause / resume).

    Chain rule: q = f(τ), q̇ = f'(τ)·r, q̈ = f''(τ)·r² + f'(τ)·ṙ. The rate moves between values
    along a minimum-jerk ramp of ``ramp_s``, so pausing never jumps the reference velocity.
    """

    ramp_s: float = 0.5
    tau_s: float = 0.0
    rate: float = 1.0
    rate_dot: float = 0.0
    _from: float = 1.0
    _to: float = 1.0
    _t_ramp: float = 0.0

    def set_rate(self, target: float) -> None:
        self._from, self._to, self._t_ramp = self.rate, min(max(target, 0.0), 1.0), 0.0

    @property
    def ramp_elapsed_s(self) -> float:
        """Time into the current rate ramp (a compiled tick advances it too)."""
        return self._t_ramp

    @ramp_elapsed_s.setter
    def ramp_elapsed_s(self, value: float) -> None:
        self._t_ramp = value

    @property
    def ramp_from_rate(self) -> float:
        """The rate the current ramp started from (1.0: never paused, or fully resumed)."""
        return self._from

    def advance(self, dt_s: float) -> None:
        if self.rate != self._to or self._t_ramp < self.ramp_s:
            self._t_ramp += dt_s
            s, ds, _ = min_jerk(self._t_ramp / self.ramp_s)
            self.rate = self._from + (self._to - self._from) * s
            self.rate_dot = (self._to - self._from) * ds / self.ramp_s
        else:
            self.rate_dot = 0.0
        self.tau_s += self.rate * dt_s

    def preview(self, steps: int, dt_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """τ, rate and rate derivative of the next ``steps`` advances (the clock is unchanged)."""
        c = PlaybackClock(
            self.ramp_s, self.tau_s, self.rate, self.rate_dot, self._from, self._to, self._t_ramp
        )
        out = np.empty((3, steps))
        if self.steady:
            out[0] = self.tau_s + dt_s * np.arange(1, steps + 1)
            out[1] = 1.0
            out[2] = 0.0
            return out[0], out[1], out[2]
        for i in range(steps):
            c.advance(dt_s)
            out[0, i], out[1, i], out[2, i] = c.tau_s, c.rate, c.rate_dot
        return out[0], out[1], out[2]

    @property
    def steady(self) -> bool:
        return self.rate == 1.0 and self.rate_dot == 0.0 and self._to == 1.0

    def apply(self, qd: FloatArray, qdd: FloatArray) -> None:
        """Turn f'(τ), f''(τ) (in place) into time derivatives."""
        if self.steady:
            return
        qdd *= self.rate * self.rate
        qdd += self.rate_dot * qd
        qd *= self.rate


def build_trajectory(
    kind: str,
    joint_names: Sequence[str],
    q0_rad: FloatArray,
    qd0_rad_s: FloatArray | None = None,
    *,
    duration_s: float = 20.0,
    speed: str = "Free",
    period_s: float | None = None,
    rom_rad: Mapping[str, tuple[float, float]] | None = None,
    amplitude_scale: float = 1.0,
    blend_s: float = 2.0,
    options: Mapping[str, object] | None = None,
    max_speed_rad_s: Mapping[str, float] | None = None,
    offsets_rad: Mapping[str, float] | None = None,
) -> Blended:
    """One entry point for plans: ``kind`` in gait | exercise | sit_to_stand | step_up | hold."""
    names = tuple(joint_names)
    q0 = np.asarray(q0_rad, dtype=np.float64)
    opts = dict(options or {})
    rom = dict(rom_rad or {})
    q_rest = q0.copy()
    _clip_rom(q_rest, names, rom)
    inner: Trajectory
    end: float | None
    if kind == "gait":
        inner = PeriodicGait(
            names,
            speed=speed,
            period_s=period_s,
            rom_rad=rom,
            amplitude_scale=amplitude_scale,
            max_speed_rad_s=max_speed_rad_s,
            offsets_rad=offsets_rad,
        )
        end = max(duration_s - blend_s, blend_s)
        q_rest = np.zeros(len(names))  # standing, inside the range
        margin = math.radians(2.0)
        for j, name in enumerate(names):
            lo, hi = rom.get(name, (-math.inf, math.inf))
            q_rest[j] = min(max(0.0, lo + margin), hi - margin)
    elif kind == "exercise":
        targets = opts.get("targets")
        if not targets:
            targets = [_leg_pose(names, ("left", "right"), {"knee_flexion": math.radians(60)})]
        inner = exercise(
            names,
            q0,
            list(targets),  # type: ignore[call-overload]
            repetitions=int(opts.get("repetitions", 3)),  # type: ignore[call-overload]
            rom_rad=rom,
        )
        end = None
    elif kind == "sit_to_stand":
        inner = sit_to_stand(names, q0, repetitions=int(opts.get("repetitions", 2)), rom_rad=rom)  # type: ignore[call-overload]
        end = None
    elif kind == "step_up":
        peaks = opts.get("peaks") or [
            {"hip_flexion": math.radians(h), "knee_flexion": math.radians(k)}
            for h, k in ((45, 70), (55, 80), (40, 60))
        ]
        inner = step_up(names, q0, list(peaks), leg=str(opts.get("leg", "right")), rom_rad=rom)  # type: ignore[call-overload]
        end = None
    elif kind == "hold":
        inner = MinJerkPath(names, np.vstack([q_rest, q_rest]), [max(duration_s, 1e-3)])
        end = None
    else:
        raise ValueError(
            f"trajectory must be one of gait, exercise, sit_to_stand, step_up, hold; got {kind!r}"
        )
    if isinstance(inner, MinJerkPath):
        q_rest = inner.waypoints[-1].copy()  # the path itself ends at rest
    return Blended(
        inner,
        q0,
        qd0_rad_s,
        blend_in_s=blend_s if kind == "gait" else 0.5,
        end_s=end,
        blend_out_s=blend_s if kind == "gait" else 0.5,
        q_rest_rad=q_rest,
    )


TRAJECTORY_KINDS: tuple[str, ...] = ("gait", "exercise", "sit_to_stand", "step_up", "hold")
