"""Inverse dynamics of the full-7dof leg: our RNEA against Pinocchio's ``rnea`` as the floor.

    .venv/bin/python benchmarks/bench_dynamics.py [--samples 10000] [--repeats 7]

Prints µs per sample for a whole (T, n) trajectory (goal ≤ 2 µs), the latency of one call
(a control tick), the same for Pinocchio on the same chain (built joint by joint from the
chain's joint frames), and the largest torque difference between the two.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from therapy.devices import load_device  # noqa: E402
from therapy.kinematics import DHChain  # noqa: E402


def pinocchio_model(chain: DHChain) -> Any:
    """A Pinocchio model with the chain's joint frames, inertias and gravity."""
    import pinocchio as pin

    f = chain.frames
    model = pin.Model()
    parent = 0
    for i in range(chain.n):
        joint = pin.JointModelPZ() if f.prismatic[i] else pin.JointModelRZ()
        placement = pin.SE3(f.tree[i, :3, :3].copy(), f.tree[i, :3, 3].copy())
        parent = model.addJoint(parent, joint, placement, f"j{i}")
        inertia = pin.Inertia(float(f.mass[i]), f.com_j[i].copy(), f.inertia_j[i].copy())
        model.appendBodyToJoint(parent, inertia, pin.SE3.Identity())
    model.gravity = pin.Motion(np.concatenate([chain.gravity, np.zeros(3)]))
    return model


CLOCK = time.perf_counter


def best_of(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = CLOCK()
        fn()
        times.append(CLOCK() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument(
        "--cpu-time",
        action="store_true",
        help="time with the process CPU clock (steadier on a busy machine) instead of wall clock",
    )
    args = ap.parse_args()
    global CLOCK
    if args.cpu_time:
        CLOCK = time.process_time
    t_n = args.samples

    profile = load_device("full-7dof")
    chain = profile.chain({"height_m": 1.7018, "mass_kg": 73.95})
    rng = np.random.default_rng(0)
    # a gait-like trajectory: smooth sinusoids, one second per cycle
    t = np.linspace(0.0, t_n / 1000.0, t_n)[:, None]
    amp, phase = rng.uniform(0.1, 0.6, chain.n), rng.uniform(0, 2 * math.pi, chain.n)
    amp[np.array(chain.joint_kinds) == "prismatic"] = 0.004
    w = 2 * math.pi
    q = amp * np.sin(w * t + phase)
    qd = amp * w * np.cos(w * t + phase)
    qdd = -amp * w * w * np.sin(w * t + phase)

    tau = chain.inverse_dynamics(q, qd, qdd)
    batch_s = best_of(lambda: chain.inverse_dynamics(q, qd, qdd), args.repeats)
    k = min(2000, t_n)
    single_s = best_of(lambda: [chain.inverse_dynamics(q[i], qd[i], qdd[i]) for i in range(k)], 3)
    m_s = best_of(lambda: [chain.mass_matrix(q[i]) for i in range(200)], 3) / 200
    c_s = best_of(lambda: [chain.coriolis_matrix(q[i], qd[i]) for i in range(200)], 3) / 200

    print(
        f"chain: full-7dof, n = {chain.n} joints ({''.join(k[0].upper() for k in chain.joint_kinds)})"
    )
    print(f"{'':34s}{'ours':>12s}{'pinocchio':>12s}")
    try:
        import pinocchio as pin
    except ImportError:  # pragma: no cover - dev dependency
        pin = None
    pin_traj = pin_single = math.nan
    diff = math.nan
    if pin is not None:
        model = pinocchio_model(chain)
        data = model.createData()
        tau_pin = np.array([pin.rnea(model, data, q[i], qd[i], qdd[i]) for i in range(t_n)])
        diff = float(np.abs(tau_pin - tau).max())
        pin_traj = best_of(
            lambda: [pin.rnea(model, data, q[i], qd[i], qdd[i]) for i in range(t_n)], args.repeats
        )
        qi, qdi, qddi = q[0].copy(), qd[0].copy(), qdd[0].copy()
        pin_single = (
            best_of(lambda: [pin.rnea(model, data, qi, qdi, qddi) for _ in range(k)], 3) / k
        )
    us = 1e6
    print(
        f"{'trajectory, µs per sample':34s}{batch_s / t_n * us:12.3f}{pin_traj / t_n * us:12.3f}"
        f"   (T = {t_n}; goal ≤ 2 µs)"
    )
    print(f"{'one call (control tick), µs':34s}{single_s / k * us:12.1f}{pin_single * us:12.2f}")
    print(f"{'mass_matrix one call, µs':34s}{m_s * us:12.1f}")
    print(f"{'coriolis_matrix one call, µs':34s}{c_s * us:12.1f}")
    print(f"max |tau_ours - tau_pinocchio| = {diff:.3g} N·m (max |tau| = {np.abs(tau).max():.1f})")
    print(
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs "
        f"({'CPU' if args.cpu_time else 'wall'}-clock best of runs)"
    )


if __name__ == "__main__":
    main()
