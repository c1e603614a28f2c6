"""CANopen driver cost per 1 kHz tick with 6 drives on python-can's virtual bus, and SYNC jitter.

Device: treadmill-3dof (3 driven joints per leg → 6 drives), suspended scenario. Floor, same run:
the same simulated device stepped directly (read + command + advance) with no bus in between.
The driver's own CPU is the main thread's CPU time per tick (time.thread_time); the bus
emulation's and the emulated drives' work runs in python-can's notifier threads and is included
in the process CPU figure.

    .venv/bin/python benchmarks/bench_canopen.py [--ticks 5000] [--paced]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hardware.canopen.emulated import EmulatedCanopenExo
from sim import SimulatedExo


def _pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=5000)
    ap.add_argument("--paced", action="store_true", help="pace SYNC at 1 kHz and report jitter")
    args = ap.parse_args()
    patient = {"height_m": 1.70, "mass_kg": 70.0}

    direct = SimulatedExo(device="treadmill-3dof", patient=patient, scenario="suspended", seed=0)
    direct.start()
    n_act = len(direct.actuated_joint_names)
    zero = np.zeros(n_act)
    t0 = time.perf_counter()
    for _ in range(args.ticks):
        direct.read()
        direct.command(zero)
        direct.advance()
    floor_us = (time.perf_counter() - t0) / args.ticks * 1e6
    direct.close()

    exo = EmulatedCanopenExo(device="treadmill-3dof", patient=patient, scenario="suspended", seed=0)
    exo.start()
    assert len(exo.actuated_joint_names) == 6, exo.actuated_joint_names
    wall = np.empty(args.ticks)
    cpu = np.empty(args.ticks)
    p0 = time.process_time()
    next_t = time.perf_counter()
    for k in range(args.ticks):
        if args.paced:
            # Sleep, not spin: the emulated drives run in this process's other threads.
            next_t += 0.001
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        w0 = time.perf_counter()
        c0 = time.thread_time()
        exo.read()
        exo.command(zero)
        exo.advance()
        cpu[k] = time.thread_time() - c0
        wall[k] = time.perf_counter() - w0
    proc_us = (time.process_time() - p0) / args.ticks * 1e6
    sync = np.diff(np.array(exo.driver.sync_sent_s[-args.ticks :])) * 1e6
    faulted = exo.driver.faulted
    exo.close()

    print(f"ticks: {args.ticks}, drives: 6, paced: {args.paced}, fault: {faulted}")
    print(f"floor (direct simulated device, no bus): {floor_us:8.1f} us/tick")
    print(
        f"driver main-thread CPU per tick:   median {np.median(cpu) * 1e6:8.1f} us   "
        f"p99 {_pct(cpu, 99) * 1e6:8.1f} us"
    )
    print(
        f"tick wall time (bus round trip):   median {np.median(wall) * 1e6:8.1f} us   "
        f"p99 {_pct(wall, 99) * 1e6:8.1f} us"
    )
    print(f"process CPU per tick (driver + emulated drives + bus + sim): {proc_us:8.1f} us")
    print(
        f"SYNC period: mean {sync.mean():8.1f} us  std (jitter) {sync.std():7.1f} us  "
        f"p99 |dev from 1000 us| {_pct(np.abs(sync - 1000.0), 99):7.1f} us"
    )


if __name__ == "__main__":
    main()
