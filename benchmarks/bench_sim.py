"""Simulated exoskeleton: per-tick cost of read()+command()+advance() against raw mj_step.

Floor, measured in the same run: ``mujoco.mj_step`` on the same model and data, from the same
walking state (the patient's targets then held). Goals: interface ≤ 2× the floor;
the two-leg treadmill walker with contacts ≥ 100× real time headless at 1 kHz.

Lines per device (visuals on, then headless):
- ``read+cmd+adv``: the interface alone on the walking trajectory (the walk loop's own device
  torques, recorded and replayed, so the states and contacts are the walk's);
- ``walk loop``: the same plus the device PD on a tabulated gait, per tick in Python;
- ``walker, transparent``: the patient walking on the belt with the device commanded zero once,
  per tick (``read`` + ``command`` + ``advance``) and in C-stepped chunks
  (``advance_many(10)`` then ``read``: the state every 10 ms).
Each figure is the best of ``--repeats`` runs in process CPU time (``time.process_time``), so
other processes' load counts less. Run: ``.venv/bin/python benchmarks/bench_sim.py``.
"""

from __future__ import annotations

import argparse
import copy
import os
import time

import mujoco
import mujoco.rollout
import numpy as np

import sim

_clock = time.process_time
PATIENT = {"height_m": 1.70, "mass_kg": 70.0}
WARM_TICKS = 2000  # into the periodic gait
CHUNK_TICKS = 10


class _Walker:
    """A treadmill walker with the device in PD on the tabulated gait reference."""

    def __init__(self, device: str, visuals: bool) -> None:
        self.exo = exo = sim.SimulatedExo(device, PATIENT, "treadmill", visuals=visuals)
        gains = exo.profile.gains["pd"]
        leg = [j.name for j in exo.profile.joints if j.actuated]
        kp_leg = dict(zip(leg, gains["kp"], strict=True))
        kd_leg = dict(zip(leg, gains["kd"], strict=True))
        names = [n.split("_", 1)[1] for n in exo.actuated_joint_names]
        self.kp = np.array([kp_leg[n] for n in names])
        self.kd = np.array([kd_leg[n] for n in names])
        self.act = [exo.joint_names.index(a) for a in exo.actuated_joint_names]
        # the gait reference sampled once per tick over one stride (the controller's own cost
        # belongs to the control loop's benchmark, not the simulator's)
        ref = exo.gait_reference()
        rows = int(round(ref.period_s / exo.dt_s))  # type: ignore[operator]
        n = len(exo.joint_names)
        q, qd, qdd = np.zeros(n), np.zeros(n), np.zeros(n)
        self.tq, self.tqd = np.empty((rows, len(self.act))), np.empty((rows, len(self.act)))
        for i in range(rows):
            ref.sample_into(i * exo.dt_s, q, qd, qdd)
            self.tq[i], self.tqd[i] = q[self.act], qd[self.act]
        exo.start()
        self.walk(WARM_TICKS)

    def walk(
        self, steps: int, record: np.ndarray | None = None, ctrl: np.ndarray | None = None
    ) -> float:
        """Per-tick cost; ``record``/``ctrl``: the device torques and MuJoCo's ctrl of each
        tick (recording slows the loop: time a walk without them)."""
        exo, kp, kd, act, tq, tqd = self.exo, self.kp, self.kd, self.act, self.tq, self.tqd
        rows = tq.shape[0]
        t0 = _clock()
        for k in range(steps):
            s = exo.read()
            i = int(round(s.t_s / exo.dt_s)) % rows
            u = kp * (tq[i] - s.q_rad[act]) + kd * (tqd[i] - s.qd_rad_s[act])
            exo.command(u)
            exo.advance()
            if record is not None and ctrl is not None:
                record[k] = u
                ctrl[k] = exo.data.ctrl
        return (_clock() - t0) / steps


def _replay(exo: sim.SimulatedExo, torques: np.ndarray) -> float:
    t0 = _clock()
    for u in torques:
        exo.read()
        exo.command(u)
        exo.advance()
    return (_clock() - t0) / len(torques)


def _raw(model: mujoco.MjModel, data: mujoco.MjData, steps: int) -> float:
    t0 = _clock()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return (_clock() - t0) / steps


def _rollout_floor(
    model: mujoco.MjModel, data: mujoco.MjData, state0: np.ndarray, ctrl: np.ndarray
) -> float:
    """mj_step in C over the walk's own ctrl sequence from its start state (``mujoco.rollout``,
    no outputs): the same trajectory's physics without any Python per tick (the belt is not
    reset per tick here, it coasts on its 1000 kg)."""
    pool = mujoco.rollout.Rollout(nthread=0)
    t0 = _clock()
    pool.rollout(
        [model],
        [data],
        state0[None],
        ctrl[None],
        control_spec=int(mujoco.mjtState.mjSTATE_CTRL),
        skip_checks=True,
        nstep=ctrl.shape[0],
        initial_warmstart=data.qacc_warmstart.reshape(1, -1).copy(),
    )
    return (_clock() - t0) / ctrl.shape[0]


def _transparent(device: str, visuals: bool, steps: int, fast: bool) -> float | None:
    exo = sim.SimulatedExo(device, PATIENT, "treadmill", visuals=visuals)
    exo.start()
    zero = np.zeros(len(exo.actuated_joint_names))
    exo.command(zero)
    if fast:
        if not hasattr(exo, "advance_many"):
            return None
        exo.advance_many(WARM_TICKS)
        t0 = _clock()
        for _ in range(steps // CHUNK_TICKS):
            exo.advance_many(CHUNK_TICKS)
            exo.read()
        return (_clock() - t0) / (steps // CHUNK_TICKS * CHUNK_TICKS)
    for _ in range(WARM_TICKS):
        exo.advance()
    t0 = _clock()
    for _ in range(steps):
        exo.read()
        exo.command(zero)
        exo.advance()
    return (_clock() - t0) / steps


def bench(device: str, steps: int, repeats: int, visuals: bool) -> dict[str, float | None]:
    raw, traj, walk, iface, tick, fast = [], [], [], [], [], []
    contacts = 0
    for _ in range(repeats):
        w = _Walker(device, visuals)  # deterministic: every instance walks the same way
        data = copy.copy(w.exo.data)  # same state, separate buffer for the floor
        contacts = data.ncon
        raw.append(_raw(w.exo.model, data, steps))
        walk.append(w.walk(steps))
        rec = _Walker(device, visuals)
        state0 = np.empty(mujoco.mj_stateSize(rec.exo.model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
        mujoco.mj_getState(rec.exo.model, rec.exo.data, state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        start = copy.copy(rec.exo.data)
        torques = np.empty((steps, len(rec.act)))
        ctrl = np.empty((steps, rec.exo.model.nu))
        rec.walk(steps, torques, ctrl)
        traj.append(_rollout_floor(rec.exo.model, start, state0, ctrl))
        replay = _Walker(device, visuals)
        iface.append(_replay(replay.exo, torques))
        tick.append(_transparent(device, visuals, steps, fast=False))
        fast.append(_transparent(device, visuals, steps, fast=True))
    dt = 0.001
    best_raw = min(raw)
    out: dict[str, float | None] = {
        "raw_us": best_raw * 1e6,
        "contacts": float(contacts),
        "traj_us": min(traj) * 1e6,
        "iface_traj_ratio": min(iface) / min(traj),
    }
    for key, vals in (("iface", iface), ("walk", walk), ("tick", tick), ("fast", fast)):
        got = [v for v in vals if v is not None]
        best = min(got) if got else None
        out[f"{key}_us"] = None if best is None else best * 1e6
        out[f"{key}_ratio"] = None if best is None else best / best_raw
        out[f"{key}_rt"] = None if best is None else dt / best
    out["raw_rt"] = dt / best_raw
    return out


def _fmt(us: float | None, ratio: float | None, rt: float | None = None) -> str:
    if us is None or ratio is None:
        return f"{'n/a':>20s}"
    tail = f" {rt:4.0f}x" if rt is not None else ""
    return f"{us:6.1f}us {ratio:4.2f}{tail}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--devices", default="treadmill-3dof,full-7dof")
    args = p.parse_args()
    print(
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; sim from {sim.__file__}"
    )
    print(
        f"{'device':26s} {'raw mj_step':>16s} {'read+cmd+adv':>14s} {'walk loop (PD)':>20s} "
        f"{'walker transparent: per tick':>29s} {'advance_many(10)':>20s} "
        f"{'C floor, walk trajectory':>25s}"
    )
    print(
        f"{'':26s} {'(floor, x rt)':>16s} {'us, ratio':>14s} {'us, ratio, x rt':>20s} "
        f"{'us, ratio, x rt':>29s} {'us, ratio, x rt':>20s} "
        f"{'us (read+cmd+adv ratio)':>25s}"
    )
    for device in args.devices.split(","):
        for visuals in (True, False):
            r = bench(device, args.steps, args.repeats, visuals)
            label = device + ("" if visuals else " (headless)")
            print(
                f"{label:26s} {r['raw_us']:6.1f}us {r['raw_rt']:4.0f}x   "
                f"{_fmt(r['iface_us'], r['iface_ratio']):>14s} "
                f"{_fmt(r['walk_us'], r['walk_ratio'], r['walk_rt']):>20s} "
                f"{_fmt(r['tick_us'], r['tick_ratio'], r['tick_rt']):>29s} "
                f"{_fmt(r['fast_us'], r['fast_ratio'], r['fast_rt']):>20s} "
                f"{r['traj_us']:12.1f}us ({r['iface_traj_ratio']:.2f})"
            )
    print(
        "goals: read+cmd+adv <= 2.0 x raw mj_step; treadmill walker >= 100x real time at 1 kHz "
        "(ratios against the floor of the same line)"
    )


if __name__ == "__main__":
    main()
