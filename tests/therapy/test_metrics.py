"""Session metrics: cross-checks of work and tracking error, strides, e-stop, determinism."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from tests.therapy.test_gait import synth_walk
from therapy.device import TAXEL_NAMES
from therapy.metrics import (
    dumps_report,
    joint_work,
    recompute_report,
    reference_cycles,
    report_differences,
    session_report,
    trapezoid_cumulative,
)

FS_HZ = 1000.0
LEG_JOINTS = ("hip_flexion", "knee_flexion", "ankle_dorsiflexion")


def synth_session(
    duration_s: float = 20.0,
    *,
    fs_hz: float = FS_HZ,
    seed: int = 0,
    leg_joints: tuple[str, ...] = LEG_JOINTS,
    error_amp_rad: float = 0.01,
    walking: bool = True,
) -> dict[str, Any]:
    """Recorded-looking telemetry: periodic gait references, tracking error, torques, feet."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * fs_hz))
    t = np.arange(n) / fs_hz
    cols: dict[str, Any] = {
        "t_s": t,
        "tick": np.arange(n, dtype=np.float64),
        "lateness_s": np.abs(2e-5 * rng.standard_normal(n)),
        "mode": np.full(n, "passive", dtype=object),
        "fault": np.full(n, "", dtype=object),
    }
    w = 2.0 * np.pi / 1.1  # gait cycle 1.1 s
    for side, phase in (("left", 0.0), ("right", np.pi)):
        for k, joint in enumerate(leg_joints):
            name = f"{side}_{joint}"
            amp = 0.3 + 0.1 * k
            ref = amp * np.sin(w * t + phase + k)
            ref_d = amp * w * np.cos(w * t + phase + k)
            err = error_amp_rad * np.sin(3.0 * w * t + k)
            q = ref + err
            qd = ref_d + error_amp_rad * 3.0 * w * np.cos(3.0 * w * t + k)
            cols[f"q_rad.{name}"] = q
            cols[f"qd_rad_s.{name}"] = qd
            cols[f"q_ref_rad.{name}"] = ref
            cols[f"qd_ref_rad_s.{name}"] = ref_d
            cols[f"tau_device_nm.{name}"] = 20.0 * np.cos(w * t + phase + k) + 2.0
            cols[f"tau_patient_nm.{name}"] = 5.0 * np.cos(w * t + phase + k + 0.5)
            cols[f"tau_interaction_nm.{name}"] = 3.0 * np.sin(w * t + phase)
    if walking:
        truth = synth_walk(rng, n_strides=int(duration_s / 1.1) + 2, stride_s=1.1)
        feet = {"left": truth.left_n[:n], "right": truth.right_n[:n]}
    else:
        feet = {"left": np.zeros(n), "right": np.zeros(n)}
    share = np.array([0.3, 0.1, 0.1, 0.2, 0.15, 0.15])
    for foot, force in feet.items():
        force = np.pad(force, (0, max(0, n - force.size)))
        for taxel, s in zip(TAXEL_NAMES, share, strict=True):
            cols[f"plantar_n.{foot}.{taxel}"] = s * force
        cols[f"grf_n.{foot}"] = force
        cols[f"cop_m.{foot}.x"] = 0.05 * np.sin(w * t)
        cols[f"cop_m.{foot}.y"] = np.zeros(n)
    cols["harness_n"] = 200.0 + rng.standard_normal(n)
    cols["guidance_pct"] = np.full(n, 60.0)
    return cols


def test_tracking_rms_and_max_of_a_known_sinusoidal_error() -> None:
    cols = synth_session(11.0, error_amp_rad=np.deg2rad(2.0))  # 10 whole error periods
    rep = session_report(cols)
    for name, res in rep["joints"].items():
        # e = A sin(3wt + k) over whole periods: RMS = A/sqrt(2), max = A, mean 0
        assert res["tracking_rms_deg"] == pytest.approx(2.0 / np.sqrt(2.0), rel=1e-3), name
        assert res["tracking_max_deg"] == pytest.approx(2.0, rel=1e-4), name
        assert res["tracking_mean_deg"] == pytest.approx(0.0, abs=2e-3), name
    assert rep["summary"]["tracking_rms_deg"] == pytest.approx(np.sqrt(2.0), rel=1e-3)


def test_work_by_power_integral_equals_work_by_potential_and_path() -> None:
    t = np.arange(0.0, 5.0, 1e-3)
    q = 0.4 * np.sin(2.1 * t) + 0.2 * np.sin(5.3 * t + 0.3)
    qd = 0.4 * 2.1 * np.cos(2.1 * t) + 0.2 * 5.3 * np.cos(5.3 * t + 0.3)
    k, q0 = 30.0, 0.1
    # a spring: W = -k/2 [(q_end - q0)^2 - (q_start - q0)^2], independent of the path
    w = joint_work(-k * (q - q0), qd, t)
    expected = -0.5 * k * ((q[-1] - q0) ** 2 - (q[0] - q0) ** 2)
    assert w.total_j == pytest.approx(expected, rel=1e-5, abs=1e-6)
    assert w.positive_j + w.negative_j == pytest.approx(w.total_j)
    assert w.positive_j >= 0.0 >= w.negative_j
    # a constant torque: W = tau * (q_end - q_start)
    w_const = joint_work(np.full(t.size, 7.0), qd, t)
    assert w_const.total_j == pytest.approx(7.0 * (q[-1] - q[0]), rel=1e-5)
    # positive work of a spring over a whole cycle = the energy it returns = -negative work
    tc = np.arange(0.0, 2.0 * np.pi / 2.1, 1e-4)
    qc = 0.4 * np.sin(2.1 * tc)
    wc = joint_work(-k * qc, 0.4 * 2.1 * np.cos(2.1 * tc), tc)
    assert wc.positive_j == pytest.approx(-wc.negative_j, rel=1e-4)
    assert wc.positive_j == pytest.approx(0.5 * k * 0.4**2 * 2.0, rel=1e-3)  # twice ½kA²


def test_session_work_matches_independent_integration_and_strides_add_up() -> None:
    cols = synth_session(20.0)
    rep = session_report(cols)
    assert rep["stride_source"] == "heel_strike"
    name = "left_knee_flexion"
    tau = cols[f"tau_device_nm.{name}"]
    qd = cols[f"qd_rad_s.{name}"]
    power = tau * qd
    # independent: numpy's trapezoid of the power
    assert rep["joints"][name]["device_work_j"] == pytest.approx(
        float(np.trapezoid(power, cols["t_s"])), rel=1e-9
    )
    # per-stride work adds up to the work between the first and the last stride's ends
    rows = [r for r in rep["strides"] if r["side"] == "left"]
    assert len(rows) == rep["gait"]["strides_left"] >= 14
    cum = trapezoid_cumulative(power, np.diff(cols["t_s"]))
    a, b = rows[0]["start_sample"], rows[-1]["end_sample"]
    contiguous = all(
        r1["end_sample"] == r2["start_sample"] for r1, r2 in zip(rows[:-1], rows[1:], strict=True)
    )
    assert contiguous
    total = sum(r[f"{name}.device_work_j"] for r in rows)
    assert total == pytest.approx(cum[b] - cum[a], rel=1e-9, abs=1e-9)
    # per-stride ROM of a sinusoid of amplitude 0.4 rad over a whole cycle ≈ 0.8 rad
    roms = np.array([r[f"{name}.rom_deg"] for r in rows])
    assert np.all(np.abs(roms - np.rad2deg(0.8)) < 3.0)
    # per-stride assistance: the side's joints pooled, from the per-stride works
    for r in rows[:3]:
        dev = sum(r[f"left_{j}.device_work_positive_j"] for j in LEG_JOINTS)
        pat = sum(r[f"left_{j}.patient_work_positive_j"] for j in LEG_JOINTS)
        assert r["assistance_fraction"] == pytest.approx(dev / (dev + pat))
        # interaction torque 3 sin(wt): RMS over a whole cycle = 3/sqrt(2)
        assert r[f"{name}.interaction_torque_rms_nm"] == pytest.approx(3 / np.sqrt(2), rel=0.02)
    # right-side rows carry right-side joints only
    assert all("left_knee_flexion.rom_deg" not in r for r in rep["strides"] if r["side"] == "right")


def test_assistance_fraction_and_patient_work() -> None:
    cols = synth_session(11.0)
    rep = session_report(cols)
    s = rep["summary"]
    dev, pat = s["device_work_positive_j"], s["patient_work_positive_j"]
    assert dev > 0 and pat > 0
    assert s["assistance_fraction"] == pytest.approx(dev / (dev + pat))
    # a relaxed patient: zero patient torque -> the device does all the positive work
    for key in list(cols):
        if key.startswith("tau_patient_nm."):
            cols[key] = np.zeros_like(cols[key])
    relaxed = session_report(cols)
    assert relaxed["summary"]["assistance_fraction"] == pytest.approx(1.0)
    assert relaxed["summary"]["patient_work_j"] == 0.0


def test_rom_against_target_and_reference() -> None:
    cols = synth_session(11.0, error_amp_rad=0.0)
    rep = session_report(cols, target_rom_rad={"left_hip_flexion": (-0.6, 0.6)})
    hip = rep["joints"]["left_hip_flexion"]
    assert hip["rom_deg"] == pytest.approx(np.rad2deg(0.6), rel=1e-3)
    assert hip["rom_target_deg"] == pytest.approx(np.rad2deg(1.2))
    assert hip["rom_ratio"] == pytest.approx(0.5, rel=1e-3)
    knee = rep["joints"]["left_knee_flexion"]
    assert knee["rom_ratio"] == pytest.approx(1.0, rel=1e-6)  # tracks its reference exactly
    with pytest.raises(ValueError, match="target_rom_rad"):
        session_report(cols, target_rom_rad={"nope": (0.0, 1.0)})


def test_estop_stop_time_and_tracking_excluded_after_it() -> None:
    cols = synth_session(6.0, walking=False)
    t = cols["t_s"]
    t_e, stop = 3.0, 0.4
    # after the e-stop every joint decelerates linearly to rest within `stop` seconds
    ramp = np.clip(1.0 - (t - t_e) / stop, 0.0, 1.0)
    for key in list(cols):
        if key.startswith("qd_rad_s."):
            cols[key] = np.where(t < t_e, cols[key], cols[key] * ramp)
        if key.startswith("q_rad."):
            cols[key] = np.where(t < t_e, cols[key], 5.0)  # far from the reference
    cols["mode"] = np.where(t < t_e, "passive", "estop").astype(object)
    rep = session_report(cols)
    assert rep["estop"]["requested_at_s"] == pytest.approx(t_e)
    assert rep["estop"]["held"]
    # the last joint under 0.01 rad/s: |qd0| * (1 - s/stop) < 0.01  ->  just under `stop`
    assert 0.3 < rep["estop_stop_time_s"] <= stop + 1e-9
    assert rep["joints"]["left_hip_flexion"]["tracking_max_deg"] < 1.0  # stop excluded
    assert rep["modes"]["passive"] == pytest.approx(t_e, abs=1e-9)
    assert rep["modes"]["estop"] == pytest.approx(3.0, abs=1e-9)
    # an explicit request that never comes to rest is reported, not invented
    never = session_report(synth_session(4.0, walking=False), estop_at_s=2.0)
    assert never["estop_stop_time_s"] is None and not never["estop"]["held"]


def test_suspended_session_falls_back_to_reference_cycles() -> None:
    cols = synth_session(12.0, walking=False)
    rep = session_report(cols)
    assert rep["gait"]["strides_left"] == 0
    assert rep["stride_source"] == "reference"
    rows = [r for r in rep["strides"] if r["side"] == "left"]
    assert len(rows) == 12.0 // 1.1 - 1 or len(rows) == 12.0 // 1.1
    assert all(r["duration_s"] == pytest.approx(1.1, abs=2e-3) for r in rows)
    a, b = reference_cycles(cols["q_ref_rad.left_hip_flexion"], FS_HZ)
    assert np.all(b > a)


def test_faults_and_timing() -> None:
    cols = synth_session(4.0, walking=False)
    fault = cols["fault"].copy()
    fault[1000:1010] = "torque_limit"
    fault[2000:2500] = "joint_limit"
    cols["fault"] = fault
    cols["lateness_s"][100] = 0.003
    rep = session_report(cols)
    assert rep["faults"]["count"] == 2
    assert [e["code"] for e in rep["faults"]["events"]] == ["torque_limit", "joint_limit"]
    assert rep["faults"]["first_t_s"] == pytest.approx(1.0)
    assert rep["faults"]["active_s"] == pytest.approx(0.51)
    assert rep["timing"]["ticks_late_over_2ms"] == 1
    assert rep["timing"]["lateness_max_s"] == pytest.approx(0.003)
    assert rep["joints"]["left_knee_flexion"]["tracking_samples"] == 4000 - 510


def test_report_is_deterministic_json_and_survives_float32_storage() -> None:
    cols = synth_session(8.0, seed=3)
    a = dumps_report(session_report(cols, meta={"seed": 3}))
    b = dumps_report(session_report({k: np.array(v) for k, v in cols.items()}, meta={"seed": 3}))
    assert a == b
    parsed = json.loads(a)
    assert parsed["meta"] == {"seed": 3}
    # the report of float32-stored telemetry is the same report computed twice
    stored = {
        k: (v.astype(np.float32).astype(np.float64) if v.dtype.kind == "f" and k != "t_s" else v)
        for k, v in cols.items()
    }
    assert dumps_report(session_report(stored)) == dumps_report(session_report(stored))
    assert json.loads(dumps_report(session_report(stored))) == session_report(stored)


def test_bad_columns_raise_value_errors_naming_the_column() -> None:
    cols = synth_session(2.0, walking=False)
    bad = dict(cols, t_s=cols["t_s"][::-1].copy())
    with pytest.raises(ValueError, match="t_s"):
        session_report(bad)
    bad = dict(cols)
    bad["q_rad.left_knee_flexion"] = np.zeros(5)
    with pytest.raises(ValueError, match="q_rad.left_knee_flexion"):
        session_report(bad)
    with pytest.raises(ValueError, match="fs_hz"):
        session_report({"q_rad.x": np.zeros(3)})
    nan_t = dict(cols, t_s=np.full(cols["t_s"].size, np.nan))
    with pytest.raises(ValueError, match="t_s"):
        session_report(nan_t)


def test_empty_and_tiny_sessions_do_not_crash() -> None:
    rep = session_report({"t_s": np.zeros(0)})
    assert rep["samples"] == 0 and rep["summary"]["tracking_rms_deg"] is None
    cols = synth_session(0.002, walking=False)
    rep = session_report(cols)
    assert rep["samples"] == 2
    dumps_report(rep)


def test_numeric_mode_and_fault_codes_are_named() -> None:
    cols = synth_session(3.0, walking=False)
    cols["mode"] = np.where(cols["t_s"] < 1.0, 1.0, 20.0)
    fault = np.zeros(cols["t_s"].size)
    fault[1000:] = 4.0
    cols["fault"] = fault
    rep = session_report(
        cols, mode_names={1: "passive", 20: "estop"}, fault_names={4: "torque_limit"}
    )
    assert rep["modes"] == {"estop": pytest.approx(2.0), "passive": pytest.approx(1.0)}
    assert rep["faults"]["events"] == [{"t_s": 1.0, "code": "torque_limit"}]
    assert rep["estop"]["requested_at_s"] == pytest.approx(1.0)
    unknown = session_report(cols, mode_names={}, fault_names={})
    assert set(unknown["modes"]) == {"1", "20"}


def test_recompute_from_a_stored_report_uses_its_arguments() -> None:
    cols = synth_session(4.0, walking=False)
    stored = json.loads(
        dumps_report(
            session_report(
                cols,
                body_weight_n=700.0,
                estop_at_s=2.5,
                target_rom_rad={"left_knee_flexion": (0.0, 1.0)},
                meta={"plan": {"seed": 1}},
            )
        )
    )
    again = json.loads(dumps_report(recompute_report(cols, stored)))
    assert report_differences(stored, again) == []
    assert again == stored
    # a different argument is found and named
    other = json.loads(dumps_report(recompute_report(cols, stored, estop_at_s=3.0)))
    diffs = report_differences(stored, other)
    assert any(d.startswith("/args/estop_at_s") for d in diffs)


def test_a_sliding_joint_is_reported_in_mm_and_left_out_of_the_pooled_angles() -> None:
    """full-7dof's knee displacement slides (metres under the q_rad name): mm, not degrees."""
    from therapy.devices import load_device

    cols = synth_session(6.6, error_amp_rad=np.deg2rad(2.0))  # 6 whole error periods
    t = cols["t_s"]
    w = 2.0 * np.pi / 1.1
    for side in ("left", "right"):
        name = f"{side}_knee_displacement"
        ref = 0.004 * (1.0 - np.cos(w * t))  # 0…8 mm
        cols[f"q_ref_rad.{name}"] = ref
        cols[f"q_rad.{name}"] = ref + 0.001 * np.sin(3.0 * w * t)  # ±1 mm error
        cols[f"qd_rad_s.{name}"] = 0.004 * w * np.sin(w * t)
    linear = load_device("full-7dof").linear_joint_names()
    assert linear == ("left_knee_displacement", "right_knee_displacement")
    rep = session_report(cols, linear_joints=linear)
    disp = rep["joints"]["left_knee_displacement"]
    assert not any(k.endswith(("_deg", "_deg_s")) for k in disp), sorted(disp)
    assert disp["tracking_rms_mm"] == pytest.approx(1.0 / np.sqrt(2.0), rel=1e-3)
    assert disp["tracking_max_mm"] == pytest.approx(1.0, rel=1e-4)
    assert disp["rom_target_mm"] == pytest.approx(8.0, rel=1e-4)
    assert disp["q_max_mm"] - disp["q_min_mm"] == pytest.approx(disp["rom_mm"])
    assert disp["speed_max_mm_s"] == pytest.approx(4.0 * w, rel=1e-3)
    # its "torque" columns are forces: N, and not pooled with the joints' torques
    cols["tau_interaction_nm.left_knee_displacement"] = np.full(t.size, 40.0)
    cols["tau_device_nm.left_knee_displacement"] = np.full(t.size, -30.0)
    rep = session_report(cols, linear_joints=linear)
    disp = rep["joints"]["left_knee_displacement"]
    assert not any(k.endswith("_nm") for k in disp), sorted(disp)
    assert disp["interaction_force_rms_n"] == pytest.approx(40.0)
    assert disp["device_force_max_n"] == pytest.approx(30.0)
    knee = rep["joints"]["left_knee_flexion"]
    assert "tracking_rms_deg" in knee and "tracking_rms_mm" not in knee
    assert "interaction_torque_rms_nm" in knee
    # the pooled figures are the angular joints' (as without the sliding joints)
    angular = session_report({k: v for k, v in cols.items() if "displacement" not in k})
    for key in ("tracking_rms_deg", "tracking_max_deg", "tracking_max_joint",
                "interaction_torque_rms_nm"):  # fmt: skip
        assert rep["summary"][key] == angular["summary"][key]
    strides = [r for r in rep["strides"] if r["side"] == "left"]
    assert strides and "left_knee_displacement.tracking_rms_mm" in strides[0]
    assert "left_knee_displacement.rom_deg" not in strides[0]
    assert "left_knee_displacement.interaction_force_rms_n" in strides[0]
    # the joints are named in the arguments: a stored report recomputes to itself
    assert rep["args"]["linear_joints"] == list(linear)
    assert recompute_report(cols, json.loads(dumps_report(rep))) == json.loads(dumps_report(rep))
    # without a device profile the report goes by the name; a report stored before sliding
    # joints were told apart (no linear_joints argument) recomputes in degrees, as stored
    assert session_report(cols)["joints"] == rep["joints"]
    old = session_report(cols, linear_joints=())
    assert "tracking_rms_deg" in old["joints"]["left_knee_displacement"]
    assert recompute_report(cols, old) == old


def test_guidance_is_averaged_over_the_time_it_was_applied() -> None:
    """50 % guidance for 2 s, then an e-stop and its hold (guidance 0 while the device stops):
    the report gives 50 %, not the mean over the stop."""
    from therapy.codes import MODE_CODES
    from therapy.metrics import session_report

    fs = 1000.0
    t = np.arange(6000) / fs
    mode = np.where(t < 2.0, MODE_CODES["active-assist"], MODE_CODES["estop"]).astype(float)
    guidance = np.where(t < 2.0, 50.0, 0.0)
    cols = {"t_s": t, "mode": mode, "fault": np.zeros_like(t), "guidance_pct": guidance,
            "q_rad.right_knee_flexion": np.zeros_like(t)}  # fmt: skip
    g = session_report(cols)["guidance_pct"]
    assert g["mean"] == pytest.approx(50.0) and g["final"] == pytest.approx(50.0)
    assert g["min"] == pytest.approx(50.0)


def test_the_report_gives_the_time_the_therapy_ran_and_when_it_stopped() -> None:
    """2.5 s of therapy, then an e-stop and 3.5 s of its ramp and hold: the recording is 6 s,
    the therapy 2.5 s, stopped at 2.5 s; a session without a stop ran all of it."""
    from therapy.codes import MODE_CODES
    from therapy.metrics import session_report

    fs = 1000.0
    t = np.arange(6000) / fs
    mode = np.where(t < 2.5, MODE_CODES["passive"], MODE_CODES["estop"]).astype(float)
    cols = {"t_s": t, "mode": mode, "fault": np.zeros_like(t),
            "q_rad.right_knee_flexion": np.zeros_like(t)}  # fmt: skip
    r = session_report(cols)
    assert r["duration_s"] == pytest.approx(6.0)
    assert r["therapy_s"] == pytest.approx(2.5) and r["stopped_at_s"] == pytest.approx(2.5)
    assert r["therapy_s"] == pytest.approx(r["modes"]["passive"])
    whole = session_report(cols | {"mode": np.full_like(t, MODE_CODES["passive"])})
    assert whole["therapy_s"] == pytest.approx(6.0) and whole["stopped_at_s"] is None
