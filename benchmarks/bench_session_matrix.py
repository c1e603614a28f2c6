"""Every session the dashboard offers, run to its end headless: the whole matrix.

    .venv/bin/python benchmarks/bench_session_matrix.py [--seconds 60] [--workers 2]
        [--device NAME ...] [--limit N]

For each device, every choice `therapy.catalogue.session_choices` offers (setting ×
trajectory × mode × walking speed, default parameters, as the new-session form sends it) is
run for ``--seconds`` on the simulator, the patient rotating through a range of bodies
(1.50–1.95 m, 45–110 kg, strength 10–100 %). Prints each run that did not complete (with its
fault), the count per device and mode, and the wall time a simulated second took, against a
floor measured in the same run: the same headless engine on the cheapest choice (a passive
hold, legs free). The test suite runs a sample of this matrix (tests/sim/test_session_matrix.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: The bodies the matrix rotates through: (height m, mass kg, strength %).
PATIENTS: tuple[tuple[float, float, float], ...] = (
    (1.50, 45.0, 10.0),
    (1.70, 70.0, 50.0),
    (1.95, 110.0, 100.0),
    (1.60, 90.0, 30.0),
    (1.85, 60.0, 80.0),
)


def patient(k: int) -> dict[str, Any]:
    height_m, mass_kg, strength_pct = PATIENTS[k % len(PATIENTS)]
    return {
        "height_m": height_m,
        "mass_kg": mass_kg,
        "affected_side": "left",
        "strength_pct": strength_pct,
    }


def run_one(device: str, choice: Any, body: dict[str, Any], seconds: float) -> dict[str, Any]:
    """One offered session, headless: its status, first fault and wall time."""
    from backend.services.headless import run_plan
    from therapy.catalogue import plan_for
    from therapy.devices import load_device

    plan = plan_for(load_device(device), body, choice, duration_s=seconds)
    t0 = time.perf_counter()
    try:
        _, report, run = run_plan(plan)
    except ValueError as exc:  # refused at its start: the form offered what the start refuses
        return {"status": "refused", "fault": str(exc)[:300], "wall_s": 0.0, "sim_s": 0.0}
    wall = time.perf_counter() - t0
    fault = next((f"{e.t_s:.2f} s {e.message}" for e in run.events), "")
    summary = report.get("summary") or {}
    return {
        "status": run.status,
        "fault": fault,
        "wall_s": wall,
        "sim_s": run.duration_s,
        "tracking_max_deg": summary.get("tracking_max_deg"),
    }


def _job(args: tuple[str, Any, dict[str, Any], float]) -> tuple[str, Any, dict[str, Any]]:
    device, choice, body, seconds = args
    return device, choice, run_one(device, choice, body, seconds) | {"body": body}


def main() -> int:
    from therapy.catalogue import Choice, session_choices
    from therapy.devices import list_devices, load_device

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--device", action="append", default=None)
    ap.add_argument("--limit", type=int, default=0, help="at most this many choices a device")
    a = ap.parse_args()

    floor = run_one("full-7dof", Choice("suspended", "hold", "passive"), patient(1), a.seconds)
    floor_s = floor["wall_s"] / floor["sim_s"]
    print(f"floor: passive hold, legs free, full-7dof: {floor_s * 1e3:.1f} ms a simulated s")
    jobs: list[tuple[str, Any, dict[str, Any], float]] = []
    k = 0
    for device in a.device or list_devices():
        profile = load_device(device)
        # what the form offers each body of the rotation (its choices depend on the body)
        offers = [session_choices(profile, patient(i))[0] for i in range(len(PATIENTS))]
        union = list(dict.fromkeys(c for offered in offers for c in offered))
        print(f"{device}: {len(union)} offered to some body of the range")
        for choice in union[: a.limit or None]:
            body = next(
                i for i in range(k, k + len(PATIENTS)) if choice in offers[i % len(PATIENTS)]
            )
            jobs.append((device, choice, patient(body), a.seconds))
            k += 1
    t0 = time.perf_counter()
    done: Counter[tuple[str, str, str]] = Counter()
    per_sim_s: dict[str, list[float]] = {}
    worst_tracking: dict[str, tuple[float, str]] = {}
    failed = 0
    with ProcessPoolExecutor(max_workers=a.workers) as pool:
        for n_done, (device, choice, r) in enumerate(pool.map(_job, jobs), start=1):
            done[(device, choice.mode, r["status"])] += 1
            if n_done % 25 == 0:
                print(f"  {n_done} of {len(jobs)} run", flush=True)
            per_sim_s.setdefault(choice.mode, []).append(r["wall_s"] / max(r["sim_s"], 1e-9))
            err = r.get("tracking_max_deg")
            if err is not None and err > worst_tracking.get(choice.mode, (-1.0, ""))[0]:
                where = f"{device} {choice.scenario} {choice.trajectory} {choice.speed or ''}"
                worst_tracking[choice.mode] = (float(err), f"{where} {r['body']}")
            if r["status"] != "completed":
                failed += 1
                print(
                    f"NOT COMPLETED {device} {choice.scenario} {choice.trajectory} {choice.mode} "
                    f"{choice.speed or ''} body {r['body']}: {r['status']} {r['fault']}",
                    flush=True,
                )
    print(f"\n{len(jobs)} sessions of {a.seconds:g} s in {time.perf_counter() - t0:.0f} s wall")
    for (device, mode, status), n in sorted(done.items()):
        print(f"  {device:16s} {mode:14s} {status:10s} {n}")
    for mode, xs in sorted(per_sim_s.items()):
        xs.sort()
        print(
            f"  wall per simulated s, {mode:14s}: median {xs[len(xs) // 2] * 1e3:6.1f} ms, "
            f"max {xs[-1] * 1e3:6.1f} ms (floor {floor_s * 1e3:.1f} ms)"
        )
    for mode, (err, where) in sorted(worst_tracking.items()):
        print(f"  worst tracking error, {mode:14s}: {err:5.1f}° ({where})")
    print(f"not completed: {failed} of {len(jobs)}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
