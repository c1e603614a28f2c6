"""Session runner timing, next to a floor measured in the same run.

    .venv/bin/python benchmarks/bench_runner.py [--seconds 5]

Floor: a spawned process, at the workers' priority and scheduling class (``EXO_REALTIME``:
auto → SCHED_FIFO where allowed, off → nice only), that does nothing but sleep to a 1 kHz
schedule (the best this host can pace). Run it with EXO_REALTIME=auto and =off to compare. Then the runner's worker with the runner-only test loop (runner overhead: pipe,
telemetry, stream) and with the product loop (MuJoCo + the session engine). Prints tick lateness
p50/p99/max, the e-stop command → applied latency, and telemetry bytes vs raw float32.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backend.services import telemetry_store as store  # noqa: E402
from backend.services.runner import ProcessSessionRunner  # noqa: E402


def _floor(seconds: float, out: Any) -> None:
    import contextlib
    import os

    from backend.services.host_witness import pace_idle
    from backend.services.session_loop import WORKER_NICE
    from therapy.realtime import enter_realtime

    with contextlib.suppress(OSError):  # the same priority the session workers get
        os.setpriority(os.PRIO_PROCESS, 0, WORKER_NICE)
    enter_realtime()  # and the same scheduling class (EXO_REALTIME)
    late, _, _, _ = pace_idle(seconds)  # what `exo host-check` paces
    out.send(late)


class _Sink:
    def __init__(self) -> None:
        self.events: list[tuple[str, dict[str, Any]]] = []
        self.done: dict[int, str] = {}

    def on_event(self, sid: int, kind: str, t_s: float | None, data: Mapping[str, Any]) -> None:
        self.events.append((kind, dict(data)))

    def on_finished(self, sid: int, status: str, report: Any, summary: Mapping[str, Any]) -> None:
        self.done[sid] = status


def _stats(late_s: np.ndarray) -> str:
    ms = late_s * 1e3
    return (
        f"p50 {np.percentile(ms, 50):6.3f} ms  p99 {np.percentile(ms, 99):6.3f} ms  "
        f"max {ms.max():7.3f} ms"
    )


def _session(
    factory: str | None, seconds: float, tmp: Path, sid: int
) -> tuple[np.ndarray, Path, _Sink]:
    runner = ProcessSessionRunner(**({"loop_factory": factory} if factory else {}))
    sink = _Sink()
    spec: Any = {
        "session_id": sid,
        "device": "full-7dof",
        "mode": "passive",
        "trajectory": "gait",
        "parameters": {"speed": "VerySlow", "belt_adapted": True},  # its treadmill default
        "duration_s": seconds,
        "strides": None,
        "patient": {"height_m": 1.75, "mass_kg": 72.0, "affected_side": "right", "rom_rad": {}},
        "telemetry_dir": str(tmp / f"s{sid}"),
    }
    runner.start(spec, sink)
    runner.wait(sid, seconds + 120)
    runner.shutdown()
    directory = Path(spec["telemetry_dir"])
    cols = store.read_columns(directory)
    return cols["lateness_s"][1:], directory, sink


def _estop_latency(tmp: Path, repeats: int) -> list[float]:
    runner = ProcessSessionRunner(loop_factory="tests.backend.test_runner_support:make_loop")
    out = []
    for i in range(repeats):
        sink = _Sink()
        sid = 100 + i
        spec: Any = {
            "session_id": sid, "device": "x", "mode": "passive", "trajectory": "sine",
            "parameters": {}, "duration_s": 30.0, "strides": None,
            "patient": {"height_m": 1.7, "mass_kg": 70.0, "affected_side": "left", "rom_rad": {}},
            "telemetry_dir": str(tmp / f"e{sid}"),
        }  # fmt: skip
        runner.start(spec, sink)
        sub = runner.subscribe(sid)
        while (b := sub.get(5.0)) is not None and b.values[-1, 0] < 0.3:
            pass
        runner.estop(sid)
        runner.wait(sid, 30)
        out += [d["latency_s"] for k, d in sink.events if k == "estop_applied"]
    runner.shutdown()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_runner_"))
    ctx = mp.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_floor, args=(args.seconds, send))
    proc.start()
    floor = recv.recv()
    proc.join()
    import os

    print(
        f"EXO_REALTIME={os.environ.get('EXO_REALTIME', 'auto')}  load_avg={os.getloadavg()[0]:.1f}"
    )
    print(f"floor (bare 1 kHz sleep loop, own process):   {_stats(floor)}")
    late, _, _ = _session("tests.backend.test_runner_support:make_loop", args.seconds, tmp, 1)
    print(f"runner worker, test loop (runner overhead):   {_stats(late)}")
    late, directory, sink = _session(None, args.seconds, tmp, 2)
    print(f"runner worker, product loop (sim + therapy):  {_stats(late)}  → {sink.done.get(2)}")
    cols = store.read_columns(directory)
    ratio = store.disk_bytes(directory) / store.raw_float32_bytes(cols["t_s"].size, len(cols))
    print(
        f"telemetry on disk: {ratio:.1%} of raw float32 ({len(cols)} columns, {cols['t_s'].size} ticks)"
    )
    lat = np.array(_estop_latency(tmp, 5)) * 1e3
    print(
        f"e-stop command → applied in the loop: median {np.median(lat):.3f} ms, max {lat.max():.3f} ms (tick = 1 ms)"
    )


if __name__ == "__main__":
    main()
