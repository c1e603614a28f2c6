"""Tracking-error warnings (therapy.tracking_warning) from synthetic telemetry rows."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from therapy.codes import MODE_CODES
from therapy.metrics import recompute_report, session_report
from therapy.modes import mode_parameters
from therapy.safety import FAULT_CODES
from therapy.tracking_warning import (
    ColumnBlockDetector,
    TrackingWarningConfig,
    config_from_parameters,
    detect_tracking_warnings,
)

FS_HZ = 1000.0
CFG = TrackingWarningConfig()  # 15°, 1 s, re-armed after 0.5 s


def _columns(
    duration_s: float, errors_deg: dict[str, np.ndarray] | None = None, mode: str = "passive"
) -> dict[str, np.ndarray]:
    """Two joints following a sine reference; ``errors_deg`` adds an offset to q."""
    n = int(round(duration_s * FS_HZ))
    t = np.arange(n) / FS_HZ
    cols: dict[str, np.ndarray] = {
        "t_s": t,
        "mode": np.full(n, float(MODE_CODES[mode])),
        "fault": np.zeros(n),
    }
    for j in ("left_knee_flexion", "right_knee_flexion"):
        ref = 0.5 * np.sin(2 * np.pi * t / 1.3)
        off = np.deg2rad((errors_deg or {}).get(j, np.zeros(n)))
        cols[f"q_ref_rad.{j}"] = ref
        cols[f"q_rad.{j}"] = ref + off
    return cols


def _window(n: int, a_s: float, b_s: float, value_deg: float) -> np.ndarray:
    e = np.zeros(n)
    e[int(a_s * FS_HZ) : int(b_s * FS_HZ)] = value_deg
    return e


def test_a_joint_held_off_gives_one_event_with_its_joint_and_timing() -> None:
    n = 6000
    err = _window(n, 1.0, 3.5, 20.0)
    err[2000] = 27.0  # the worst sample
    events = detect_tracking_warnings(_columns(6.0, {"right_knee_flexion": err}), CFG)
    assert len(events) == 1
    ev = events[0]
    assert ev["joint"] == "right_knee_flexion"
    assert ev["t_s"] == pytest.approx(1.0)
    assert ev["t_end_s"] == pytest.approx(3.499)
    assert ev["duration_s"] == pytest.approx(2.499)
    assert ev["error_max_deg"] == pytest.approx(27.0, abs=1e-4)  # through float32, like storage
    assert ev["t_max_s"] == pytest.approx(2.0)
    assert (ev["threshold_deg"], ev["hold_s"], ev["rearm_s"]) == (15.0, 1.0, 0.5)


def test_clean_tracking_and_short_excursions_give_none() -> None:
    n = 8000
    assert detect_tracking_warnings(_columns(8.0), CFG) == []
    # 0.9 s over the threshold, three times, each followed by > 0.5 s under it: no warning
    err = _window(n, 0.5, 1.4, 30.0) + _window(n, 2.5, 3.4, 30.0) + _window(n, 4.5, 5.4, 30.0)
    assert detect_tracking_warnings(_columns(8.0, {"left_knee_flexion": err}), CFG) == []
    # exactly at the threshold is not over it
    flat = np.full(n, 15.0 - 1e-4)
    assert detect_tracking_warnings(_columns(8.0, {"left_knee_flexion": flat}), CFG) == []


def test_noise_around_the_threshold_does_not_chatter() -> None:
    rng = np.random.default_rng(1)
    n = 10_000
    err = np.zeros(n)
    # 1…4 s: 15° ± 1° noise (over and under the threshold every few ms); 4…5 s back to 0;
    # 5…7 s: the same again — two episodes, one event each
    for a, b in ((1.0, 4.0), (5.0, 7.0)):
        i, k = int(a * FS_HZ), int(b * FS_HZ)
        err[i:k] = 15.0 + rng.uniform(-1.0, 1.0, k - i)
    events = detect_tracking_warnings(_columns(10.0, {"left_knee_flexion": err}), CFG)
    assert [e["joint"] for e in events] == ["left_knee_flexion"] * 2
    assert events[0]["t_s"] == pytest.approx(1.0, abs=0.01)
    assert events[0]["t_end_s"] == pytest.approx(4.0, abs=0.01)
    assert events[1]["t_s"] == pytest.approx(5.0, abs=0.01)
    assert events[1]["t_end_s"] == pytest.approx(7.0, abs=0.01)
    # under the threshold for less than the re-arm time: still one episode
    gap = _window(n, 1.0, 2.0, 20.0) + _window(n, 2.3, 3.0, 20.0)
    events = detect_tracking_warnings(_columns(10.0, {"left_knee_flexion": gap}), CFG)
    assert len(events) == 1
    assert events[0]["t_s"] == pytest.approx(1.0) and events[0]["t_end_s"] == pytest.approx(2.999)


def test_only_passive_and_active_assist_tracking_without_fault_is_watched() -> None:
    err = {"left_knee_flexion": _window(5000, 1.0, 4.0, 25.0)}
    assert len(detect_tracking_warnings(_columns(5.0, err, mode="active-assist"), CFG)) == 1
    assert detect_tracking_warnings(_columns(5.0, err, mode="active"), CFG) == []
    assert detect_tracking_warnings(_columns(5.0, err, mode="estop"), CFG) == []
    cols = _columns(5.0, err)
    cols["fault"][1500:] = float(FAULT_CODES["torque_limit"])
    assert detect_tracking_warnings(cols, CFG) == []  # 0.5 s before the fault: too short
    cols = _columns(5.0, err)
    cols["q_ref_rad.left_knee_flexion"][:] = np.nan  # no reference (an undriven joint)
    assert detect_tracking_warnings(cols, CFG) == []
    # a sliding joint (metres) is not judged in degrees
    cols = _columns(5.0, err)
    assert detect_tracking_warnings(cols, CFG, linear_joints={"left_knee_flexion"}) == []
    # the mode column as names (a stored `exo simulate` folder) works alike
    named = _columns(5.0, err)
    named["mode"] = np.asarray(["passive"] * 5000, dtype=object)
    assert detect_tracking_warnings(named, CFG) == detect_tracking_warnings(_columns(5.0, err), CFG)


def test_blocks_of_any_size_give_the_events_of_the_whole_session() -> None:
    rng = np.random.default_rng(7)
    n = 12_000
    err_l = _window(n, 0.5, 2.2, 22.0) + _window(n, 2.4, 3.0, 18.0) + _window(n, 6.0, 9.5, 40.0)
    err_r = 15.0 + rng.normal(0.0, 0.8, n)
    cols = _columns(12.0, {"left_knee_flexion": err_l, "right_knee_flexion": err_r})
    whole = detect_tracking_warnings(cols, CFG)
    assert len(whole) >= 3
    names = list(cols)
    rows = np.column_stack([cols[c] for c in names])
    for sizes in ([250], [1], [999, 1], [7000]):
        det = ColumnBlockDetector(names, CFG)
        got: list[dict[str, Any]] = []
        i = k = 0
        while i < n:
            step = sizes[k % len(sizes)]
            got += det.feed_rows(rows[i : i + step])
            i += step
            k += 1
        got += det.finish()
        assert sorted(got, key=lambda e: (e["t_s"], e["joint"])) == whole, sizes


def test_parameters_set_the_threshold_and_hold_and_are_checked() -> None:
    assert config_from_parameters({}) == CFG
    assert config_from_parameters(
        {"tracking_warning_deg": 10, "tracking_warning_hold_s": 2}
    ) == TrackingWarningConfig(10.0, 2.0)
    assert config_from_parameters({"tracking_warning_deg": 0}) is None  # off
    assert mode_parameters("passive", {"tracking_warning_deg": 20})["tracking_warning_deg"] == 20
    with pytest.raises(ValueError, match="tracking_warning_deg must be within"):
        mode_parameters("passive", {"tracking_warning_deg": -1})
    with pytest.raises(ValueError, match="tracking_warning_hold_s must be a number"):
        mode_parameters("passive", {"tracking_warning_hold_s": "long"})
    cfg = TrackingWarningConfig(threshold_deg=10.0, hold_s=2.0)
    err = {"left_knee_flexion": _window(6000, 1.0, 2.5, 12.0)}
    assert detect_tracking_warnings(_columns(6.0, err), cfg) == []  # 1.5 s < 2 s
    err = {"left_knee_flexion": _window(6000, 1.0, 3.5, 12.0)}
    assert [e["threshold_deg"] for e in detect_tracking_warnings(_columns(6.0, err), cfg)] == [10.0]


def test_the_report_lists_the_warnings_and_recomputes_to_itself() -> None:
    err = {"right_knee_flexion": _window(5000, 1.0, 3.0, 25.0)}
    cols = _columns(5.0, err)
    report = session_report(cols, tracking_warning=CFG)
    assert report["tracking_warnings"] == detect_tracking_warnings(cols, CFG)
    assert report["summary"]["tracking_warnings"] == 1
    assert report["args"]["tracking_warning"] == CFG.as_dict()
    assert recompute_report(cols, report) == report
    # a report stored without warnings (before they existed) recomputes without them
    plain = session_report(cols)
    assert "tracking_warnings" not in plain and "tracking_warning" not in plain["args"]
    assert recompute_report(cols, plain) == plain


def test_a_block_reports_an_episode_as_soon_as_it_is_over() -> None:
    """Live: the event comes with the first block that ends more than the re-arm time after
    the episode's last sample over the threshold, not at the end of the session."""
    n = 10_000
    cols = _columns(10.0, {"left_knee_flexion": _window(n, 1.0, 3.0, 30.0)})
    names = list(cols)
    rows = np.column_stack([cols[c] for c in names])
    det = ColumnBlockDetector(names, CFG)
    first_seen = None
    for i in range(0, n, 250):
        if det.feed_rows(rows[i : i + 250]) and first_seen is None:
            first_seen = rows[min(i + 249, n - 1), 0]
    assert first_seen == pytest.approx(3.749)  # 2.999 s + 0.5 s, then the block's end
    assert det.finish() == []
