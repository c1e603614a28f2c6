"""Replay, re-simulation and batch throughput, each next to a floor measured in the same run.

    python benchmarks/bench_replay.py                 # everything (a few minutes)
    python benchmarks/bench_replay.py --only replay   # replay | resim | batch
    python benchmarks/bench_replay.py --minutes 5     # a shorter synthetic session

1. Headless metric recomputation (what ``exo replay`` does without plots) of a synthetic
   30-minute 1 kHz ``full-7dof`` session: telemetry.parquet → columns → report. Target ≥ 200×
   real time. Floor: reading the Parquet file alone (``pyarrow.parquet.read_table``).
2. Re-simulation of ``full-7dof`` (passive gait, 20 s): ``run_plan`` as ``exo resimulate`` runs
   it. Target ≥ 50× real time. Floor: bare ``mujoco.mj_step`` of the same model, same steps.
3. ``exo batch`` with 2 workers vs 1 worker on the same grid. Target ≥ 1.7× throughput.
   Floor: the machine's own parallelism, two processes burning CPU (2.0× on an idle 2-core box).

CPU time is printed next to wall time: on a machine shared with other jobs the wall figures
drop while the CPU figures do not.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _timed(fn: Any) -> tuple[Any, float, float]:
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


# ---------------------------------------------------------------------------------------------
# 1. replay
# ---------------------------------------------------------------------------------------------
def synthetic_session(minutes: float, seed: int = 0) -> dict[str, np.ndarray]:
    """A recorded-looking full-7dof session: gait references, tracking error, torques, feet."""
    from tests.therapy.test_gait import synth_walk
    from therapy.devices import load_device
    from therapy.loop import telemetry_columns

    rng = np.random.default_rng(seed)
    fs = 1000.0
    n = int(minutes * 60 * fs)
    t = np.arange(n) / fs
    joints = load_device("full-7dof").device_joint_names()
    cols: dict[str, np.ndarray] = {}
    w = 2 * np.pi / 1.1
    walk = synth_walk(rng, n_strides=int(n / fs / 1.1) + 2, stride_s=1.1)
    feet = {"left": walk.left_n[:n], "right": walk.right_n[:n]}
    for name in telemetry_columns(joints):
        group, _, rest = name.partition(".")
        k = hash(rest) % 7  # only shapes the synthetic curves
        phase = 0.0 if rest.startswith("left") else np.pi
        if name == "t_s":
            cols[name] = t
        elif name == "tick":
            cols[name] = np.arange(n, dtype=np.float64)
        elif name == "mode":
            cols[name] = np.ones(n)
        elif name in ("fault", "lateness_s"):
            cols[name] = np.zeros(n)
        elif group in ("q_rad", "q_ref_rad"):
            err = 0.004 * np.sin(3 * w * t + k) if group == "q_rad" else 0.0
            cols[name] = 0.3 * np.sin(w * t + phase + k) + err
        elif group in ("qd_rad_s", "qd_ref_rad_s"):
            cols[name] = 0.3 * w * np.cos(w * t + phase + k)
        elif group.startswith("tau_"):
            cols[name] = 20.0 * np.cos(w * t + phase + k + 0.3) + rng.standard_normal(n)
        elif group == "plantar_n":
            foot = rest.split(".")[0]
            cols[name] = feet[foot] / 6.0
        elif group == "grf_n":
            cols[name] = feet[rest]
        elif group == "cop_m":
            cols[name] = 0.05 * np.sin(w * t)
        elif name == "harness_n":
            cols[name] = 200.0 + rng.standard_normal(n)
        else:
            cols[name] = np.full(n, 60.0)
    return cols


def bench_replay(minutes: float) -> dict[str, Any]:
    from backend.cli.simulate import write_parquet
    from backend.services import telemetry_store as store
    from backend.services.simulations import read_telemetry
    from therapy.metrics import dumps_report, recompute_report, session_report

    cols = synthetic_session(minutes)
    duration_s = minutes * 60.0
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        write_parquet(d / "telemetry.parquet", cols)
        stored = json.loads(dumps_report(session_report(store.read_columns(d))))
        del cols
        size_mb = (d / "telemetry.parquet").stat().st_size / 1e6
        import pyarrow.parquet as pq

        _, floor_w, floor_c = _timed(lambda: pq.read_table(d / "telemetry.parquet"))
        _, store_w, _ = _timed(lambda: store.read_columns(d))

        def replay() -> dict[str, Any]:
            return recompute_report(read_telemetry(d), stored)

        report, full_w, full_c = _timed(replay)
        columns = read_telemetry(d)
        _, comp_w, comp_c = _timed(lambda: recompute_report(columns, stored))
    same = json.loads(dumps_report(report)) == stored
    return {
        "session_s": duration_s,
        "parquet_mb": round(size_mb, 1),
        "floor_read_parquet_x_rt": duration_s / floor_w,
        "telemetry_store_read_columns_x_rt": duration_s / store_w,
        "replay_x_rt": duration_s / full_w,
        "replay_cpu_x_rt": duration_s / full_c,
        "metrics_only_x_rt": duration_s / comp_w,
        "metrics_only_cpu_x_rt": duration_s / comp_c,
        "target_x_rt": 200.0,
        "report_reproduced": same,
    }


# ---------------------------------------------------------------------------------------------
# 2. re-simulation
# ---------------------------------------------------------------------------------------------
def bench_resim(duration_s: float) -> dict[str, Any]:
    import mujoco

    from backend.cli.simulate import make_device
    from backend.services import simulations as sims
    from therapy.loop import SessionSpec

    plan = sims.normalise_plan(
        {"device": "full-7dof", "mode": "passive", "duration_s": duration_s, "seed": 0}
    )
    sims.run_plan(sims.normalise_plan({**plan, "duration_s": 0.05}))  # warm imports/caches
    (_, report), wall, cpu = _timed(lambda: sims.run_plan(plan))
    simulated = float(report["duration_s"])
    exo = make_device(SessionSpec.from_dict(plan))
    model, data = exo.model, exo.data
    steps = int(round(simulated / model.opt.timestep))

    def raw() -> None:
        for _ in range(steps):
            mujoco.mj_step(model, data)

    _, raw_w, raw_c = _timed(raw)
    exo.close()
    return {
        "simulated_s": simulated,
        "resim_x_rt": simulated / wall,
        "resim_cpu_x_rt": simulated / cpu,
        "floor_mj_step_x_rt": simulated / raw_w,
        "floor_mj_step_cpu_x_rt": simulated / raw_c,
        "target_x_rt": 50.0,
    }


# ---------------------------------------------------------------------------------------------
# 3. batch scaling
# ---------------------------------------------------------------------------------------------
def _burn(seconds: float) -> float:
    t_end = time.process_time() + seconds
    x = 0.0
    while time.process_time() < t_end:
        x += sum(i * i for i in range(1000))
    return x


def _parallel_floor(seconds: float = 2.0) -> float:
    """Speed-up of 2 processes over 1 on pure CPU work (what the machine can give now)."""
    ctx = mp.get_context("fork")
    t0 = time.perf_counter()
    _burn(seconds)
    one = time.perf_counter() - t0
    t0 = time.perf_counter()
    procs = [ctx.Process(target=_burn, args=(seconds,)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    two = time.perf_counter() - t0
    return 2.0 * one / two


def bench_batch(cases: int, duration_s: float) -> dict[str, Any]:
    from backend.services import simulations as sims

    grid = sims.grid_from_mapping(
        {
            "base": {"device": "treadmill-3dof", "mode": "active-assist",
                     "duration_s": duration_s},
            "grid": {"seed": list(range(cases))},
        }
    )  # fmt: skip
    out: dict[str, Any] = {"cases": cases, "case_duration_s": duration_s}
    csv: dict[int, bytes] = {}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            result, wall, _ = _timed(
                lambda w=workers, d=tmp: sims.run_batch(grid, Path(d), workers=w, plots=False)
            )
            csv[workers] = (Path(tmp) / "summary.csv").read_bytes()
        out[f"throughput_{workers}w_sim_s_per_s"] = grid.simulated_s / wall
        out[f"failed_{workers}w"] = result.failed
    out["speedup_2w_over_1w"] = out["throughput_2w_sim_s_per_s"] / out["throughput_1w_sim_s_per_s"]
    out["floor_cpu_parallelism_2_over_1"] = _parallel_floor()
    out["target_speedup"] = 1.7
    out["same_summary_1w_2w"] = csv[1] == csv[2]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("replay", "resim", "batch"))
    ap.add_argument("--minutes", type=float, default=30.0, help="synthetic session length")
    ap.add_argument("--resim-s", type=float, default=20.0, help="re-simulated seconds")
    ap.add_argument("--cases", type=int, default=6)
    ap.add_argument("--case-s", type=float, default=2.0)
    args = ap.parse_args()
    print(f"cpus={os.cpu_count()} load={os.getloadavg()[0]:.1f}")
    results: dict[str, Any] = {}
    if args.only in (None, "replay"):
        results["replay"] = bench_replay(args.minutes)
        print("replay", json.dumps(results["replay"], indent=1))
    if args.only in (None, "resim"):
        results["resim"] = bench_resim(args.resim_s)
        print("resim", json.dumps(results["resim"], indent=1))
    if args.only in (None, "batch"):
        results["batch"] = bench_batch(args.cases, args.case_s)
        print("batch", json.dumps(results["batch"], indent=1))


if __name__ == "__main__":
    main()
