"""Gait events on recorded-looking plantar force: noise, chatter at the thresholds, dropouts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from therapy.gait import (
    GaitDetectionConfig,
    detect_contact,
    gait_metrics,
    hysteresis,
    symmetry_index,
)

FS_HZ = 1000.0


@dataclass
class Truth:
    left_n: np.ndarray
    right_n: np.ndarray
    heel_strike_s: dict[str, np.ndarray]
    toe_off_s: dict[str, np.ndarray]
    stance_pct: dict[str, float]
    complete_strides: dict[str, int]


def double_hump(u: np.ndarray) -> np.ndarray:
    """Vertical GRF over stance (u in [0, 1]) in body weights: two humps ~1.13 BW, valley 0.75."""
    return 1.15 * np.sin(np.pi * u) + 0.4 * np.sin(3.0 * np.pi * u)


def synth_walk(
    rng: np.random.Generator,
    *,
    n_strides: int = 30,
    stride_s: float = 1.1,
    stance_frac: dict[str, float] | None = None,
    body_weight_n: float = 700.0,
    noise_bw: float = 0.02,
    offset_n: float = 15.0,
    chatter: bool = True,
    dropouts: bool = True,
    spikes: bool = True,
    nan_dropouts: bool = False,
) -> Truth:
    """Both feet walking; the right heel strikes half a cycle after the left."""
    stance_frac = stance_frac or {"left": 0.62, "right": 0.62}
    durations = stride_s * (1.0 + 0.03 * rng.standard_normal(n_strides + 2))
    t_hs_left = np.concatenate(([0.3], 0.3 + np.cumsum(durations)))
    total_s = float(t_hs_left[-1] + 0.2)
    n = int(total_s * FS_HZ)
    t = np.arange(n) / FS_HZ
    forces: dict[str, np.ndarray] = {}
    hs: dict[str, np.ndarray] = {}
    to: dict[str, np.ndarray] = {}
    stance_pct: dict[str, float] = {}
    complete: dict[str, int] = {}
    for side, shift in (("left", 0.0), ("right", 0.5)):
        starts = t_hs_left[:-1] + shift * durations[: t_hs_left.size - 1]
        frac = stance_frac[side] * (1.0 + 0.01 * rng.standard_normal(starts.size))
        ends = starts + frac * durations[: starts.size]
        f = np.zeros(n)
        for a, b in zip(starts, ends, strict=True):
            i0, i1 = int(np.ceil(a * FS_HZ)), int(np.ceil(b * FS_HZ))
            i1 = min(i1, n)
            if i0 >= n:
                break
            u = (t[i0:i1] - a) / (b - a)
            f[i0:i1] = body_weight_n * double_hump(u) * (1.0 + 0.05 * rng.standard_normal())
        inside = starts < t[-1]
        hs_in = starts[inside]
        to_in = ends[ends < t[-1]]
        # complete strides: heel strike -> next heel strike, both inside, toe-off inside.
        complete[side] = int(np.sum(hs_in[1:] < t[-1])) if hs_in.size > 1 else 0
        full = ends[: hs_in.size - 1]
        stance_pct[side] = float(np.mean(100.0 * (full - hs_in[:-1]) / (hs_in[1:] - hs_in[:-1])))
        f += offset_n + noise_bw * body_weight_n * rng.standard_normal(n)
        if chatter:
            # Contact bounce: for 30 ms after each heel strike and before each toe-off the
            # force swings +-0.06 BW at ~170 Hz, across both detection thresholds.
            k = np.arange(30)
            bounce = 0.06 * body_weight_n * np.where((k // 3) % 2 == 0, 1.0, -1.0)
            for a in hs_in:
                i = int(np.ceil(a * FS_HZ))
                seg = slice(i, min(i + 30, n))
                f[seg] = np.maximum(f[seg] + bounce[: f[seg].size], offset_n)
            for b in to_in:
                i = int(np.ceil(b * FS_HZ))
                seg = slice(max(i - 30, 0), i)
                f[seg] = np.maximum(f[seg] + bounce[: f[seg].size], offset_n)
        if dropouts:
            # Sensor dropouts mid-stance: 5-40 ms of zero (or NaN) in a third of the stances.
            for a, b in zip(starts, ends, strict=True):
                if rng.random() < 0.35 and b < t[-1]:
                    c = a + (b - a) * rng.uniform(0.2, 0.8)
                    i = int(c * FS_HZ)
                    length = int(rng.integers(5, 40))
                    f[i : i + length] = np.nan if nan_dropouts else 0.0
        if spikes:
            # Electrical spikes during swing.
            for a in ends[:-1]:
                if rng.random() < 0.3:
                    i = int((a + 0.15) * FS_HZ)
                    f[i : i + 2] += 0.4 * body_weight_n
        forces[side] = f
        hs[side] = hs_in
        to[side] = to_in
    return Truth(forces["left"], forces["right"], hs, to, stance_pct, complete)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_noisy_chattering_walk_gives_true_stride_count_and_stance(seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = synth_walk(rng, nan_dropouts=bool(seed % 2))
    g = gait_metrics(truth.left_n, truth.right_n, FS_HZ, body_weight_n=700.0)
    for side in ("left", "right"):
        assert g[f"strides_{side}"] == truth.complete_strides[side]
        assert g[f"stance_pct_{side}"] == pytest.approx(truth.stance_pct[side], abs=1.5)
        # every true heel strike found within 15 ms, and no extra event
        found = np.asarray(g[f"heel_strike_s_{side}"])
        assert found.size == truth.heel_strike_s[side].size
        assert np.max(np.abs(found - truth.heel_strike_s[side])) < 0.015
        found_to = np.asarray(g[f"toe_off_s_{side}"])
        assert found_to.size == truth.toe_off_s[side].size
        assert np.max(np.abs(found_to - truth.toe_off_s[side])) < 0.015
    assert g["cadence_steps_per_min"] == pytest.approx(120.0 / 1.1, rel=0.03)
    # With 62 % stance on both sides, double support is 2 * (62 - 50) = 24 % of the cycle.
    assert g["double_support_pct"] == pytest.approx(24.0, abs=2.0)
    assert abs(g["stance_symmetry_index"]) < 2.0


def test_asymmetric_gait_gives_signed_symmetry_index() -> None:
    # A hemiplegic pattern: longer stance on the healthy (left) side.
    rng = np.random.default_rng(7)
    truth = synth_walk(rng, stance_frac={"left": 0.68, "right": 0.56})
    g = gait_metrics(truth.left_n, truth.right_n, FS_HZ)
    expected = symmetry_index(truth.stance_pct["left"], truth.stance_pct["right"])
    assert expected is not None and expected > 15.0
    assert g["stance_symmetry_index"] == pytest.approx(expected, abs=3.0)
    assert g["swing_pct_left"] + g["stance_pct_left"] == pytest.approx(100.0)
    # Double support = (stance_L + stance_R - 100) % of the cycle for overlapping stances.
    assert g["double_support_pct"] == pytest.approx(68.0 + 56.0 - 100.0, abs=2.0)


def test_clean_signal_events_are_sample_accurate_and_strides_tabled() -> None:
    rng = np.random.default_rng(3)
    truth = synth_walk(rng, noise_bw=0.0, offset_n=0.0, chatter=False, dropouts=False, spikes=False)
    g = gait_metrics(truth.left_n, truth.right_n, FS_HZ)
    found = np.asarray(g["heel_strike_s_left"])
    # the residual lag is the 2 %-of-span refine level on a ~5 N/ms loading slope
    assert np.max(np.abs(found - truth.heel_strike_s["left"])) <= 4.0 / FS_HZ
    rows = [r for r in g["strides"] if r["side"] == "left"]
    assert len(rows) == g["strides_left"]
    durations = np.array([r["duration_s"] for r in rows])
    assert np.all(np.abs(durations - 1.1) < 0.2)
    assert all(r["stance_s"] + r["swing_s"] == pytest.approx(r["duration_s"]) for r in rows)
    # peak of the double hump (the per-stride gain varies 5 %)
    peak_bw = float(np.max(double_hump(np.linspace(0.0, 1.0, 10001))))
    assert g["peak_force_n_left"] == pytest.approx(700.0 * peak_bw, rel=0.03)


def test_body_weight_support_scales_thresholds_not_events() -> None:
    # Half the force (50 % body-weight support) must give the same events.
    rng = np.random.default_rng(11)
    truth = synth_walk(rng)
    full = gait_metrics(truth.left_n, truth.right_n, FS_HZ)
    half = gait_metrics(0.5 * truth.left_n, 0.5 * truth.right_n, FS_HZ)
    assert half["strides_left"] == full["strides_left"]
    assert half["stance_pct_left"] == pytest.approx(full["stance_pct_left"], abs=0.5)


def test_standing_and_no_contact_give_no_strides() -> None:
    rng = np.random.default_rng(0)
    n = 5000
    standing = 350.0 + 5.0 * rng.standard_normal(n)
    g = gait_metrics(standing, standing.copy(), FS_HZ)
    assert g["strides_left"] == 0 and g["strides_right"] == 0
    assert g["cadence_steps_per_min"] is None
    assert g["stance_pct_left"] is None
    assert g["stance_symmetry_index"] is None
    c = detect_contact(standing, FS_HZ)
    assert c.contact.all()
    air = detect_contact(2.0 * rng.standard_normal(n), FS_HZ)
    assert not air.contact.any()


def test_cop_path_from_heel_to_toe() -> None:
    rng = np.random.default_rng(5)
    truth = synth_walk(rng, chatter=False, dropouts=False, spikes=False)
    n = truth.left_n.size
    cop = np.zeros((n, 2))
    # COP rolls from heel (-0.05 m) to toe (+0.15 m) during each stance.
    for a, b in zip(truth.heel_strike_s["left"], truth.toe_off_s["left"], strict=False):
        i0, i1 = int(a * FS_HZ), int(b * FS_HZ)
        cop[i0:i1, 0] = np.linspace(-0.05, 0.15, i1 - i0)
    g = gait_metrics(truth.left_n, truth.right_n, FS_HZ, cop_left_m=cop)
    assert g["cop_ap_excursion_m_left"] == pytest.approx(0.20, abs=0.01)
    assert g["cop_path_length_m_left"] == pytest.approx(0.20, abs=0.01)
    path = np.asarray(g["cop_path_m_left"])
    assert path.shape == (51, 2)
    assert np.all(np.diff(path[5:-5, 0]) > 0)  # monotone heel-to-toe roll
    assert g["cop_path_m_right"] is None


def test_bad_inputs_raise_value_errors_naming_the_field() -> None:
    x = np.zeros(100)
    with pytest.raises(ValueError, match="differ in length"):
        gait_metrics(x, np.zeros(99), FS_HZ)
    with pytest.raises(ValueError, match="fs_hz"):
        gait_metrics(x, x, 0.0)
    with pytest.raises(ValueError, match="left_vertical_force_n"):
        gait_metrics(np.zeros((10, 2)), np.zeros((10, 2)), FS_HZ)
    with pytest.raises(ValueError, match="body_weight_n"):
        gait_metrics(x, x, FS_HZ, body_weight_n=-1.0)
    with pytest.raises(ValueError, match="cop_left_m"):
        gait_metrics(x, x, FS_HZ, cop_left_m=np.zeros((5, 2)))
    with pytest.raises(ValueError, match="on_fraction"):
        GaitDetectionConfig(on_fraction=0.01, off_fraction=0.05)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=1, max_size=200),
    st.floats(0.0, 100.0),
    st.floats(0.0, 100.0),
)
def test_hysteresis_never_switches_inside_the_band(
    values: list[float], off: float, band: float
) -> None:
    x = np.asarray(values)
    on = off + band + 1e-6
    state = hysteresis(x, on, off)
    assert np.all(state[x >= on])
    assert not np.any(state[x <= off])
    changed = np.flatnonzero(state[1:] != state[:-1]) + 1
    # a switch on happens only at or above `on`, a switch off only at or below `off`
    assert np.all((x[changed] >= on) | (x[changed] <= off))


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=300))
def test_arbitrary_garbage_never_crashes(values: list[float]) -> None:
    x = np.asarray(values, dtype=np.float64)
    g = gait_metrics(x, x[::-1].copy(), FS_HZ)
    assert g["strides_left"] >= 0


def test_a_long_dropout_inside_a_stance_is_not_a_new_step() -> None:
    # 200 ms of zero force in the middle of every third stance (packet loss of a wireless
    # insole): both halves look like stances of their own, longer than min_stance_s.
    rng = np.random.default_rng(21)
    truth = synth_walk(rng, dropouts=False)
    left = truth.left_n.copy()
    for a, b in list(zip(truth.heel_strike_s["left"], truth.toe_off_s["left"], strict=False))[::3]:
        mid = int((a + 0.45 * (b - a)) * FS_HZ)
        left[mid : mid + 200] = 0.0
    g = gait_metrics(left, truth.right_n, FS_HZ)
    assert g["strides_left"] == truth.complete_strides["left"]
    assert len(g["heel_strike_s_left"]) == truth.heel_strike_s["left"].size
    assert g["stance_pct_left"] == pytest.approx(truth.stance_pct["left"], abs=1.5)
