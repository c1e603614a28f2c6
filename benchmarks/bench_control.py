"""Control-loop benchmarks: the tick and a headless session.

    python benchmarks/bench_control.py [--session-s 600] [--ticks 20000]

1. Control tick (mode + controller + supervisor + telemetry record; physics excluded: the
   device state is replayed from a buffer) on full-7dof (14 driven joints), median and p99 per
   mode, next to a floor measured in the same run: a bare numpy PD law on 14 joints with
   preallocated buffers (the least any tick can cost).
2. A passive full-7dof session headless on the MuJoCo simulator (paper 002's legs-free
   setting): real-time factor with the usual ticks compiled (`sim.compiled_tick`) and with
   every tick in Python, next to the floors of the same simulator: raw ``mj_step`` and the
   Python device interface with zero torque (``read/command/advance`` only).
Pacing at 1 kHz lives only in the session worker: ``benchmarks/bench_runner.py`` times it.
Also the first tick after `build_kernel` (which warms the kernel: plan, gait-cycle table) next
to the median tick of the same session, and what building took.
Goals: tick median ≤ 20 µs; 10-min session ≥ 50× real time.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from therapy.device import DeviceState
from therapy.devices import load_device
from therapy.engine import SessionEngine, run_headless
from therapy.loop import build_kernel, control_tick
from therapy.plan import SessionPlan
from therapy.telemetry import Telemetry

PATIENT = {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "right"}


def _pct(x: np.ndarray) -> str:
    return f"median {np.median(x) * 1e6:7.1f} µs  p99 {np.percentile(x, 99) * 1e6:7.1f} µs"


def bench_floor(ticks: int) -> np.ndarray:
    n = 14
    q, qd, qr, qdr = (np.random.default_rng(0).normal(size=n) for _ in range(4))
    kp, kd = np.full(n, 500.0), np.full(n, 10.0)
    tau, tmp = np.zeros(n), np.zeros(n)
    lim = np.full(n, 100.0)
    out = np.empty(ticks)
    perf = time.perf_counter
    for i in range(ticks):
        t0 = perf()
        np.subtract(qr, q, out=tau)
        tau *= kp
        np.subtract(qdr, qd, out=tmp)
        tmp *= kd
        tau += tmp
        np.clip(tau, -lim, lim, out=tau)
        out[i] = perf() - t0
    return out


def bench_tick(
    mode: str, ticks: int, controller: str | None = None, first: list[float] | None = None
) -> np.ndarray:
    """Tick time with the state replayed: the joints sit on the reference (steady gait).
    ``first`` gets [build_kernel s, plan s, first tick s]: the plan from the measured pose is
    what `SessionEngine.start` makes after ``device.start()``, before its clock starts."""
    profile = load_device("full-7dof")
    names = profile.device_joint_names()
    act = profile.actuated_joint_names()
    spec = SessionPlan(
        device="full-7dof",
        mode=mode,
        duration_s=ticks / 1000.0 + 10.0,
        controller=controller,
        patient=PATIENT,
        friction=True,
        scenario="suspended",  # the normative gait (the treadmill's belt-adapted one is slower to plan)
    )
    t_build = time.perf_counter()
    k = build_kernel(spec, profile, joint_names=names, actuated_joint_names=act)
    t_build = time.perf_counter() - t_build
    n = len(names)
    idx = k.act_idx
    q, qd = np.zeros(n), np.zeros(n)
    state = DeviceState(0.0, names, q, qd, np.zeros(n), tau_patient_nm=np.zeros(n))
    tel = Telemetry(k.columns, block_rows=ticks + 10)
    t_plan = time.perf_counter()
    k.plan(state)
    t_plan = time.perf_counter() - t_plan
    warm = 3000  # past the blend-in: steady gait
    out = np.empty(ticks)
    perf = time.perf_counter
    for i in range(warm + ticks):
        state.t_s = i * 1e-3
        row = tel.next_row()
        t0 = perf()
        control_tick(k, state, 0.0, row)
        dt = perf() - t0
        q[idx] = k.ref.q_rad  # the plant follows perfectly (physics excluded)
        qd[idx] = k.ref.qd_rad_s
        if i >= warm:
            out[i - warm] = dt
        elif i == 0 and first is not None:
            first[:] = [t_build, t_plan, dt]
    return out


def bench_session(session_s: float) -> dict[str, float]:
    """Real-time factors (wall clock, and process CPU time: what an unshared core would give)
    of the session — its usual ticks compiled (`sim.compiled_tick`), and every tick in
    Python (``compiled=False``, shorter) — next to two floors of the same simulator: raw
    ``mj_step`` (the least any session costs) and ``read/command/advance`` with zero torque
    through the Python device interface."""
    import mujoco

    import sim

    def exo() -> object:
        return sim.SimulatedExo(
            "full-7dof", patient=PATIENT, scenario="suspended", seed=0, intent="none"
        )

    out: dict[str, float] = {}
    n_floor = int(min(session_s, 20.0) * 1000)
    raw_dev = exo()
    model, data = raw_dev.model, raw_dev.data  # type: ignore[attr-defined]
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(n_floor):
        mujoco.mj_step(model, data)
    out["raw_mj_step"] = (n_floor / 1000.0) / (time.perf_counter() - t0)
    out["raw_mj_step_cpu"] = (n_floor / 1000.0) / (time.process_time() - c0)
    floor_dev = exo()
    floor_dev.start()  # type: ignore[attr-defined]
    zero = np.zeros(14)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(n_floor):
        floor_dev.read()  # type: ignore[attr-defined]
        floor_dev.command(zero)  # type: ignore[attr-defined]
        floor_dev.advance()  # type: ignore[attr-defined]
    out["interface"] = (n_floor / 1000.0) / (time.perf_counter() - t0)
    out["interface_cpu"] = (n_floor / 1000.0) / (time.process_time() - c0)
    for compiled, length_s, key in ((True, session_s, "session"), (False, 60.0, "python")):
        dev = exo()
        spec = SessionPlan(
            device="full-7dof", scenario="suspended", duration_s=length_s, patient=PATIENT
        )
        k = build_kernel(
            spec,
            load_device("full-7dof"),
            joint_names=dev.joint_names,  # type: ignore[attr-defined]
            actuated_joint_names=dev.actuated_joint_names,  # type: ignore[attr-defined]
        )
        engine = SessionEngine(k, dev, compiled=compiled)  # type: ignore[arg-type]
        c0 = time.process_time()
        res = run_headless(engine)
        out[key] = res.duration_s / res.wall_s
        out[key + "_cpu"] = res.duration_s / (time.process_time() - c0)
        if compiled:
            out["compiled_share"] = res.ticks_compiled / max(res.ticks, 1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--session-s", type=float, default=600.0, help="headless session length")
    ap.add_argument("--skip-sim", action="store_true")
    a = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print(f"floor  bare numpy PD, 14 joints        {_pct(bench_floor(a.ticks))}")
    first: list[float] = []
    x = bench_tick("passive", a.ticks, None, first)
    print(
        f"first  passive tick                    {first[2] * 1e6:7.1f} µs"
        f"   (median tick {np.median(x) * 1e6:.1f} µs; before it: build_kernel incl. warm-up"
        f" {first[0] * 1e3:.0f} ms, plan from the pose {first[1] * 1e3:.1f} ms)"
    )
    for mode, ctrl in (
        ("passive", "computed_torque"),
        ("passive", "pid"),
        ("active-assist", None),
        ("active-resist", None),
        ("active", None),
    ):
        x = bench_tick(mode, a.ticks, ctrl)
        print(f"tick   {mode:13s} {ctrl or 'default':16s} {_pct(x)}   (goal median ≤ 20 µs)")
    if a.skip_sim:
        return
    r = bench_session(a.session_s)
    print(
        f"session passive full-7dof {a.session_s:.0f} s headless: {r['session']:6.1f}× real time"
        f" ({r['compiled_share'] * 100:.1f} % of ticks compiled; goal ≥ 50×)   floors: raw"
        f" mj_step {r['raw_mj_step']:6.1f}×, Python device interface {r['interface']:6.1f}×;"
        f" every tick in Python (60 s) {r['python']:6.1f}×"
    )
    print(
        f"session  by process CPU time:           {r['session_cpu']:6.1f}× real time"
        f"   (raw mj_step {r['raw_mj_step_cpu']:6.1f}×; beyond the step"
        f" {(1.0 / r['session_cpu'] - 1.0 / r['raw_mj_step_cpu']) * 1e3:.1f} µs/tick)"
    )


if __name__ == "__main__":
    main()
