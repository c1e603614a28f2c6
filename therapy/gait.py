"""Gait events and gait metrics from the plantar vertical force of each foot.

Heel strike (initial contact) and toe-off are found per foot from the vertical force with a
detector built for recorded, imperfect signals:

1. dropouts (NaN / inf / absurd samples) are bridged by linear interpolation;
2. a short centred moving average (``smooth_s``) takes off sensor noise;
3. the thresholds are relative to the signal itself: the swing-phase baseline (which absorbs a
   sensor offset or a pedal preload) and the span up to the 98th percentile — not to body weight,
   because body-weight support or a back load changes the loading;
4. a hysteresis pair (``on_fraction`` > ``off_fraction`` of the span) ignores noise around one
   threshold;
5. debouncing by duration: swing gaps shorter than ``min_swing_s`` are dropouts inside a stance
   and are bridged, then stance blips shorter than ``min_stance_s`` are spikes and are removed;
6. each event is moved from its hysteresis crossing to where the force leaves / returns to the
   baseline (``refine_fraction`` of the span, never inside the noise band), so stance time is
   not biased short by the detection thresholds.

A stride is one gait cycle of one foot: heel strike to the next heel strike of the same foot.
Strides longer than ``max_stride_s`` (a pause) or shorter than ``min_stride_s`` are dropped.
Symmetry indices are Robinson's: ``SI = 100 · (L − R) / (½ (L + R))`` in %, 0 = symmetric,
positive when the left value is larger.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]

SIDES: tuple[str, str] = ("left", "right")


@dataclass(frozen=True)
class GaitDetectionConfig:
    """Tuning of the heel-strike / toe-off detector (fractions are of the signal span)."""

    on_fraction: float = 0.10
    off_fraction: float = 0.05
    refine_fraction: float = 0.02
    smooth_s: float = 0.010
    min_stance_s: float = 0.15
    min_swing_s: float = 0.10
    min_stride_s: float = 0.40
    max_stride_s: float = 4.0
    min_span_n: float = 20.0  # a foot whose force varies less than this is not walking
    refine_window_s: float = 0.15
    # a heel strike less than this fraction of the typical stride after the previous one is a
    # long dropout splitting one stance (not a new step): the two stances are merged
    split_stride_fraction: float = 0.6

    def __post_init__(self) -> None:
        if not 0.0 < self.off_fraction < self.on_fraction < 1.0:
            raise ValueError("need 0 < off_fraction < on_fraction < 1")
        if not 0.0 < self.refine_fraction <= self.off_fraction:
            raise ValueError("need 0 < refine_fraction <= off_fraction")
        for name in (
            "smooth_s",
            "min_stance_s",
            "min_swing_s",
            "min_stride_s",
            "max_stride_s",
            "min_span_n",
            "refine_window_s",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.max_stride_s <= self.min_stride_s:
            raise ValueError("max_stride_s must be greater than min_stride_s")


@dataclass(frozen=True)
class FootContact:
    """Contact phases of one foot. Indices are sample numbers; a stance is [start, end)."""

    contact: BoolArray  # per sample, True in stance
    stance_start: IntArray  # heel strikes (index 0 if the record starts in stance)
    stance_end: IntArray  # toe-offs (len(force) if the record ends in stance)
    heel_strike: IntArray  # stance starts that are real events (not the record's start)
    toe_off: IntArray  # stance ends that are real events (not the record's end)
    force_n: FloatArray  # the cleaned (bridged, smoothed) force
    baseline_n: float
    span_n: float
    on_n: float
    off_n: float


def _as_force(name: str, values: ArrayLike) -> FloatArray:
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {x.shape}")
    return x


def _bridge_dropouts(x: FloatArray, max_abs: float = 1e6) -> FloatArray:
    # NaN / inf and physically absurd magnitudes (> 1 MN, > 1000 km) are sensor dropouts.
    with np.errstate(invalid="ignore"):
        good = np.abs(x) < max_abs
    if good.all():
        return x
    if not good.any():
        return np.zeros_like(x)
    idx = np.arange(x.size, dtype=np.float64)
    return np.interp(idx, idx[good], x[good])


def moving_average(x: FloatArray, width: int) -> FloatArray:
    """Centred moving average over ``width`` samples (odd), shrinking at the ends. O(n)."""
    if width <= 1 or x.size == 0:
        return x.copy()
    half = width // 2
    c = np.concatenate(([0.0], np.cumsum(x)))
    i = np.arange(x.size)
    lo = np.clip(i - half, 0, x.size)
    hi = np.clip(i + half + 1, 0, x.size)
    return (c[hi] - c[lo]) / (hi - lo)


def hysteresis(x: FloatArray, on: float, off: float) -> BoolArray:
    """True from where ``x`` reaches ``on`` until it falls to ``off`` (vectorised)."""
    code = np.full(x.size, -1, dtype=np.int8)
    code[x >= on] = 1
    code[x <= off] = 0
    if x.size == 0:
        return np.zeros(0, dtype=bool)
    if code[0] < 0:
        code[0] = 1 if x[0] >= 0.5 * (on + off) else 0
    last = np.where(code >= 0, np.arange(x.size), 0)
    np.maximum.accumulate(last, out=last)
    return code[last] == 1


def _runs(state: BoolArray) -> tuple[IntArray, IntArray, BoolArray]:
    change = np.flatnonzero(state[1:] != state[:-1]) + 1
    starts = np.concatenate(([0], change)).astype(np.intp)
    ends = np.concatenate((change, [state.size])).astype(np.intp)
    return starts, ends, state[starts]


def _drop_short_runs(state: BoolArray, value: bool, min_len: int) -> BoolArray:
    """Flip interior runs of ``value`` shorter than ``min_len`` samples."""
    if min_len <= 1 or state.size == 0:
        return state
    starts, ends, values = _runs(state)
    lengths = ends - starts
    interior = np.ones(values.size, dtype=bool)
    interior[0] = interior[-1] = False
    flip = (values == value) & (lengths < min_len) & interior
    if not flip.any():
        return state
    new_values = np.where(flip, not value, values)
    return np.repeat(new_values, lengths)


def detect_contact(
    force_n: ArrayLike,
    fs_hz: float,
    *,
    config: GaitDetectionConfig | None = None,
) -> FootContact:
    """Stance phases of one foot from its vertical force (see the module docstring)."""
    cfg = config or GaitDetectionConfig()
    if not (np.isfinite(fs_hz) and fs_hz > 0.0):
        raise ValueError(f"fs_hz must be a positive finite number, got {fs_hz!r}")
    raw = _bridge_dropouts(_as_force("force_n", force_n))
    n = raw.size
    width = max(1, int(round(cfg.smooth_s * fs_hz)) | 1)
    xs = moving_average(raw, width)
    empty = np.zeros(0, dtype=np.intp)
    if n < 3:
        return FootContact(np.zeros(n, bool), empty, empty, empty, empty, xs, 0.0, 0.0, 0.0, 0.0)

    p2, p98 = np.percentile(xs, [2.0, 98.0])
    swing_like = xs <= p2 + cfg.off_fraction * (p98 - p2)
    baseline = float(np.median(xs[swing_like]))
    span = float(p98 - baseline)
    if span < cfg.min_span_n:
        # Not walking: the foot is either loaded the whole time or never.
        loaded = bool(np.median(xs) >= cfg.min_span_n)
        contact = np.full(n, loaded)
        starts = np.array([0], np.intp) if loaded else empty
        ends = np.array([n], np.intp) if loaded else empty
        return FootContact(contact, starts, ends, empty, empty, xs, baseline, span, 0.0, 0.0)

    on = baseline + cfg.on_fraction * span
    off = baseline + cfg.off_fraction * span
    state = hysteresis(xs, on, off)
    state = _drop_short_runs(state, False, int(round(cfg.min_swing_s * fs_hz)))
    state = _drop_short_runs(state, True, int(round(cfg.min_stance_s * fs_hz)))
    starts, ends, values = _runs(state)
    st_start = starts[values]
    st_end = ends[values]

    # Refine events to where the force leaves the baseline noise band.
    raw_noise_sd = 1.4826 * float(np.median(np.abs(np.diff(raw)))) / np.sqrt(2.0)
    level = baseline + max(cfg.refine_fraction * span, 4.0 * raw_noise_sd / np.sqrt(width))
    below = xs <= level
    idx = np.arange(n)
    last_below = np.maximum.accumulate(np.where(below, idx, -1))
    next_below = np.minimum.accumulate(np.where(below, idx, n)[::-1])[::-1]
    window = max(1, int(round(cfg.refine_window_s * fs_hz)))
    prev_end = np.concatenate(([0], st_end[:-1]))
    next_start = np.concatenate((st_start[1:], [n]))

    hs = st_start.copy()
    real_hs = hs > 0
    cand = last_below[np.maximum(hs - 1, 0)] + 1
    ok = real_hs & (cand >= hs - window) & (cand > prev_end)
    hs[ok] = cand[ok]

    to = st_end.copy()
    real_to = to < n
    cand = next_below[np.minimum(to, n - 1)]
    ok = real_to & (cand <= to + window) & (cand < next_start)
    to[ok] = cand[ok]
    hs, to = _merge_split_stances(hs, to, cfg.split_stride_fraction)
    real_hs = hs > 0
    real_to = to < n

    delta = np.zeros(n + 1, dtype=np.int64)
    np.add.at(delta, hs, 1)
    np.add.at(delta, to, -1)
    contact = np.cumsum(delta[:-1]) > 0
    return FootContact(
        contact=contact,
        stance_start=hs,
        stance_end=to,
        heel_strike=hs[real_hs],
        toe_off=to[real_to],
        force_n=xs,
        baseline_n=baseline,
        span_n=span,
        on_n=on,
        off_n=off,
    )


def _merge_split_stances(
    start: IntArray, end: IntArray, fraction: float
) -> tuple[IntArray, IntArray]:
    """Merge stances whose start comes implausibly soon after the previous one's (a dropout
    longer than ``min_swing_s`` in the middle of a stance), judged against the typical stride."""
    if start.size < 4 or fraction <= 0.0:
        return start, end
    interior = start[start > 0]
    if interior.size < 3:
        return start, end
    # 75th percentile, not the median: each split adds two short intervals, so up to a third
    # of the stances may be split before the typical stride is misjudged
    typical = float(np.percentile(np.diff(interior), 75.0))
    keep_start = [int(start[0])]
    keep_end = [int(end[0])]
    for a, b in zip(start[1:].tolist(), end[1:].tolist(), strict=True):
        if keep_start[-1] > 0 and a - keep_start[-1] < fraction * typical:
            keep_end[-1] = b  # same stance: the dropout's gap is filled
        else:
            keep_start.append(a)
            keep_end.append(b)
    return np.asarray(keep_start, dtype=np.intp), np.asarray(keep_end, dtype=np.intp)


def symmetry_index(left: float | None, right: float | None) -> float | None:
    """Robinson's symmetry index in % (0 = symmetric, > 0 when left is larger)."""
    if left is None or right is None:
        return None
    mean = 0.5 * (left + right)
    if not np.isfinite(mean) or abs(mean) < 1e-12:
        return None
    return float(100.0 * (left - right) / mean)


def _mean(values: FloatArray) -> float | None:
    return float(np.mean(values)) if values.size else None


@dataclass(frozen=True)
class FootStrides:
    """Complete strides of one foot (arrays of equal length, sample indices)."""

    start: IntArray  # heel strike
    toe_off: IntArray
    end: IntArray  # next heel strike of the same foot


def foot_strides(foot: FootContact, fs_hz: float, config: GaitDetectionConfig) -> FootStrides:
    """Heel strike → next heel strike, with the toe-off between them; implausible ones dropped."""
    hs_all = foot.stance_start
    if hs_all.size < 2:
        e = np.zeros(0, dtype=np.intp)
        return FootStrides(e, e, e)
    start = hs_all[:-1]
    end = hs_all[1:]
    toe = foot.stance_end[:-1]
    dur_s = (end - start) / fs_hz
    keep = (
        (start > 0)
        & (toe > start)
        & (toe < end)
        & (dur_s >= config.min_stride_s)
        & (dur_s <= config.max_stride_s)
    )
    return FootStrides(start[keep], toe[keep], end[keep])


def _cop_stats(
    cop_m: FloatArray | None, foot: FootContact, strides: FootStrides, width: int
) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """Per-stride COP path length and AP excursion during stance; mean stance COP path.

    Only samples loaded above the ``on`` threshold count: at the light loads around heel strike
    and toe-off (and in swing) the COP of a force plate or insole is undefined / noise.
    """
    k = strides.start.size
    if cop_m is None or k == 0:
        nan = np.full(k, np.nan)
        return nan, nan, None
    loaded = foot.force_n >= foot.on_n
    x = moving_average(_bridge_dropouts(cop_m[:, 0]), width)
    y = moving_average(_bridge_dropouts(cop_m[:, 1]), width)
    step = np.hypot(np.diff(x), np.diff(y))
    step[~(loaded[1:] & loaded[:-1])] = 0.0
    cum = np.concatenate(([0.0], np.cumsum(step)))
    path = cum[strides.toe_off - 1] - cum[strides.start]
    bounds = np.empty(2 * k, dtype=np.intp)
    bounds[0::2] = strides.start
    bounds[1::2] = strides.toe_off
    x_loaded = np.where(loaded, x, np.nan)
    xmax = np.fmax.reduceat(x_loaded, bounds)[0::2]
    xmin = np.fmin.reduceat(x_loaded, bounds)[0::2]
    # Mean path over the loaded part of stance, resampled to 51 points per stance.
    lo = strides.start.copy()
    hi = strides.toe_off - 1
    cum_loaded = np.concatenate(([0], np.cumsum(loaded, dtype=np.int64)))
    has_load = cum_loaded[strides.toe_off] - cum_loaded[strides.start] > 1
    if not has_load.any():
        return path, xmax - xmin, None
    idx = np.arange(loaded.size)
    next_loaded = np.minimum.accumulate(np.where(loaded, idx, loaded.size)[::-1])[::-1]
    prev_loaded = np.maximum.accumulate(np.where(loaded, idx, -1))
    lo = next_loaded[lo[has_load]]
    hi = prev_loaded[hi[has_load]]
    frac = np.linspace(0.0, 1.0, 51)
    pos = lo[:, None] + frac[None, :] * (hi - lo)[:, None]
    grid = np.arange(x.size, dtype=np.float64)
    mean_path = np.stack(
        [np.interp(pos.ravel(), grid, x).reshape(pos.shape).mean(axis=0),
         np.interp(pos.ravel(), grid, y).reshape(pos.shape).mean(axis=0)],
        axis=1,
    )  # fmt: skip
    return path, xmax - xmin, mean_path


def _optional(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def gait_metrics(
    left_vertical_force_n: ArrayLike,
    right_vertical_force_n: ArrayLike,
    fs_hz: float,
    *,
    body_weight_n: float | None = None,
    cop_left_m: ArrayLike | None = None,
    cop_right_m: ArrayLike | None = None,
    config: GaitDetectionConfig | None = None,
    t0_s: float = 0.0,
    include_events: bool = True,
) -> dict[str, Any]:
    """Gait events and metrics of both feet; a JSON-able mapping.

    Keys: ``strides_left/right`` (complete gait cycles), ``cadence_steps_per_min``,
    ``stride_time_s_left/right``, ``stance_pct_left/right``, ``swing_pct_left/right``,
    ``double_support_pct``, ``stance_symmetry_index``, ``swing_symmetry_index``,
    ``stride_time_symmetry_index``, ``peak_force_symmetry_index``, ``peak_force_n_left/right``
    (mean of the strides' maxima; ``peak_force_bw_*`` as a fraction of body weight when given),
    ``cop_path_length_m_*``, ``cop_ap_excursion_m_*``, ``cop_path_m_*`` (mean stance COP path,
    51 points of [x, y]), the detector's ``thresholds_n``, ``heel_strike_s_*``/``toe_off_s_*``
    (when ``include_events``) and ``strides``: one row per stride. Means over no stride are
    ``None``. ``cop_*_m`` are (T, 2) arrays of the centre of pressure in the foot frame.
    """
    cfg = config or GaitDetectionConfig()
    left = _as_force("left_vertical_force_n", left_vertical_force_n)
    right = _as_force("right_vertical_force_n", right_vertical_force_n)
    if left.size != right.size:
        raise ValueError(
            f"left_vertical_force_n and right_vertical_force_n differ in length "
            f"({left.size} != {right.size})"
        )
    if body_weight_n is not None and not (np.isfinite(body_weight_n) and body_weight_n > 0):
        raise ValueError(f"body_weight_n must be positive, got {body_weight_n!r}")
    cops: list[FloatArray | None] = []
    for name, cop in (("cop_left_m", cop_left_m), ("cop_right_m", cop_right_m)):
        if cop is None:
            cops.append(None)
            continue
        arr = np.asarray(cop, dtype=np.float64)
        if arr.shape != (left.size, 2):
            raise ValueError(f"{name} must have shape ({left.size}, 2), got {arr.shape}")
        cops.append(arr)

    feet = [detect_contact(f, fs_hz, config=cfg) for f in (left, right)]
    both = feet[0].contact & feet[1].contact
    both_cum = np.concatenate(([0], np.cumsum(both, dtype=np.int64)))
    width = max(1, int(round(cfg.smooth_s * fs_hz)) | 1)

    out: dict[str, Any] = {}
    rows: list[dict[str, Any]] = []
    stride_times: list[FloatArray] = []
    ds_all: list[FloatArray] = []
    per_side: dict[str, dict[str, float | None]] = {}
    for side, foot, cop in zip(SIDES, feet, cops, strict=True):
        s = foot_strides(foot, fs_hz, cfg)
        dur_s = (s.end - s.start) / fs_hz
        stance_s = (s.toe_off - s.start) / fs_hz
        stance_pct = 100.0 * stance_s / dur_s if dur_s.size else np.zeros(0)
        ds_pct = 100.0 * (both_cum[s.end] - both_cum[s.start]) / (s.end - s.start)
        if s.start.size:
            bounds = np.empty(2 * s.start.size, dtype=np.intp)
            bounds[0::2] = s.start
            bounds[1::2] = s.toe_off
            peak = np.maximum.reduceat(foot.force_n, bounds)[0::2] - foot.baseline_n
        else:
            peak = np.zeros(0)
        path, excursion, mean_path = _cop_stats(cop, foot, s, width)
        stride_times.append(dur_s)
        ds_all.append(ds_pct)
        stance_mean = _mean(stance_pct)
        peak_mean = _mean(peak)
        per_side[side] = {
            "stance": stance_mean,
            "swing": None if stance_mean is None else 100.0 - stance_mean,
            "stride": _mean(dur_s),
            "peak": peak_mean,
        }
        out[f"strides_{side}"] = int(s.start.size)
        out[f"stride_time_s_{side}"] = _mean(dur_s)
        out[f"stance_pct_{side}"] = stance_mean
        out[f"swing_pct_{side}"] = per_side[side]["swing"]
        out[f"peak_force_n_{side}"] = peak_mean
        if body_weight_n is not None:
            out[f"peak_force_bw_{side}"] = (
                None if peak_mean is None else peak_mean / float(body_weight_n)
            )
        out[f"cop_path_length_m_{side}"] = _mean(path[np.isfinite(path)])
        out[f"cop_ap_excursion_m_{side}"] = _mean(excursion[np.isfinite(excursion)])
        out[f"cop_path_m_{side}"] = None if mean_path is None else mean_path.tolist()
        if include_events:
            out[f"heel_strike_s_{side}"] = (t0_s + foot.heel_strike / fs_hz).tolist()
            out[f"toe_off_s_{side}"] = (t0_s + foot.toe_off / fs_hz).tolist()
        for j in range(s.start.size):
            rows.append(
                {
                    "side": side,
                    "index": j,
                    "start_sample": int(s.start[j]),
                    "toe_off_sample": int(s.toe_off[j]),
                    "end_sample": int(s.end[j]),
                    "t_start_s": float(t0_s + s.start[j] / fs_hz),
                    "duration_s": float(dur_s[j]),
                    "stance_s": float(stance_s[j]),
                    "swing_s": float(dur_s[j] - stance_s[j]),
                    "stance_pct": float(stance_pct[j]),
                    "swing_pct": float(100.0 - stance_pct[j]),
                    "double_support_pct": float(ds_pct[j]),
                    "peak_force_n": float(peak[j]),
                    "cop_path_length_m": _optional(path[j]),
                    "cop_ap_excursion_m": _optional(excursion[j]),
                }
            )
        out[f"thresholds_n_{side}"] = {
            "baseline": foot.baseline_n,
            "span": foot.span_n,
            "on": foot.on_n,
            "off": foot.off_n,
        }

    all_strides = np.concatenate(stride_times)
    out["cadence_steps_per_min"] = float(120.0 / np.mean(all_strides)) if all_strides.size else None
    out["double_support_pct"] = _mean(np.concatenate(ds_all))
    pl, pr = per_side["left"], per_side["right"]
    out["stance_symmetry_index"] = symmetry_index(pl["stance"], pr["stance"])
    out["swing_symmetry_index"] = symmetry_index(pl["swing"], pr["swing"])
    out["stride_time_symmetry_index"] = symmetry_index(pl["stride"], pr["stride"])
    out["peak_force_symmetry_index"] = symmetry_index(pl["peak"], pr["peak"])
    rows.sort(key=lambda r: (r["start_sample"], r["side"]))
    out["strides"] = rows
    return out
