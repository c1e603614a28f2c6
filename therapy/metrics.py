"""Session and per-stride metrics from columnar telemetry (column names of docs/CONTRACTS.md).

Everything is vectorised over the whole session (cumulative sums, ``reduceat``), so a
30-minute 1 kHz session is recomputed in a few seconds, and deterministic: the same columns
give the same report, float for float. :func:`dumps_report` is the canonical JSON form
(byte-identical for identical reports).

Definitions
- tracking error ``e = q − q_ref`` over the *tracking samples*: reference and state finite, no
  fault active, before an e-stop. ``tracking_rms_deg`` = √mean(e²), ``tracking_max_deg`` =
  max |e|, ``tracking_mean_deg`` = mean(e) (bias). A sliding (prismatic) joint's figures are
  in mm instead (``tracking_rms_mm``, ``q_min_mm``, ``rom_mm``, ``speed_max_mm_s``...), and the
  summary's pooled tracking is over the angular joints only. Its torque figures are forces:
  ``device_force_rms_n``, ``interaction_force_rms_n``... (not in the pooled torque either).
- mechanical work of a torque on a joint ``W = ∫ τ·q̇ dt`` (trapezoid on the sample times);
  ``*_work_positive_j`` integrates only the positive power (energy delivered to the leg),
  ``*_work_negative_j`` only the negative (absorbed); they add up to ``*_work_j``.
- ``assistance_fraction`` = W⁺_device / (W⁺_device + W⁺_patient): the share of the positive
  mechanical work done on the joints that came from the device (1 = fully passive patient);
  per joint, per session, and per stride (the stride's side's joints pooled).
- range of motion achieved = max q − min q; target = the reference's range, or the
  ``target_rom_rad`` given per joint.
- strides: from heel strikes (:mod:`therapy.gait`) when the feet touch the ground; otherwise
  (a suspended leg) from the cycles of the hip-flexion reference (``stride_source``).
"""

from __future__ import annotations

import json
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from therapy.codes import MODE_NAMES
from therapy.gait import GaitDetectionConfig, gait_metrics, hysteresis
from therapy.tracking_warning import TrackingWarningConfig, detect_tracking_warnings

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]

REPORT_SCHEMA = "exoclinic.session_report/1"
RAD_TO_DEG = 180.0 / np.pi
M_TO_MM = 1000.0
#: Joints with this name ending slide (metres): the report gives them in mm.
LINEAR_JOINT_SUFFIX = "_displacement"
GRAVITY_M_S2 = 9.81
FEET: tuple[str, str] = ("left", "right")
#: Values of the ``mode`` column that mean "stopped by the safety system".
ESTOP_MODES: frozenset[str] = frozenset({"estop", "e-stop", "estopped", "safe_stop"})


def default_code_names() -> tuple[dict[int, str], dict[int, str]]:
    """Names of the numeric ``mode`` and ``fault`` codes the therapy loop records."""
    from therapy.safety import FAULT_CODES

    return dict(MODE_NAMES), {v: k for k, v in FAULT_CODES.items()}


def name_codes(values: NDArray[Any], names: Mapping[int, str]) -> NDArray[Any]:
    """Numeric codes → their names (``str(code)`` when unknown); text columns unchanged."""
    if values.dtype.kind not in "fiu":
        return values
    codes, inverse = np.unique(values, return_inverse=True)
    labels = []
    for c in codes:
        if np.isfinite(c) and float(c).is_integer():
            labels.append(names.get(int(c), str(int(c))))
        else:
            labels.append(str(c))
    return np.asarray(labels, dtype=object)[inverse.reshape(values.shape)]


MAX_FAULT_EVENTS = 1000


# ---------------------------------------------------------------------------------------------
# building blocks
# ---------------------------------------------------------------------------------------------
def trapezoid_cumulative(y: FloatArray, dt_s: FloatArray) -> FloatArray:
    """Cumulative trapezoid integral; ``out[i]`` = ∫ from sample 0 to sample i.

    ``dt_s[i]`` is the step from sample i to i+1 (length n−1).
    """
    out = np.zeros(y.size)
    if y.size > 1:
        np.cumsum(0.5 * (y[1:] + y[:-1]) * dt_s, out=out[1:])
    return out


@dataclass(frozen=True)
class Work:
    """Mechanical work of one torque on one joint, in joules."""

    total_j: float
    positive_j: float
    negative_j: float


def joint_work(tau_nm: ArrayLike, qd_rad_s: ArrayLike, t_s: ArrayLike) -> Work:
    """``∫ τ·q̇ dt`` split into its positive and negative parts (NaN samples count as 0)."""
    tau = np.asarray(tau_nm, dtype=np.float64)
    qd = np.asarray(qd_rad_s, dtype=np.float64)
    t = np.asarray(t_s, dtype=np.float64)
    if not (tau.shape == qd.shape == t.shape) or tau.ndim != 1:
        raise ValueError("tau_nm, qd_rad_s and t_s must be 1-D arrays of one length")
    power = np.nan_to_num(tau * qd, nan=0.0, posinf=0.0, neginf=0.0)
    dt = np.diff(t)
    pos = trapezoid_cumulative(np.maximum(power, 0.0), dt)
    neg = trapezoid_cumulative(np.minimum(power, 0.0), dt)
    p, n = (float(pos[-1]), float(neg[-1])) if t.size else (0.0, 0.0)
    return Work(p + n, p, n)


def _segments_reduce(
    ufunc: np.ufunc, x: FloatArray, start: IntArray, end: IntArray, empty: float
) -> FloatArray:
    """``ufunc.reduce(x[start[i]:end[i]])`` for each i; ``empty`` where a segment is empty."""
    if start.size == 0:
        return np.zeros(0)
    bounds = np.empty(2 * start.size, dtype=np.intp)
    bounds[0::2] = start
    bounds[1::2] = np.minimum(end, x.size - 1)
    out = np.asarray(ufunc.reduceat(x, bounds)[0::2], dtype=np.float64)
    # reduceat over [a, a] returns x[a]; a segment ending at the last sample misses it.
    last = end >= x.size
    if last.any():
        out[last] = ufunc(out[last], x[-1])
    out[end <= start] = empty
    return out


def _sum_between(cum: FloatArray, start: IntArray, end: IntArray) -> FloatArray:
    """Sum over [start, end) from a cumulative sum with a leading 0 (length n+1)."""
    return cum[end] - cum[start]


def _cumsum0(x: FloatArray) -> FloatArray:
    out = np.zeros(x.size + 1)
    np.cumsum(x, out=out[1:])
    return out


def _f(value: Any) -> float | None:
    """A JSON-able float, ``None`` for NaN/inf/missing."""
    if value is None:
        return None
    v = float(value)
    return v if np.isfinite(v) else None


def _column(columns: Mapping[str, ArrayLike], name: str, n: int) -> FloatArray | None:
    if name not in columns:
        return None
    x = np.asarray(columns[name], dtype=np.float64)
    if x.shape != (n,):
        raise ValueError(f"column {name!r} has shape {x.shape}, expected ({n},)")
    return x


def _active_flags(values: NDArray[Any]) -> BoolArray:
    """Fault column → True where a fault is active (non-zero code or non-empty text)."""
    if values.dtype.kind in "fiub":
        v = values.astype(np.float64)
        return np.isfinite(v) & (v != 0.0)
    # Text: decide once per run of equal values (a session has few), not once per sample.
    starts, ends = _runs(values)
    active = np.array([str(values[i]) not in ("", "None", "nan", "0") for i in starts], dtype=bool)
    return np.repeat(active, ends - starts)


def _runs(values: NDArray[Any]) -> tuple[IntArray, IntArray]:
    """(start, end) of runs of equal values."""
    if values.size == 0:
        e = np.zeros(0, dtype=np.intp)
        return e, e
    change = np.flatnonzero(values[1:] != values[:-1]) + 1
    start = np.concatenate(([0], change)).astype(np.intp)
    end = np.concatenate((change, [values.size])).astype(np.intp)
    return start, end


def reference_cycles(
    q_ref_rad: FloatArray, fs_hz: float, *, min_cycle_s: float = 0.4, max_cycle_s: float = 6.0
) -> tuple[IntArray, IntArray]:
    """Cycles of a periodic reference (e.g. hip flexion): upward crossings of its mean."""
    x = np.asarray(q_ref_rad, dtype=np.float64)
    good = np.isfinite(x)
    if good.sum() < 3:
        e = np.zeros(0, dtype=np.intp)
        return e, e
    mean = float(np.mean(x[good]))
    sd = float(np.std(x[good]))
    if sd < np.deg2rad(1.0):
        e = np.zeros(0, dtype=np.intp)
        return e, e
    filled = np.where(good, x, mean)
    high = hysteresis(filled, mean + 0.25 * sd, mean - 0.25 * sd)
    ups = np.flatnonzero(high[1:] & ~high[:-1]) + 1
    start, end = ups[:-1], ups[1:]
    dur = (end - start) / fs_hz
    keep = (dur >= min_cycle_s) & (dur <= max_cycle_s)
    return start[keep].astype(np.intp), end[keep].astype(np.intp)


# ---------------------------------------------------------------------------------------------
# the report
# ---------------------------------------------------------------------------------------------
@dataclass
class _Joint:
    name: str
    side: str
    q: FloatArray
    qd: FloatArray | None
    q_ref: FloatArray | None
    tau_device: FloatArray | None
    tau_patient: FloatArray | None
    tau_interaction: FloatArray | None


def _joints(columns: Mapping[str, ArrayLike], n: int) -> list[_Joint]:
    out = []
    for key in columns:
        if not key.startswith("q_rad."):
            continue
        name = key[len("q_rad.") :]
        side = name.split("_", 1)[0] if name.split("_", 1)[0] in FEET else "none"
        q = _column(columns, key, n)
        assert q is not None
        out.append(
            _Joint(
                name=name,
                side=side,
                q=q,
                qd=_column(columns, f"qd_rad_s.{name}", n),
                q_ref=_column(columns, f"q_ref_rad.{name}", n),
                tau_device=_column(columns, f"tau_device_nm.{name}", n),
                tau_patient=_column(columns, f"tau_patient_nm.{name}", n),
                tau_interaction=_column(columns, f"tau_interaction_nm.{name}", n),
            )
        )
    return out


def _vertical_force(columns: Mapping[str, ArrayLike], foot: str, n: int) -> FloatArray | None:
    grf = _column(columns, f"grf_n.{foot}", n)
    if grf is not None:
        return grf
    prefix = f"plantar_n.{foot}."
    taxels = [k for k in columns if k.startswith(prefix)]
    if not taxels:
        return None
    total = np.zeros(n)
    for k in taxels:
        x = _column(columns, k, n)
        assert x is not None
        total += x
    return total


def _cop(columns: Mapping[str, ArrayLike], foot: str, n: int) -> FloatArray | None:
    x = _column(columns, f"cop_m.{foot}.x", n)
    y = _column(columns, f"cop_m.{foot}.y", n)
    if x is None or y is None:
        return None
    return np.stack([x, y], axis=1)


#: Values of the ``mode`` column while the device stops or holds after a stop (no therapy).
STOPPED_MODES: frozenset[str] = ESTOP_MODES | {"stopping"}


def _therapy_mode(modes: NDArray[Any]) -> NDArray[np.bool_]:
    """Samples in a therapy mode (not stopping, e-stopped or holding after a stop)."""
    return ~np.isin(modes.astype(str), sorted(STOPPED_MODES))


def _therapy_time_s(modes: NDArray[Any], fs_hz: float) -> float:
    """Seconds of samples in a therapy mode (`_therapy_mode`)."""
    return float(np.count_nonzero(_therapy_mode(modes)) / fs_hz)


def _stopped_at_s(t: FloatArray, modes: NDArray[Any]) -> float | None:
    """Time of the first sample in an e-stop mode (a fault or an e-stop), None without one."""
    hit = np.flatnonzero(np.isin(modes.astype(str), sorted(ESTOP_MODES)))
    return float(t[hit[0]]) if hit.size else None


def _stats(x: FloatArray | None) -> dict[str, float | None] | None:
    if x is None:
        return None
    good = x[np.isfinite(x)]
    if good.size == 0:
        return {"mean": None, "min": None, "max": None, "final": None}
    return {
        "mean": _f(np.mean(good)),
        "min": _f(np.min(good)),
        "max": _f(np.max(good)),
        "final": _f(good[-1]),
    }


def _estop(
    t: FloatArray,
    joints: Sequence[_Joint],
    estop_at_s: float | None,
    modes: NDArray[Any] | None,
    speed_tol_rad_s: float,
) -> dict[str, Any] | None:
    if estop_at_s is None and modes is not None and modes.dtype.kind in "OUS":
        starts, _ = _runs(modes)
        hit = [i for i in starts if str(modes[i]) in ESTOP_MODES]
        if hit:
            estop_at_s = float(t[hit[0]])
    if estop_at_s is None:
        return None
    i0 = int(np.searchsorted(t, estop_at_s, side="left"))
    speeds = [j.qd for j in joints if j.qd is not None]
    out: dict[str, Any] = {
        "requested_at_s": _f(estop_at_s),
        "stop_time_s": None,
        "held": False,
        "speed_tol_rad_s": speed_tol_rad_s,
    }
    if i0 >= t.size or not speeds:
        return out
    fast = np.zeros(t.size - i0, dtype=bool)
    for qd in speeds:
        s = qd[i0:]
        fast |= ~(np.abs(s) < speed_tol_rad_s)  # NaN counts as moving
    moving = np.flatnonzero(fast)
    # stopped from the sample after the last moving one, to the end of the record
    i_stop = i0 + (int(moving[-1]) + 1 if moving.size else 0)
    if i_stop < t.size:
        out["stop_time_s"] = _f(t[i_stop] - estop_at_s)
        out["held"] = True
        out["held_for_s"] = _f(t[-1] - t[i_stop])
    return out


def session_report(
    columns: Mapping[str, ArrayLike],
    *,
    fs_hz: float | None = None,
    body_weight_n: float | None = None,
    target_rom_rad: Mapping[str, tuple[float, float]] | None = None,
    estop_at_s: float | None = None,
    estop_speed_tol_rad_s: float = 0.01,
    gait_config: GaitDetectionConfig | None = None,
    include_events: bool = True,
    meta: Mapping[str, Any] | None = None,
    mode_names: Mapping[int, str] | None = None,
    fault_names: Mapping[int, str] | None = None,
    linear_joints: Collection[str] | None = None,
    tracking_warning: TrackingWarningConfig | Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """The JSON-able report of one session (see the module docstring for the definitions).

    ``columns`` needs ``t_s`` (or ``fs_hz``) and ``q_rad.<joint>``; every other column is used
    when present. ``meta`` (JSON-able: plan, patient, device...) is copied into the report.
    Numeric ``mode`` / ``fault`` codes are named with ``mode_names`` / ``fault_names`` (default:
    the therapy loop's tables); fault code 0 means no fault.
    ``linear_joints``: the sliding (prismatic) joints, whose figures are in mm (``*_mm``,
    ``speed_max_mm_s``) instead of degrees, forces in N (``*_force_*_n``) instead of torques,
    and which the summary's pooled tracking and interaction torque leave out;
    None: the joints named ``*_displacement`` (CONTRACTS.md's one sliding joint; callers that
    know the device pass ``DeviceProfile.linear_joint_names()``).
    ``tracking_warning``: also list the session's tracking warnings
    (:mod:`therapy.tracking_warning`) under ``tracking_warnings``.
    Keys: ``schema, duration_s, samples, fs_hz, summary, joints, gait, strides,
    stride_source, modes, faults, timing, guidance_pct, harness_n, estop, estop_stop_time_s``.
    """
    fs_hz_arg = fs_hz
    if "t_s" in columns:
        t = np.asarray(columns["t_s"], dtype=np.float64)
        if t.ndim != 1:
            raise ValueError(f"column 't_s' must be one-dimensional, got shape {t.shape}")
        n = t.size
    else:
        if fs_hz is None:
            raise ValueError("columns: need a 't_s' column or fs_hz")
        n = next((np.asarray(v).shape[0] for v in columns.values()), 0)
        t = np.arange(n) / fs_hz
    if n and not np.all(np.isfinite(t)):
        raise ValueError("column 't_s' has NaN or inf values")
    dt = np.diff(t)
    if dt.size and np.any(dt <= 0):
        raise ValueError("column 't_s' must be strictly increasing")
    if fs_hz is None:
        fs_hz = float(1.0 / np.median(dt)) if dt.size else 1000.0
    if not (np.isfinite(fs_hz) and fs_hz > 0):
        raise ValueError(f"fs_hz must be positive, got {fs_hz!r}")
    if body_weight_n is not None and not (np.isfinite(body_weight_n) and body_weight_n > 0):
        raise ValueError(f"body_weight_n must be positive, got {body_weight_n!r}")
    # A pause shows up as a long gap in t_s: do not integrate power across it.
    dt_int = np.minimum(dt, 10.0 / fs_hz)

    joints = _joints(columns, n)
    if linear_joints is None:
        linear = {j.name for j in joints if j.name.endswith(LINEAR_JOINT_SUFFIX)}
    else:
        linear = set(linear_joints)
    warn_cfg = (
        TrackingWarningConfig.from_dict(tracking_warning)
        if isinstance(tracking_warning, Mapping)
        else tracking_warning
    )
    if target_rom_rad:
        unknown = sorted(set(target_rom_rad) - {j.name for j in joints})
        if unknown:
            raise ValueError(f"target_rom_rad: unknown joints {unknown}")

    if mode_names is None or fault_names is None:
        default_modes, default_faults = default_code_names()
        mode_names = default_modes if mode_names is None else mode_names
        fault_names = default_faults if fault_names is None else fault_names
    modes = name_codes(np.asarray(columns["mode"]), mode_names) if "mode" in columns else None
    fault_raw = np.asarray(columns["fault"]) if "fault" in columns else None
    fault = _active_flags(fault_raw) if fault_raw is not None else None
    estop = _estop(t, joints, estop_at_s, modes, estop_speed_tol_rad_s)
    tracking = np.ones(n, dtype=bool)
    if fault is not None:
        tracking &= ~fault
    if estop is not None and estop["requested_at_s"] is not None:
        tracking &= t < estop["requested_at_s"]

    # --- strides ------------------------------------------------------------------------
    forces = {foot: _vertical_force(columns, foot, n) for foot in FEET}
    gait: dict[str, Any] | None = None
    stride_rows: list[dict[str, Any]] = []
    stride_source = "none"
    if n >= 3 and all(f is not None for f in forces.values()):
        left_f, right_f = forces["left"], forces["right"]
        assert left_f is not None and right_f is not None
        gait = gait_metrics(
            left_f,
            right_f,
            fs_hz,
            body_weight_n=body_weight_n,
            cop_left_m=_cop(columns, "left", n),
            cop_right_m=_cop(columns, "right", n),
            config=gait_config,
            t0_s=float(t[0]),
            include_events=include_events,
        )
        stride_rows = gait.pop("strides")
        if stride_rows:
            stride_source = "heel_strike"
    if not stride_rows:
        for side in FEET:
            candidates = [j for j in joints if j.side == side and j.q_ref is not None]
            candidates.sort(key=lambda j: j.name != f"{side}_hip_flexion")
            if not candidates:
                continue
            ref = candidates[0].q_ref
            assert ref is not None
            a, b = reference_cycles(ref, fs_hz)
            for i in range(a.size):
                stride_rows.append(
                    {
                        "side": side,
                        "index": i,
                        "start_sample": int(a[i]),
                        "end_sample": int(b[i]),
                        "t_start_s": float(t[a[i]]),
                        "duration_s": float(t[b[i]] - t[a[i]]),
                    }
                )
        stride_rows.sort(key=lambda r: (r["start_sample"], r["side"]))
        if stride_rows:
            stride_source = "reference"
    bounds = {
        side: (
            np.array([r["start_sample"] for r in stride_rows if r["side"] == side], np.intp),
            np.array([r["end_sample"] for r in stride_rows if r["side"] == side], np.intp),
        )
        for side in FEET
    }
    row_of = {
        side: [r for r in stride_rows if r["side"] == side] for side in FEET
    }  # rows in the order of bounds[side]

    # --- per joint ----------------------------------------------------------------------
    joint_out: dict[str, dict[str, Any]] = {}
    pooled_sq, pooled_cnt, pooled_max = 0.0, 0, 0.0
    max_joint: str | None = None
    dev_pos_total = dev_neg_total = pat_pos_total = pat_neg_total = 0.0
    int_sq, int_cnt = 0.0, 0
    have_tracking = have_dev = have_pat = have_int = False
    tracking_all = bool(tracking.all())
    for j in joints:
        res: dict[str, Any] = {}
        # a sliding joint's figures in mm, an angular joint's in degrees
        lin = j.name in linear
        scale = M_TO_MM if lin else RAD_TO_DEG
        u = "_mm" if lin else "_deg"
        tq = "_force" if lin else "_torque"  # its "torque" columns are forces (N)
        tu = "_n" if lin else "_nm"
        q_ok = np.isfinite(j.q)
        q_all = bool(q_ok.all())
        q_vals = j.q if q_all else j.q[q_ok]  # fast path: no copy when all samples are finite
        rom: float | None = None
        if q_vals.size:
            q_lo_v, q_hi_v = float(np.min(q_vals)), float(np.max(q_vals))
            rom = q_hi_v - q_lo_v
            res["q_min" + u], res["q_max" + u] = _f(q_lo_v * scale), _f(q_hi_v * scale)
        else:
            res["q_min" + u] = res["q_max" + u] = None
        res["rom" + u] = _f(None if rom is None else rom * scale)
        target: float | None = None
        err: FloatArray | None = None
        mask: BoolArray | None = None  # None: every sample is a tracking sample
        if target_rom_rad and j.name in target_rom_rad:
            lo, hi = target_rom_rad[j.name]
            target = float(hi - lo)
        cnt_all = 0
        if j.q_ref is not None:
            ref_ok = np.isfinite(j.q_ref)
            if tracking_all and q_all and bool(ref_ok.all()):
                err = j.q - j.q_ref
                ref_vals = j.q_ref
                cnt_all = n
            else:
                mask = tracking & q_ok & ref_ok
                err = np.where(mask, j.q - j.q_ref, 0.0)
                ref_vals = j.q_ref[mask]
                cnt_all = int(ref_vals.size)
            if target is None and ref_vals.size:
                target = float(np.max(ref_vals) - np.min(ref_vals))
        res["rom_target" + u] = _f(None if target is None else target * scale)
        res["rom_ratio"] = _f(rom / target) if rom is not None and target else None
        sq = absmax = None
        if err is not None:
            res["tracking_samples"] = cnt_all
            if cnt_all:
                sq = err * err
                total_sq = float(np.sum(sq))
                absmax = np.abs(err)
                mx = float(np.max(absmax))
                res["tracking_rms" + u] = _f(np.sqrt(total_sq / cnt_all) * scale)
                res["tracking_max" + u] = _f(mx * scale)
                res["tracking_mean" + u] = _f(np.sum(err) / cnt_all * scale)
                if not lin:  # the pooled figures are angles: metres are not pooled with them
                    pooled_sq += total_sq
                    pooled_cnt += cnt_all
                    if mx >= pooled_max:
                        pooled_max, max_joint = mx, j.name
                    have_tracking = True
            else:
                res["tracking_rms" + u] = res["tracking_max" + u] = None
                res["tracking_mean" + u] = None

        # cumulative work: (total, positive) per sample; negative = total - positive
        works: dict[str, tuple[FloatArray, FloatArray]] = {}
        for label, tau in (("device", j.tau_device), ("patient", j.tau_patient)):
            if tau is None or j.qd is None:
                continue
            power = tau * j.qd
            finite = np.isfinite(power)
            if not finite.all():
                power = np.where(finite, power, 0.0)
            tot = trapezoid_cumulative(power, dt_int)
            pos = trapezoid_cumulative(np.maximum(power, 0.0), dt_int)
            works[label] = (tot, pos)
            w_tot, p = (float(tot[-1]), float(pos[-1])) if n else (0.0, 0.0)
            m = w_tot - p
            res[f"{label}_work_j"] = w_tot
            res[f"{label}_work_positive_j"] = p
            res[f"{label}_work_negative_j"] = m
            good = tau if bool(finite.all()) else tau[np.isfinite(tau)]
            res[f"{label}{tq}_rms{tu}"] = (
                _f(np.sqrt(np.sum(np.square(good)) / good.size)) if good.size else None
            )
            res[f"{label}{tq}_max{tu}"] = (
                _f(max(float(np.max(good)), -float(np.min(good)))) if good.size else None
            )
            if label == "device":
                dev_pos_total += p
                dev_neg_total += m
                have_dev = True
            else:
                pat_pos_total += p
                pat_neg_total += m
                have_pat = True
        if "device" in works and "patient" in works:
            denom = res["device_work_positive_j"] + res["patient_work_positive_j"]
            res["assistance_fraction"] = (
                _f(res["device_work_positive_j"] / denom) if denom > 0 else None
            )
        if j.tau_interaction is not None:
            ti = j.tau_interaction
            ok = np.isfinite(ti)
            good = ti if bool(ok.all()) else ti[ok]
            if good.size:
                ssq = float(np.sum(np.square(good)))
                res[f"interaction{tq}_rms{tu}"] = _f(np.sqrt(ssq / good.size))
                res[f"interaction{tq}_max{tu}"] = _f(max(float(np.max(good)), -float(np.min(good))))
                if not lin:  # the pooled figure is a torque: forces are not pooled with it
                    int_sq += ssq
                    int_cnt += good.size
                    have_int = True
        if j.qd is not None:
            ok = np.isfinite(j.qd)
            good = j.qd if bool(ok.all()) else j.qd[ok]
            res["speed_max" + u + "_s"] = (
                _f(max(float(np.max(good)), -float(np.min(good))) * scale) if good.size else None
            )
        joint_out[j.name] = res

        # per stride, for the joints of the stride's side
        if j.side not in FEET or not row_of[j.side]:
            continue
        a, b = bounds[j.side]
        rows = row_of[j.side]
        pre = j.name + "."
        s_rms: FloatArray | None = None
        s_max: FloatArray | None = None
        if sq is not None and absmax is not None:
            s_sq = _sum_between(_cumsum0(sq), a, b)
            s_cnt = (
                (b - a).astype(np.float64)
                if mask is None
                else _sum_between(_cumsum0(mask.astype(np.float64)), a, b)
            )
            s_max = _segments_reduce(np.maximum, absmax, a, b, np.nan)
            with np.errstate(invalid="ignore", divide="ignore"):
                s_rms = np.sqrt(s_sq / s_cnt) * scale
            s_max = np.where(s_cnt > 0, s_max * scale, np.nan)
        q_hi = _segments_reduce(np.fmax, j.q, a, b, np.nan)
        q_lo = _segments_reduce(np.fmin, j.q, a, b, np.nan)
        s_rom = (q_hi - q_lo) * scale
        s_work = {
            label: ((tot[b] - tot[a]).tolist(), (pos[b] - pos[a]).tolist())
            for label, (tot, pos) in works.items()
        }
        k_rms, k_max, k_rom = pre + "tracking_rms" + u, pre + "tracking_max" + u, pre + "rom" + u
        rms_l = None if s_rms is None else s_rms.tolist()
        max_l = None if s_max is None else s_max.tolist()
        rom_l = s_rom.tolist()
        int_l: list[float] | None = None
        if j.tau_interaction is not None:
            ti = j.tau_interaction
            ok = np.isfinite(ti)
            if ok.any():
                s_isq = _sum_between(_cumsum0(np.where(ok, ti * ti, 0.0)), a, b)
                s_icnt = _sum_between(_cumsum0(ok.astype(np.float64)), a, b)
                with np.errstate(invalid="ignore", divide="ignore"):
                    int_l = np.sqrt(s_isq / s_icnt).tolist()
        for i, row in enumerate(rows):
            if rms_l is not None and max_l is not None:
                row[k_rms] = _f(rms_l[i])
                row[k_max] = _f(max_l[i])
            row[k_rom] = _f(rom_l[i])
            for label, (wt, wp) in s_work.items():
                row[pre + f"{label}_work_j"] = wt[i]
                row[pre + f"{label}_work_positive_j"] = wp[i]
                # pooled over the side's joints for the stride's assistance fraction
                key = f"_{label}_positive_j"
                row[key] = row.get(key, 0.0) + wp[i]
            if int_l is not None:
                row[pre + f"interaction{tq}_rms{tu}"] = _f(int_l[i])

    for row in stride_rows:
        dev_p = row.pop("_device_positive_j", None)
        pat_p = row.pop("_patient_positive_j", None)
        if dev_p is not None and pat_p is not None:
            row["assistance_fraction"] = _f(dev_p / (dev_p + pat_p)) if dev_p + pat_p > 0 else None

    guidance = _column(columns, "guidance_pct", n)
    if guidance is not None and stride_rows:
        g_ok = np.isfinite(guidance)
        g_cum = _cumsum0(np.where(g_ok, guidance, 0.0))
        c_cum = _cumsum0(g_ok.astype(np.float64))
        for side in FEET:
            a, b = bounds[side]
            if not a.size:
                continue
            with np.errstate(invalid="ignore", divide="ignore"):
                mean_g = _sum_between(g_cum, a, b) / _sum_between(c_cum, a, b)
            for i, row in enumerate(row_of[side]):
                row["guidance_pct"] = _f(mean_g[i])

    summary: dict[str, Any] = {
        "tracking_rms_deg": _f(np.sqrt(pooled_sq / pooled_cnt) * RAD_TO_DEG)
        if have_tracking
        else None,
        "tracking_max_deg": _f(pooled_max * RAD_TO_DEG) if have_tracking else None,
        "tracking_max_joint": max_joint,
        "device_work_j": dev_pos_total + dev_neg_total if have_dev else None,
        "device_work_positive_j": dev_pos_total if have_dev else None,
        "device_work_negative_j": dev_neg_total if have_dev else None,
        "patient_work_j": pat_pos_total + pat_neg_total if have_pat else None,
        "patient_work_positive_j": pat_pos_total if have_pat else None,
        "patient_work_negative_j": pat_neg_total if have_pat else None,
        "assistance_fraction": _f(dev_pos_total / (dev_pos_total + pat_pos_total))
        if have_dev and have_pat and dev_pos_total + pat_pos_total > 0
        else None,
        "interaction_torque_rms_nm": _f(np.sqrt(int_sq / int_cnt)) if have_int else None,
        "strides": len(stride_rows),
    }

    # --- modes, faults, timing ------------------------------------------------------------
    mode_time: dict[str, float] | None = None
    if modes is not None and n:
        starts, ends = _runs(modes)
        mode_time = {}
        for a_i, b_i in zip(starts, ends, strict=True):
            key = str(modes[a_i])
            t_end = t[b_i] if b_i < n else t[-1] + 1.0 / fs_hz
            mode_time[key] = mode_time.get(key, 0.0) + float(t_end - t[a_i])
        mode_time = dict(sorted(mode_time.items()))
    faults: dict[str, Any] | None = None
    if fault is not None:
        assert fault_raw is not None
        raw_fault = fault_raw
        onsets = np.flatnonzero(fault & ~np.concatenate(([False], fault[:-1])))
        # a change of fault code while active is an event too
        if raw_fault.size:
            changed = np.flatnonzero(fault[1:] & fault[:-1] & (raw_fault[1:] != raw_fault[:-1])) + 1
            onsets = np.union1d(onsets, changed)
        named = name_codes(raw_fault[onsets[:MAX_FAULT_EVENTS]], fault_names)
        events = [
            {"t_s": float(t[i]), "code": str(c)}
            for i, c in zip(onsets[:MAX_FAULT_EVENTS], named, strict=True)
        ]
        faults = {
            "events": events,
            "count": int(onsets.size),
            "active_s": float(np.sum(fault) / fs_hz),
            "first_t_s": float(t[onsets[0]]) if onsets.size else None,
        }
    lateness = _column(columns, "lateness_s", n)
    timing = None
    if lateness is not None:
        good = lateness[np.isfinite(lateness)]
        if good.size:
            p50, p99 = np.percentile(good, [50.0, 99.0])
            timing = {
                "lateness_p50_s": float(p50),
                "lateness_p99_s": float(p99),
                "lateness_max_s": float(np.max(good)),
                "ticks_late_over_2ms": int(np.sum(good > 0.002)),
                "overruns": int(np.sum(good > 1.0 / fs_hz)),
            }
    harness = _column(columns, "harness_n", n)
    harness_stats = _stats(harness)
    if (
        harness_stats is not None
        and body_weight_n is not None
        and harness_stats["mean"] is not None
    ):
        harness_stats["body_weight_support_pct"] = 100.0 * harness_stats["mean"] / body_weight_n

    report: dict[str, Any] = {
        "schema": REPORT_SCHEMA,
        "samples": int(n),
        "fs_hz": float(fs_hz),
        "t_start_s": float(t[0]) if n else None,
        "duration_s": float(t[-1] - t[0] + 1.0 / fs_hz) if n else 0.0,
        # the time the therapy ran: until a stop, without the stop's ramp and hold after it
        "therapy_s": _therapy_time_s(modes, fs_hz) if modes is not None and n else None,
        "stopped_at_s": _stopped_at_s(t, modes) if modes is not None and n else None,
        "summary": summary,
        "joints": joint_out,
        "gait": gait,
        "stride_source": stride_source,
        "strides": stride_rows,
        "modes": mode_time,
        "faults": faults,
        "timing": timing,
        # over the time guidance was applied: not the stop and hold after a fault or e-stop
        "guidance_pct": _stats(
            guidance
            if guidance is None or modes is None
            else np.where(_therapy_mode(modes), guidance, np.nan)
        ),
        "harness_n": harness_stats,
        "estop": estop,
        "estop_stop_time_s": None if estop is None else estop["stop_time_s"],
    }
    if warn_cfg is not None:
        warnings = detect_tracking_warnings(columns, warn_cfg, linear_joints=linear)
        report["tracking_warnings"] = warnings
        summary["tracking_warnings"] = len(warnings)
    # The arguments, so that a stored report can be recomputed exactly (`recompute_report`).
    report["args"] = {
        "fs_hz": fs_hz_arg,
        "body_weight_n": body_weight_n,
        "target_rom_rad": None
        if target_rom_rad is None
        else {k: [float(v[0]), float(v[1])] for k, v in sorted(target_rom_rad.items())},
        "estop_at_s": estop_at_s,
        "estop_speed_tol_rad_s": estop_speed_tol_rad_s,
        "include_events": include_events,
    }
    # only when they matter, so that older stored reports still recompute to themselves
    if linear:
        report["args"]["linear_joints"] = sorted(linear)
    if warn_cfg is not None:
        report["args"]["tracking_warning"] = warn_cfg.as_dict()
    if meta is not None:
        report["meta"] = json.loads(json.dumps(meta, allow_nan=False, sort_keys=True))
    return report


def recompute_report(
    columns: Mapping[str, ArrayLike], stored: Mapping[str, Any], **kwargs: Any
) -> dict[str, Any]:
    """The report of ``columns`` computed with the arguments and meta of a stored report."""
    args = dict(stored.get("args") or {})
    target = args.get("target_rom_rad")
    if target is not None:
        args["target_rom_rad"] = {k: (v[0], v[1]) for k, v in target.items()}
    # a report stored before these arguments existed: every joint angular, no warnings
    args.setdefault("linear_joints", ())
    args.update(kwargs)
    return session_report(columns, meta=stored.get("meta"), **args)


def report_differences(
    a: Any, b: Any, path: str = "", limit: int = 20, out: list[str] | None = None
) -> list[str]:
    """Paths where two JSON-like values differ (at most ``limit``)."""
    out = [] if out is None else out
    if len(out) >= limit:
        return out
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        for key in sorted(set(a) | set(b), key=str):
            if key not in a or key not in b:
                out.append(f"{path}/{key}: only in {'second' if key not in a else 'first'}")
            else:
                report_differences(a[key], b[key], f"{path}/{key}", limit, out)
            if len(out) >= limit:
                break
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{path}: {len(a)} != {len(b)} items")
        else:
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                report_differences(x, y, f"{path}[{i}]", limit, out)
                if len(out) >= limit:
                    break
    elif (
        a != b
        or type(a) is not type(b)
        and not (isinstance(a, int | float) and isinstance(b, int | float) and a == b)
    ):
        out.append(f"{path}: {a!r} != {b!r}")
    return out


def dumps_report(report: Mapping[str, Any]) -> str:
    """Canonical JSON of a report: sorted keys, no NaN; identical reports → identical bytes."""
    return json.dumps(report, sort_keys=True, indent=1, allow_nan=False) + "\n"


def body_weight_from_mass(mass_kg: float) -> float:
    """Body weight in newtons."""
    return float(mass_kg) * GRAVITY_M_S2
