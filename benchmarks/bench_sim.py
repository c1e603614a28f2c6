"""Simulated exoskeleton: per-tick cost of read()+command()+advance() against raw mj_step.

Floor, measured in the same run: ``mujoco.mj_step`` on the same model and data, from the same
walking state. Goals (issue 3): interface ≤ 2× the floor; the two-leg treadmill walker with
contacts ≥ 100× real time headless at 1 kHz. Run: ``.venv/bin/python benchmarks/bench_sim.py``.
Timing is noisy on a shared machine: each figure is the best of ``--repeats`` runs, in process
CPU time (``time.process_time``), so other processes' load counts less.
"""

from __future__ import annotations

import argparse
import copy
import time

import mujoco
import numpy as np

import sim

# CPU time of this process: on a shared, loaded machine wall time mostly measures the queue
_clock = time.process_time


def _walker(
    device: str, visuals: bool
) -> tuple[sim.SimulatedExo, object, np.ndarray, np.ndarray, list[int]]:
    exo = sim.SimulatedExo(
        device, {"height_m": 1.70, "mass_kg": 70.0}, "treadmill", visuals=visuals
    )
    gains = exo.profile.gains["pd"]
    leg = [j.name for j in exo.profile.joints if j.actuated]
    kp_leg, kd_leg = (
        dict(zip(leg, gains["kp"], strict=True)),
        dict(zip(leg, gains["kd"], strict=True)),
    )
    names = [n.split("_", 1)[1] for n in exo.actuated_joint_names]
    kp = np.array([kp_leg[n] for n in names])
    kd = np.array([kd_leg[n] for n in names])
    act = [exo.joint_names.index(a) for a in exo.actuated_joint_names]
    return exo, exo.gait_reference(), kp, kd, act


def _table(exo: sim.SimulatedExo, ref: object, act: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The gait reference sampled once per tick over one stride (the controller's own cost
    belongs to the control loop's benchmark, not the simulator's)."""
    rows = int(round(ref.period_s / exo.dt_s))  # type: ignore[attr-defined]
    n = len(exo.joint_names)
    q, qd, qdd = np.zeros(n), np.zeros(n), np.zeros(n)
    tq, tqd = np.empty((rows, len(act))), np.empty((rows, len(act)))
    for i in range(rows):
        ref.sample_into(i * exo.dt_s, q, qd, qdd)  # type: ignore[attr-defined]
        tq[i], tqd[i] = q[act], qd[act]
    return tq, tqd


def _walk(
    exo: sim.SimulatedExo,
    table: tuple[np.ndarray, np.ndarray],
    kp: np.ndarray,
    kd: np.ndarray,
    act: list[int],
    steps: int,
) -> float:
    tq, tqd = table
    rows = tq.shape[0]
    t0 = _clock()
    for _ in range(steps):
        s = exo.read()
        i = int(round(s.t_s / exo.dt_s)) % rows
        exo.command(kp * (tq[i] - s.q_rad[act]) + kd * (tqd[i] - s.qd_rad_s[act]))
        exo.advance()
    return (_clock() - t0) / steps


def _interface_only(exo: sim.SimulatedExo, steps: int) -> float:
    u = np.zeros(len(exo.actuated_joint_names))
    t0 = _clock()
    for _ in range(steps):
        exo.read()
        exo.command(u)
        exo.advance()
    return (_clock() - t0) / steps


def _raw(model: mujoco.MjModel, data: mujoco.MjData, steps: int) -> float:
    t0 = _clock()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return (_clock() - t0) / steps


def bench(device: str, steps: int, repeats: int, visuals: bool) -> dict[str, float]:
    exo, ref, kp, kd, act = _walker(device, visuals)
    table = _table(exo, ref, act)
    _walk(exo, table, kp, kd, act, 2000)  # into the periodic gait
    contacts = exo.data.ncon
    raw, walk, iface = [], [], []
    for _ in range(repeats):
        data = copy.copy(exo.data)  # same state, separate buffer for the floor
        raw.append(_raw(exo.model, data, steps))
        walk.append(_walk(exo, table, kp, kd, act, steps))
    snapshot = copy.copy(exo.data)
    for _ in range(repeats):
        mujoco.mj_copyData(exo.data, exo.model, snapshot)
        iface.append(_interface_only(exo, min(steps, 300)))  # short: the walker stops walking
    best_raw, best_walk, best_iface = min(raw), min(walk), min(iface)
    return {
        "raw_us": best_raw * 1e6,
        "walk_us": best_walk * 1e6,
        "iface_us": best_iface * 1e6,
        "ratio_walk": best_walk / best_raw,
        "ratio_iface": best_iface / best_raw,
        "rt_walk": exo.dt_s / best_walk,
        "rt_raw": exo.dt_s / best_raw,
        "contacts": float(contacts),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--devices", default="treadmill-3dof,full-7dof")
    args = p.parse_args()
    print(
        f"{'device':27s} {'raw mj_step':>12s} {'read+cmd+adv':>13s} {'ratio':>6s} "
        f"{'walk loop':>10s} {'ratio':>6s} {'x real time (walk / raw)':>26s}"
    )
    for device in args.devices.split(","):
        for visuals in (True, False):
            r = bench(device, args.steps, args.repeats, visuals)
            label = device + ("" if visuals else " (headless)")
            print(
                f"{label:27s} {r['raw_us']:10.1f}us {r['iface_us']:11.1f}us {r['ratio_iface']:6.2f} "
                f"{r['walk_us']:8.1f}us {r['ratio_walk']:6.2f} {r['rt_walk']:12.0f}x / {r['rt_raw']:.0f}x"
            )
    print("goals: ratio <= 2.0 against raw mj_step; treadmill walker >= 100x real time at 1 kHz")


if __name__ == "__main__":
    main()
