"""Test helper: run a simulated exo with the device in PD tracking of the walker's gait curve."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import sim


@dataclass
class Run:
    t_s: np.ndarray
    q_rad: np.ndarray  # (T, n)
    tau_device_nm: np.ndarray  # (T, n)
    tau_patient_nm: np.ndarray  # (T, n)
    plantar_n: np.ndarray  # (T, 2, K)
    grf_n: np.ndarray  # (T, 2)
    cop_m: np.ndarray  # (T, 2, 2)
    harness_n: np.ndarray  # (T,)


def pd_gains(exo: sim.SimulatedExo) -> tuple[np.ndarray, np.ndarray]:
    """The profile's own PD gains (chain order, actuated joints) for each actuated joint."""
    gains = exo.profile.gains["pd"]
    leg_act = [j.name for j in exo.profile.joints if j.actuated]
    kp = dict(zip(leg_act, gains["kp"], strict=True))
    kd = dict(zip(leg_act, gains["kd"], strict=True))
    names = [n.split("_", 1)[1] for n in exo.actuated_joint_names]
    return np.array([kp[n] for n in names]), np.array([kd[n] for n in names])


def track(
    exo: sim.SimulatedExo, duration_s: float, reference: object = None, gain_scale: float = 1.0
) -> Run:
    ref = exo.gait_reference() if reference is None else reference
    kp, kd = pd_gains(exo)
    kp, kd = kp * gain_scale, kd * gain_scale
    act = [exo.joint_names.index(a) for a in exo.actuated_joint_names]
    n = len(exo.joint_names)
    qr, qdr, qddr = np.zeros(n), np.zeros(n), np.zeros(n)
    steps = int(round(duration_s / exo.dt_s))
    k = exo.read().plantar_n.shape[1]
    out = Run(
        np.empty(steps),
        np.empty((steps, n)),
        np.empty((steps, n)),
        np.empty((steps, n)),
        np.empty((steps, 2, k)),
        np.empty((steps, 2)),
        np.empty((steps, 2, 2)),
        np.empty(steps),
    )
    exo.start()
    for i in range(steps):
        s = exo.read()
        ref.sample_into(s.t_s, qr, qdr, qddr)  # type: ignore[attr-defined]
        exo.command(kp * (qr[act] - s.q_rad[act]) + kd * (qdr[act] - s.qd_rad_s[act]))
        exo.advance()
        out.t_s[i] = s.t_s
        out.q_rad[i] = s.q_rad
        out.tau_device_nm[i] = s.tau_nm
        assert s.tau_patient_nm is not None
        out.tau_patient_nm[i] = s.tau_patient_nm
        out.plantar_n[i] = s.plantar_n
        out.grf_n[i] = s.grf_n
        out.cop_m[i] = s.cop_m
        out.harness_n[i] = s.harness_n
    return out


def stances(
    force_n: np.ndarray, threshold_n: float = 20.0, bridge: int = 30
) -> list[tuple[int, int]]:
    """(start, end) sample indices of each complete contact of one foot; unloaded gaps shorter
    than ``bridge`` samples (a toe that skips for a few ms) do not split a stance."""
    on = force_n > threshold_n
    off_runs = np.flatnonzero(np.diff(np.concatenate([[1], on.astype(int), [1]])))
    for a, b in zip(off_runs[::2], off_runs[1::2], strict=False):
        if a > 0 and b < len(on) and b - a < bridge:
            on[a:b] = True
    edges = np.flatnonzero(np.diff(on.astype(int)))
    starts = [e + 1 for e in edges if on[e + 1]]
    ends = [e + 1 for e in edges if not on[e + 1]]
    out = []
    for s in starts:
        later = [e for e in ends if e > s]
        if later:
            out.append((int(s), int(later[0])))
    return out
