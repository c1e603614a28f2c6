"""Tracking-error warnings from telemetry: a joint held off its reference (no stop).

Computed from the telemetry rows only — never in the control tick — so that the session
runner (block by block, as its telemetry is written), ``exo simulate`` and re-simulation (from
the stored columns) find the same warnings in the same telemetry.

Definition (per joint with a reference, angular joints only):
- a *warning sample* is a sample where the mode is passive or active-assist, no fault is
  active, state and reference are finite, and ``|q − q_ref|`` > ``threshold_deg``, computed in
  float32 as the telemetry store keeps q and q_ref: the live rows (float64) and the stored
  columns give the same samples and the same errors.
- an *episode* is a run of warning samples in which no two consecutive ones are more than
  ``rearm_s`` apart (the error must be back under the threshold, or out of tracking, for longer
  than ``rearm_s`` to end it: noise around the threshold does not chatter);
- its ``duration_s`` is the time from its first to its last warning sample; an episode longer
  than ``hold_s`` gives one ``tracking_warning`` event: joint, ``t_s`` (its first warning
  sample), ``duration_s``, ``t_end_s``, worst error ``error_max_deg`` and when (``t_max_s``),
  and the ``threshold_deg`` / ``hold_s`` / ``rearm_s`` it was judged with.

Session parameters: ``tracking_warning_deg`` (threshold, default 15°, 0 turns warnings off),
``tracking_warning_hold_s`` (default 1 s).
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from therapy.codes import MODE_NAMES

FloatArray = NDArray[np.float64]

EVENT_KIND = "tracking_warning"
DEFAULT_THRESHOLD_DEG = 15.0
DEFAULT_HOLD_S = 1.0
DEFAULT_REARM_S = 0.5
#: Session parameters (``SessionPlan.parameters``) and their accepted ranges.
PARAMETER_RANGES: dict[str, tuple[float, float]] = {
    "tracking_warning_deg": (0.0, 180.0),
    "tracking_warning_hold_s": (0.05, 600.0),
}
#: Modes (``mode`` column names) whose tracking is watched: the device leads the leg.
WATCHED_MODES: frozenset[str] = frozenset({"passive", "active-assist"})
_RAD_TO_DEG = 180.0 / np.pi


@dataclass(frozen=True)
class TrackingWarningConfig:
    threshold_deg: float = DEFAULT_THRESHOLD_DEG
    hold_s: float = DEFAULT_HOLD_S
    rearm_s: float = DEFAULT_REARM_S

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrackingWarningConfig:
        return cls(**{k: float(v) for k, v in data.items()})


def config_from_parameters(parameters: Mapping[str, Any] | None) -> TrackingWarningConfig | None:
    """The warning settings of a session's parameters (None: warnings off)."""
    p = parameters or {}
    threshold = p.get("tracking_warning_deg")
    hold = p.get("tracking_warning_hold_s")
    cfg = TrackingWarningConfig(
        threshold_deg=DEFAULT_THRESHOLD_DEG if threshold is None else float(threshold),
        hold_s=DEFAULT_HOLD_S if hold is None else float(hold),
    )
    return cfg if cfg.threshold_deg > 0 else None


def _mode_names() -> dict[int, str]:
    return dict(MODE_NAMES)


def _watched(modes: NDArray[Any]) -> NDArray[np.bool_]:
    """Samples whose mode is watched; numeric codes (the loop's) or names."""
    if modes.dtype.kind in "fiu":
        codes = [c for c, name in _mode_names().items() if name in WATCHED_MODES]
        return np.isin(modes, np.asarray(codes, dtype=np.float64))
    return np.isin(modes.astype(str), sorted(WATCHED_MODES))


def _no_fault(fault: NDArray[Any]) -> NDArray[np.bool_]:
    if fault.dtype.kind in "fiub":
        v = fault.astype(np.float64)
        return ~(np.isfinite(v) & (v != 0.0))
    return np.isin(fault.astype(str), ["", "None", "nan", "0"])


@dataclass
class _Open:
    t_start_s: float
    t_last_s: float
    error_max_rad: float
    t_max_s: float


class TrackingWarningDetector:
    """Streaming detector: `feed` blocks of telemetry in time order, then `finish`.

    Feeding the rows in any split into blocks gives the same events as one block (the state
    carried between blocks is each joint's open episode)."""

    def __init__(self, joints: Sequence[str], config: TrackingWarningConfig) -> None:
        self.joints = tuple(joints)
        self.config = config
        self._open: dict[str, _Open | None] = dict.fromkeys(self.joints)
        self._threshold_rad = np.float32(np.deg2rad(config.threshold_deg))

    def feed(
        self,
        t_s: FloatArray,
        q_rad: Mapping[str, Any],
        q_ref_rad: Mapping[str, Any],
        mode: NDArray[Any] | None = None,
        fault: NDArray[Any] | None = None,
    ) -> list[dict[str, Any]]:
        """One block (columns of equal length); the events of the episodes it closed."""
        t = np.asarray(t_s, dtype=np.float64)
        if t.size == 0:
            return []
        base = np.ones(t.size, dtype=bool)
        if mode is not None:
            base &= _watched(np.asarray(mode))
        if fault is not None:
            base &= _no_fault(np.asarray(fault))
        out: list[dict[str, Any]] = []
        for joint in self.joints:
            # in float32, as stored: the live rows and the stored columns give the same error
            q = np.asarray(q_rad[joint], dtype=np.float32)
            ref = np.asarray(q_ref_rad[joint], dtype=np.float32)
            with np.errstate(invalid="ignore", over="ignore"):
                err = np.abs(q - ref)
                over = err > self._threshold_rad  # NaN compares False
            over &= base
            idx = np.flatnonzero(over)
            out += self._joint_block(joint, t, err, idx)
        out.sort(key=lambda e: (e["t_s"], e["joint"]))
        # an episode can close with this block's end too: nothing later can join it
        return out + self._close_stale(float(t[-1]))

    def _joint_block(
        self, joint: str, t: FloatArray, err: NDArray[np.float32], idx: NDArray[np.intp]
    ) -> list[dict[str, Any]]:
        if idx.size == 0:
            return []
        cfg = self.config
        times = t[idx]
        opened = self._open[joint]
        # episode breaks: consecutive warning samples more than rearm_s apart
        gaps = np.diff(times) > cfg.rearm_s
        starts = np.concatenate(([0], np.flatnonzero(gaps) + 1))
        ends = np.concatenate((starts[1:], [idx.size]))
        seg_max = np.maximum.reduceat(err[idx], starts)
        out: list[dict[str, Any]] = []
        for k, (a, b) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
            seg_err = err[idx[a:b]]
            i_max = int(np.argmax(seg_err))  # first sample of the worst error
            worst = float(seg_max[k])  # rad; degrees when emitted
            t_worst = float(times[a + i_max])
            if k == 0 and opened is not None and times[0] - opened.t_last_s <= cfg.rearm_s:
                # the episode left open by the last block goes on
                if worst > opened.error_max_rad:
                    opened.error_max_rad, opened.t_max_s = worst, t_worst
                opened.t_last_s = float(times[b - 1])
            else:
                if opened is not None:
                    out += self._emit(joint, opened)
                opened = _Open(float(times[a]), float(times[b - 1]), worst, t_worst)
            if k < starts.size - 1:  # a later run in this block ends it
                out += self._emit(joint, opened)
                opened = None
        self._open[joint] = opened
        return out

    def _close_stale(self, t_now_s: float) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        for joint, ep in self._open.items():
            if ep is not None and t_now_s - ep.t_last_s > self.config.rearm_s:
                out += self._emit(joint, ep)
                self._open[joint] = None
        return out

    def finish(self) -> list[dict[str, Any]]:
        """The end of the telemetry: the open episodes' events."""
        out: list[dict[str, Any]] = []
        for joint, ep in self._open.items():
            if ep is not None:
                out += self._emit(joint, ep)
            self._open[joint] = None
        out.sort(key=lambda e: (e["t_s"], e["joint"]))
        return out

    def _emit(self, joint: str, ep: _Open) -> list[dict[str, Any]]:
        duration = ep.t_last_s - ep.t_start_s
        if not duration > self.config.hold_s:
            return []
        return [
            {
                "joint": joint,
                "t_s": ep.t_start_s,
                "t_end_s": ep.t_last_s,
                "duration_s": duration,
                "error_max_deg": ep.error_max_rad * _RAD_TO_DEG,
                "t_max_s": ep.t_max_s,
                **self.config.as_dict(),
            }
        ]


def watched_joints(columns: Collection[str], linear_joints: Collection[str] = ()) -> list[str]:
    """Joints with a state and a reference column; sliding joints (metres) are not watched."""
    out = []
    for key in columns:
        if key.startswith("q_ref_rad."):
            joint = key[len("q_ref_rad.") :]
            if f"q_rad.{joint}" in columns and joint not in linear_joints:
                out.append(joint)
    return out


class ColumnBlockDetector:
    """A `TrackingWarningDetector` fed rows of a fixed column layout (the runner's blocks)."""

    def __init__(
        self,
        columns: Sequence[str],
        config: TrackingWarningConfig,
        linear_joints: Collection[str] = (),
    ) -> None:
        index = {c: i for i, c in enumerate(columns)}
        self.detector = TrackingWarningDetector(watched_joints(index, linear_joints), config)
        self._t = index["t_s"]
        self._mode = index.get("mode")
        self._fault = index.get("fault")
        self._q = {j: index[f"q_rad.{j}"] for j in self.detector.joints}
        self._ref = {j: index[f"q_ref_rad.{j}"] for j in self.detector.joints}

    def feed_rows(self, rows: FloatArray) -> list[dict[str, Any]]:
        if rows.shape[0] == 0:
            return []
        return self.detector.feed(
            rows[:, self._t],
            {j: rows[:, i] for j, i in self._q.items()},
            {j: rows[:, i] for j, i in self._ref.items()},
            None if self._mode is None else rows[:, self._mode],
            None if self._fault is None else rows[:, self._fault],
        )

    def finish(self) -> list[dict[str, Any]]:
        return self.detector.finish()


def detect_tracking_warnings(
    columns: Mapping[str, Any],
    config: TrackingWarningConfig,
    *,
    linear_joints: Collection[str] = (),
) -> list[dict[str, Any]]:
    """The warnings of a whole session's columns (CONTRACTS names), in time order."""
    if "t_s" not in columns:
        return []
    det = TrackingWarningDetector(watched_joints(columns, linear_joints), config)
    events = det.feed(
        np.asarray(columns["t_s"], dtype=np.float64),
        {j: columns[f"q_rad.{j}"] for j in det.joints},
        {j: columns[f"q_ref_rad.{j}"] for j in det.joints},
        np.asarray(columns["mode"]) if "mode" in columns else None,
        np.asarray(columns["fault"]) if "fault" in columns else None,
    )
    events += det.finish()
    events.sort(key=lambda e: (e["t_s"], e["joint"]))
    return events
