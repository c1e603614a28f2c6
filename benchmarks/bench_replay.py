"""Replay, re-simulation and batch throughput, each next to a floor measured in the same run.

    python benchmarks/bench_replay.py                 # everything (a few minutes)
    python benchmarks/bench_replay.py --only replay   # replay | resim | batch
    python benchmarks/bench_replay.py --minutes 5     # a shorter synthetic session

1. Headless metric recomputation of a synthetic 30-minute 1 kHz ``full-7dof`` session, as
   ``exo replay DIR --no-plots`` does it: in-process (``backend.cli.replay.replay``: read the
   columns, recompute, compare with the stored report, write report.json / replay.json) and
   as the command itself in a fresh process (start-up and imports included). Target ≥ 200×
   real time. Floor: reading the Parquet file alone (``pyarrow.parquet.read_table``).
2. Re-simulation of ``full-7dof`` (20 s and 5 min of passive gait: legs free, paper 002's setting; and on
   the treadmill at its walking default, whose foot contacts make ``mj_step`` itself ~2×
   dearer) as ``exo resimulate`` runs it
   (``backend.cli.resimulate.resimulate`` on a recorded folder: run, write, check the
   telemetry), in-process and as the command itself in a fresh process (``exo_resimulate_
   process``: start-up, imports and the compiled tick's load from numba's cache included).
   Target ≥ 50× real time. Floors: the bare loop (``run_headless`` of the engine
   on the same plan: what the re-simulation path adds is the difference) and bare
   ``mujoco.mj_step`` of the same model, same steps. Two lengths (``--resim-s 20,300``): a
   run has fixed costs (model, plan, kernel, report: ~0.2 s in-process; the command's start
   ~1.5 s more), which a 20 s session feels and a clinical session of minutes does not.
3. ``exo batch`` with 2 workers vs 1 worker on the same grid (the fork server warmed first,
   so neither run pays its start). Target ≥ 1.7× throughput. Floor: the machine's own
   parallelism right before and right after each pair, two processes burning CPU (2.0× on an
   idle 2-core box). Pairs are repeated, alternately 1 worker first and 2 workers first; a
   pair is clean when both its floors are ≥ 1.8 (the machine gave both cores throughout:
   on a box shared with other jobs the figures of the other pairs say more about the load
   than about the batch). The 1-worker run's CPU/wall shows it used one core.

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
    from therapy.telemetry import telemetry_columns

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


def _child_cpu_s() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _metrics_only(columns: Any, stored: Any) -> tuple[Any, float, float]:
    from therapy.metrics import recompute_report

    return _timed(lambda: recompute_report(columns, stored))


def bench_replay(minutes: float) -> dict[str, Any]:
    import subprocess

    from backend.cli.replay import replay
    from backend.cli.simulate import write_parquet
    from backend.services import simulations as sims
    from backend.services import telemetry_store as store
    from therapy.metrics import dumps_report, session_report

    sims.prefer_small_pages()  # as `exo replay` does (see its docstring for why)
    sims.reuse_freed_memory()  # likewise
    cols = synthetic_session(minutes)
    duration_s = minutes * 60.0
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "session"
        d.mkdir()
        write_parquet(d / "telemetry.parquet", cols)
        del cols
        (d / "report.json").write_text(dumps_report(session_report(store.read_columns(d))))
        size_mb = (d / "telemetry.parquet").stat().st_size / 1e6
        import pyarrow.parquet as pq

        _, floor_w, floor_c = _timed(lambda: pq.read_table(d / "telemetry.parquet"))
        rec = sims.load_recorded(str(d))
        (report, summary), full_w, full_c = _timed(
            lambda: replay(rec, out=Path(tmp) / "replay", plots=False)
        )
        _, comp_w, comp_c = _metrics_only(sims.read_telemetry(d), rec.report or {})
        exo = Path(sys.executable).with_name("exo")
        cmd = [str(exo), "replay", str(d), "--no-plots", "--out", str(Path(tmp) / "cli")]
        c0, w0 = _child_cpu_s(), time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        cli_w, cli_c = time.perf_counter() - w0, _child_cpu_s() - c0
    return {
        "session_s": duration_s,
        "parquet_mb": round(size_mb, 1),
        "floor_read_parquet_x_rt": duration_s / floor_w,
        "floor_read_parquet_cpu_x_rt": duration_s / floor_c,
        "replay_x_rt": duration_s / full_w,
        "replay_cpu_x_rt": duration_s / full_c,
        "exo_replay_process_x_rt": duration_s / cli_w,
        "exo_replay_process_cpu_x_rt": duration_s / cli_c,
        "metrics_only_x_rt": duration_s / comp_w,
        "metrics_only_cpu_x_rt": duration_s / comp_c,
        "target_x_rt": 200.0,
        "report_reproduced": bool(summary["reproduced"]),
        "exo_replay_exit_code": proc.returncode,
    }


# ---------------------------------------------------------------------------------------------
# 2. re-simulation
# ---------------------------------------------------------------------------------------------
def bench_resim(duration_s: float, setting: str = "treadmill") -> dict[str, Any]:
    import mujoco

    from backend.cli.resimulate import resimulate
    from backend.services import simulations as sims
    from backend.services.headless import make_device
    from therapy.engine import compile_session, run_headless
    from therapy.metrics import dumps_report
    from therapy.plan import SessionPlan

    if setting == "treadmill":
        # the device's treadmill walking default (the normative Free gait is refused there)
        which: dict[str, Any] = {"speed": "VerySlow", "parameters": {"belt_adapted": True}}
    else:  # paper 002's setting: legs free, the normative gait
        which = {"scenario": "suspended"}
    sims.prefer_small_pages()  # as `exo resimulate` does (floors measured with it too)
    sims.reuse_freed_memory()
    plan = sims.normalise_plan(
        {"device": "full-7dof", "mode": "passive", "duration_s": duration_s, "seed": 0, **which}
    )
    sims.run_plan(sims.normalise_plan({**plan, "duration_s": 0.05}))  # warm imports/caches

    def bare_loop() -> Any:
        spec = SessionPlan.from_dict(plan)
        return run_headless(compile_session(spec, make_device(spec)))

    loop_result, loop_w, loop_c = _timed(bare_loop)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "recorded"
        src.mkdir()
        (columns, report), plan_w, plan_c = _timed(lambda: sims.run_plan(plan))
        sims.write_columns_parquet(src / "telemetry.parquet", columns)
        (src / "plan.json").write_text(json.dumps(plan))
        (src / "report.json").write_text(dumps_report(report))
        rec = sims.load_recorded(str(src))
        summary, resim_w, resim_c = _timed(lambda: resimulate(rec, [], Path(tmp) / "resim"))
        # the command itself, in a fresh process: imports, the compiled tick's load from
        # numba's cache, the MuJoCo model, the first plan (what one `exo resimulate` pays)
        import subprocess

        cmd = [str(Path(sys.executable).with_name("exo")), "resimulate", str(src), "--out",
               str(Path(tmp) / "cli")]  # fmt: skip
        c0, w0 = _child_cpu_s(), time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        cli_w, cli_c = time.perf_counter() - w0, _child_cpu_s() - c0
    simulated = float(report["duration_s"])
    exo = make_device(SessionPlan.from_dict(plan))
    model, data = exo.model, exo.data
    steps = int(round(simulated / model.opt.timestep))

    def raw() -> None:
        for _ in range(steps):
            mujoco.mj_step(model, data)

    _, raw_w, raw_c = _timed(raw)
    exo.close()
    return {
        "setting": setting,
        "simulated_s": simulated,
        "resimulate_x_rt": simulated / resim_w,
        "resimulate_cpu_x_rt": simulated / resim_c,
        "run_plan_x_rt": simulated / plan_w,
        "run_plan_cpu_x_rt": simulated / plan_c,
        "floor_bare_loop_x_rt": loop_result.duration_s / loop_w,
        "floor_bare_loop_cpu_x_rt": loop_result.duration_s / loop_c,
        "resimulate_cpu_over_bare_loop": resim_c / loop_c,
        "exo_resimulate_process_x_rt": simulated / cli_w,
        "exo_resimulate_process_cpu_x_rt": simulated / cli_c,
        "exo_resimulate_exit_code": proc.returncode,
        "floor_mj_step_x_rt": simulated / raw_w,
        "floor_mj_step_cpu_x_rt": simulated / raw_c,
        "target_x_rt": 50.0,
        "telemetry_identical": summary.get("telemetry_identical"),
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


#: A floor (2 burners over 1) at which the machine gave both cores to the pair.
CLEAN_FLOOR = 1.8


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


def bench_batch(cases: int, duration_s: float, pairs: int) -> dict[str, Any]:
    from backend.services import simulations as sims

    grid = sims.grid_from_mapping(
        {
            "base": {"device": "treadmill-3dof", "mode": "active-assist",
                     "duration_s": duration_s},
            "grid": {"seed": list(range(cases))},
        }
    )  # fmt: skip
    warm = sims.grid_from_mapping({"base": {**grid.cases[0], "duration_s": 0.05}})
    with tempfile.TemporaryDirectory() as tmp:  # start the fork server outside the timing
        sims.run_batch(warm, Path(tmp), workers=2, plots=False)
    out: dict[str, Any] = {"cases": cases, "case_duration_s": duration_s, "pairs": []}
    csv: dict[int, bytes] = {}
    for k in range(pairs):
        pair: dict[str, Any] = {"floor_cpu_parallelism_2_over_1": _parallel_floor()}
        busiest: dict[int, float] = {}
        total_cpu: dict[int, float] = {}
        # alternate which run goes first: a load that rises or falls during a pair then
        # favours neither
        order = (1, 2) if k % 2 == 0 else (2, 1)
        pair["order"] = f"{order[0]}w,{order[1]}w"
        for workers in order:
            with tempfile.TemporaryDirectory() as tmp:
                result, wall, _ = _timed(
                    lambda w=workers, d=tmp: sims.run_batch(grid, Path(d), workers=w, plots=False)
                )
                csv[workers] = (Path(tmp) / "summary.csv").read_bytes()
                timing = json.loads((Path(tmp) / "timing.json").read_text())
            pair[f"throughput_{workers}w_sim_s_per_s"] = grid.simulated_s / wall
            pair[f"workers_cpu_over_wall_{workers}w"] = sum(timing["case_cpu_s"]) / wall
            pair[f"failed_{workers}w"] = result.failed
            per_worker: dict[int, float] = {}
            for pid, cpu in zip(timing["case_worker_pid"], timing["case_cpu_s"], strict=True):
                per_worker[pid] = per_worker.get(pid, 0.0) + cpu
            busiest[workers] = max(per_worker.values())
            total_cpu[workers] = sum(timing["case_cpu_s"])
        # CPU seconds per case, 2 workers vs 1 (1.0: running side by side costs nothing extra;
        # on a loaded machine both drift with cache contention from the other jobs)
        pair["case_cpu_2w_over_1w"] = total_cpu[2] / total_cpu[1]
        # how evenly the 2 workers shared the work (2.0 = perfectly)
        pair["balance_2w"] = total_cpu[2] / busiest[2]
        # what an idle 2-core machine would give: the 1-worker work / the busiest worker's
        # share (a projection from CPU times, assuming wall = CPU when nothing else runs;
        # above 2.0 only through the noise in case_cpu_2w_over_1w)
        pair["projected_idle_speedup"] = total_cpu[1] / busiest[2]
        pair["speedup_2w_over_1w"] = (
            pair["throughput_2w_sim_s_per_s"] / pair["throughput_1w_sim_s_per_s"]
        )
        pair["load_1min"] = os.getloadavg()[0]
        # the floor again right after the pair: a pair whose floors, before and after, both
        # show the machine giving its two cores (>= CLEAN_FLOOR) is a clean measurement
        pair["floor_after_cpu_parallelism_2_over_1"] = _parallel_floor()
        pair["floor_min"] = min(
            pair["floor_cpu_parallelism_2_over_1"], pair["floor_after_cpu_parallelism_2_over_1"]
        )
        pair["speedup_over_floor_min"] = pair["speedup_2w_over_1w"] / pair["floor_min"]
        out["pairs"].append(pair)
    out["best_speedup_2w_over_1w"] = max(p["speedup_2w_over_1w"] for p in out["pairs"])
    out["best_floor_cpu_parallelism"] = max(
        p["floor_cpu_parallelism_2_over_1"] for p in out["pairs"]
    )
    clean = [p for p in out["pairs"] if p["floor_min"] >= CLEAN_FLOOR]
    out["clean_pairs"] = len(clean)
    out["best_speedup_clean_pairs"] = max(p["speedup_2w_over_1w"] for p in clean) if clean else None
    out["target_speedup"] = 1.7
    out["same_summary_1w_2w"] = csv[1] == csv[2]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("replay", "resim", "batch"))
    ap.add_argument("--minutes", type=float, default=30.0, help="synthetic session length")
    ap.add_argument(
        "--resim-s",
        type=lambda text: [float(x) for x in text.split(",")],
        default=[20.0, 300.0],
        help="re-simulated session lengths, comma-separated (s)",
    )
    ap.add_argument("--cases", type=int, default=8)
    ap.add_argument("--case-s", type=float, default=4.0)
    ap.add_argument("--pairs", type=int, default=4, help="1-worker/2-worker pairs to run")
    args = ap.parse_args()
    print(f"cpus={os.cpu_count()} load={os.getloadavg()[0]:.1f} (1-min average)")
    results: dict[str, Any] = {}
    if args.only in (None, "replay"):
        results["replay"] = bench_replay(args.minutes)
        print("replay", json.dumps(results["replay"], indent=1))
    if args.only in (None, "resim"):
        for seconds in args.resim_s:
            for setting in ("suspended", "treadmill"):
                key = f"resim_{setting}_{seconds:g}s"
                results[key] = r = bench_resim(seconds, setting)
                print(f"resim ({setting}, {seconds:g} s)", json.dumps(r, indent=1))
    if args.only in (None, "batch"):
        results["batch"] = bench_batch(args.cases, args.case_s, args.pairs)
        print("batch", json.dumps(results["batch"], indent=1))
    print(f"load={os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
