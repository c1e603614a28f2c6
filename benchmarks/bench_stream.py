"""Live streaming to the dashboard, end to end, on the real server (uvicorn on loopback, temp
SQLite, simulated device, one 1 kHz passive gait session):

1. tick → chart latency: ``Date.now()`` when a chart redraw shows a sample minus that tick's
   wall-clock time (``time.time()`` in the worker), p50/p95 over 5 Chromium pages on the live
   page (3D view hidden: software WebGL would measure the renderer, not the stream), next to a
   floor: a bare Python WebSocket client on the same stream (tick → frame received).
2. the loop's p99 tick lateness (the per-tick ``lateness_s`` column of the session's telemetry)
   with 0 browsers and with the 5 browsers connected, same session.
3. the dashboard's first paint (``first-contentful-paint`` of ``/``), next to the floor of a
   one-line page from a ``data:`` URL in the same browser.

Targets: p95 ≤ 100 ms with 5 browsers; Δ p99 lateness ≤ 0.2 ms; first paint ≤ 1 s.
Run: ``.venv/bin/python benchmarks/bench_stream.py [--seconds 15] [--browsers 5]``.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from backend.services.streaming import decode_frame  # noqa: E402
from tests.browser.server import LiveServer  # noqa: E402
from tests.browser.test_dashboard import CHROMIUM, CHROMIUM_ARGS  # noqa: E402


def pct(a: list[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(a, dtype=float), q)) if len(a) else float("nan")


def descendants(root: int) -> list[int]:
    """Every live process under ``root`` (from /proc; Linux)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry.name))
    out: list[int] = []
    todo = [root]
    while todo:
        pid = todo.pop()
        for c in children.get(pid, []):
            out.append(c)
            todo.append(c)
    return out


def is_chromium(pid: int) -> bool:
    try:
        return "chromium" in os.readlink(f"/proc/{pid}/exe")
    except OSError:
        return False


def cpu_s(pids: list[int]) -> dict[int, float]:
    """user + system CPU seconds of each process (its threads; not reaped children)."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[pid] = (int(fields[11]) + int(fields[12])) / tick
    return out


def cpu_used(before: dict[int, float], after: dict[int, float]) -> float:
    return sum(v - before.get(pid, 0.0) for pid, v in after.items())


async def ws_floor(url: str, token: str, seconds: float) -> list[float]:
    """Tick → frame received (ms) for a bare WebSocket client: the server path alone."""
    import websockets

    out: list[float] = []
    async with websockets.connect(url) as ws:
        await ws.send(json.dumps({"token": token}))
        deadline = time.time() + seconds
        while time.time() < deadline:
            msg = await asyncio.wait_for(ws.recv(), 5.0)
            if isinstance(msg, bytes):
                _, wall, _ = decode_frame(msg)
                out.append((time.time() - float(wall[-1])) * 1e3)
    return out


def viewer_rate(seconds: float = 4.0) -> tuple[float, float, float]:
    """Pose updates per second of one session's 3D view fed at 100 Hz (target ≥ 30 Hz), and
    the p95 time to pose one frame; the floor is the telemetry rate offered."""
    from backend.services.viewer import SessionViewer
    from therapy.device import TAXEL_NAMES
    from therapy.devices import load_device

    p = load_device("full-7dof")
    ch = ["t_s"]
    for prefix in ("q_rad", "q_ref_rad", "tau_device_nm"):
        ch += [f"{prefix}.{j}" for j in p.device_joint_names()]
    for side in ("left", "right"):
        ch += [f"plantar_n.{side}.{t}" for t in TAXEL_NAMES]
        ch += [f"grf_n.{side}", f"cop_m.{side}.x", f"cop_m.{side}.y"]
    ch.append("harness_n")
    viewer = SessionViewer(channels=ch, device="full-7dof", height_m=1.75, mass_kg=72.0)
    rng = np.random.default_rng(0)
    n0 = viewer.frames_rendered
    t0 = time.perf_counter()
    sent = 0
    while time.perf_counter() - t0 < seconds:
        viewer.update(rng.uniform(-0.3, 0.3, len(ch)))
        sent += 1
        time.sleep(0.01)
    elapsed = time.perf_counter() - t0
    fps = (viewer.frames_rendered - n0) / elapsed
    p95 = pct(list(viewer.render_times_s), 95) * 1e3
    viewer.close()
    return fps, p95, sent / elapsed


def lateness_p99_ms(
    server: LiveServer, client: httpx.Client, sid: int, t0: float, t1: float
) -> float:
    for _ in range(5):  # the worker may still be compacting its segments (a 500 meanwhile)
        r = client.get(f"/sessions/{sid}/export", params={"format": "parquet"}, timeout=60.0)
        if r.status_code < 500:
            break
        time.sleep(2.0)
    r.raise_for_status()
    table = pq.read_table(io.BytesIO(r.content), columns=["t_s", "lateness_s"])
    t = table.column("t_s").to_numpy()
    late = table.column("lateness_s").to_numpy()
    sel = (t >= t0) & (t < t1)
    return pct(late[sel] * 1e3, 99)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="length of each phase")
    ap.add_argument("--browsers", type=int, default=5)
    ap.add_argument("--device", default="treadmill-3dof")
    ap.add_argument("--mode", default="passive")
    ap.add_argument("--trajectory", default="gait")
    ap.add_argument(
        "--nice",
        type=int,
        default=10,
        help="run the browsers at this niceness (0 = as a local tab; a clinic's browsers run on "
        "other machines, the loop's server should not lend them its CPU)",
    )
    args = ap.parse_args()
    if args.seconds < 5 or args.browsers < 1:
        print("--seconds must be >= 5 and --browsers >= 1", file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    v_fps, v_p95, v_offered = viewer_rate()
    with LiveServer(Path(tempfile.mkdtemp(prefix="bench-stream-"))) as server:
        token = server.token()
        client = httpx.Client(
            base_url=f"{server.url}/api/v1",
            headers={"Authorization": f"Bearer {token}"},
            timeout=20.0,
        )
        pid = client.post(
            "/patients",
            json={
                "mrn": "BENCH-1",
                "first_name": "Bench",
                "last_name": "Mark",
                "birth_date": "1970-01-01",
                "sex": "other",
                "height_m": 1.75,
                "mass_kg": 72,
                "affected_side": "left",
            },
        ).json()["id"]
        duration = 3 * args.seconds + 20
        # the dashboard form's defaults: the device's fastest feasible gait
        devices = {d["name"]: d for d in client.get("/devices").json()}
        parameters: dict[str, object] = {}
        if args.trajectory == "gait":
            dev = devices.get(args.device, {})
            parameters["speed"] = dev.get("default_gait_speed") or "Free"
            if dev.get("default_belt_adapted"):
                parameters["belt_adapted"] = True
        reply = client.post(
            "/sessions",
            json={
                "patient_id": pid,
                "device": args.device,
                "mode": args.mode,
                "trajectory": args.trajectory,
                "duration_s": duration,
                "parameters": parameters,
            },
        )
        if reply.status_code != 201:
            print(f"session refused: {reply.status_code} {reply.text}", file=sys.stderr)
            return 2
        sid = reply.json()["id"]
        client.post(f"/sessions/{sid}/start").raise_for_status()
        # wait for the first telemetry
        for _ in range(200):
            live = client.get(f"/sessions/{sid}").json().get("live")
            if live and live.get("t_s", 0) > 1.0:
                break
            time.sleep(0.1)
        t_session0 = time.time() - float(client.get(f"/sessions/{sid}").json()["live"]["t_s"])

        # Phase A: no browser (the floor of the lateness), and the bare-client latency floor.
        ws_url = server.url.replace("http", "ws") + f"/api/v1/sessions/{sid}/stream"
        a0 = time.time() - t_session0
        try:
            floor_ms = asyncio.run(ws_floor(ws_url, token, args.seconds))
        except Exception as exc:  # the stream ended: say why the session did
            row = client.get(f"/sessions/{sid}").json()
            events = client.get(f"/sessions/{sid}/events").json()
            faults = [
                (e["kind"], e.get("t_s"), e.get("data")) for e in events if "fault" in e["kind"]
            ]
            print(
                f"stream ended ({exc}); session {row['status']}, faults {faults}", file=sys.stderr
            )
            return 1
        a1 = time.time() - t_session0

        # Phase B: N browsers on the live page.
        wrapper = Path(tempfile.mkdtemp(prefix="bench-chromium-")) / "chromium"
        wrapper.write_text(f'#!/bin/sh\nexec nice -n {args.nice} {CHROMIUM} "$@"\n')
        wrapper.chmod(0o755)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(wrapper), args=CHROMIUM_ARGS)
            pages = []
            for _ in range(args.browsers):
                ctx = browser.new_context(viewport={"width": 1280, "height": 900})
                page = ctx.new_page()
                page.goto(server.url + "/")
                page.evaluate(
                    "([t]) => { sessionStorage.setItem('exoclinic.token', t);"
                    " sessionStorage.setItem('exoclinic.hide3d', '1'); }",
                    [token],
                )
                page.goto(f"{server.url}/#/sessions/{sid}/live")
                pages.append(page)
            for page in pages:
                # The therapist watches the charts: scrolled into view (charts out of view are
                # not redrawn, so a page showing none would measure nothing).
                page.wait_for_selector("#live-charts .chart", timeout=60_000)
                page.evaluate("document.getElementById('live-charts').scrollIntoView()")
                page.wait_for_function("window.exoLive && window.exoLive.draws > 3", timeout=60_000)
                page.evaluate("window.exoLive.latencyMs.length = 0")
                page.evaluate(
                    "for (const k of ['arriveMs', 'waitMs', 'drawCostMs'])"
                    " if (window.exoLive[k]) window.exoLive[k].length = 0; window.exoLive.draws = 0"
                )
            assert server.proc is not None
            server_pid = server.proc.pid
            worker_pids = descendants(server_pid)
            browser_pids = [p for p in descendants(os.getpid()) if is_chromium(p)]
            cpu0 = cpu_s(browser_pids), cpu_s([server_pid]), cpu_s(worker_pids)
            b0 = time.time() - t_session0
            time.sleep(args.seconds)
            b1 = time.time() - t_session0
            cpu1 = cpu_s(browser_pids), cpu_s([server_pid]), cpu_s(worker_pids)
            cores = [cpu_used(a, b) / args.seconds for a, b in zip(cpu0, cpu1, strict=True)]
            lat: list[float] = []
            parts: dict[str, list[float]] = {"arriveMs": [], "waitMs": [], "drawCostMs": []}
            draws = []
            for page in pages:
                lat += page.evaluate("window.exoLive.latencyMs.slice()")
                for key, values in parts.items():
                    values += page.evaluate(f"(window.exoLive.{key} || []).slice()")
                draws.append(page.evaluate("window.exoLive.draws"))
            # First paint of the dashboard (fresh context, cold cache) and the browser's floor.
            ctx = browser.new_context()
            fp = ctx.new_page()
            fp.goto("data:text/html,<p>floor</p>")
            fp.wait_for_function(
                "performance.getEntriesByName('first-contentful-paint').length > 0",
                timeout=10_000,
            )
            floor_paint = fp.evaluate(
                "performance.getEntriesByName('first-contentful-paint')[0]?.startTime ?? NaN"
            )
            fp.goto(server.url + "/")
            fp.wait_for_selector("form, h1")
            fp.wait_for_function(
                "performance.getEntriesByName('first-contentful-paint').length > 0",
                timeout=10_000,
            )
            first_paint = fp.evaluate(
                "performance.getEntriesByName('first-contentful-paint')[0]?.startTime ?? NaN"
            )
            # Where the first paint's time goes: the page's HTML and its render-blocking CSS.
            html_ms, css_ms = fp.evaluate(
                "[performance.getEntriesByType('navigation')[0]?.responseEnd ?? NaN,"
                " performance.getEntriesByType('resource').find((e) =>"
                " e.name.endsWith('/static/styles.css'))?.responseEnd ?? NaN]"
            )
            browser.close()
        time.sleep(1.0)
        client.post(f"/sessions/{sid}/stop")
        for _ in range(300):  # the telemetry file is complete once the worker has finished
            if client.get(f"/sessions/{sid}").json()["status"] not in ("running", "paused"):
                break
            time.sleep(0.2)
        time.sleep(2.0)
        late_a = lateness_p99_ms(server, client, sid, a0, a1)
        late_b = lateness_p99_ms(server, client, sid, b0, b1)
        client.close()

    print(
        f"bench_stream ({args.browsers} browsers at nice {args.nice}, {args.seconds:.0f} s phases,"
        f" {args.device} {args.mode} {args.trajectory}, EXO_REALTIME={os.environ.get('EXO_REALTIME', 'auto')},"
        f" {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f})"
    )
    print(
        f"  tick → chart latency  p50 {pct(lat, 50):7.1f} ms  p95 {pct(lat, 95):7.1f} ms"
        f"  (n={len(lat)})   target p95 ≤ 100 ms"
    )
    rate = f"{min(draws) / args.seconds:.0f}–{max(draws) / args.seconds:.0f}"
    print(
        f"    = tick → frame in the page  p50 {pct(parts['arriveMs'], 50):6.1f}"
        f"  p95 {pct(parts['arriveMs'], 95):6.1f} ms (per frame)\n"
        f"    + frame → redraw starts     p50 {pct(parts['waitMs'], 50):6.1f}"
        f"  p95 {pct(parts['waitMs'], 95):6.1f} ms (rAF and pacing; per redraw)\n"
        f"    + the redraw (all charts)   p50 {pct(parts['drawCostMs'], 50):6.1f}"
        f"  p95 {pct(parts['drawCostMs'], 95):6.1f} ms ({rate} redraws/s per page)"
    )
    print(
        f"  CPU during the browser phase: browsers {cores[0]:.2f} cores, server"
        f" {cores[1]:.2f}, session worker {cores[2]:.2f} (of {os.cpu_count()})"
    )
    print(
        f"  floor: bare WS client p50 {pct(floor_ms, 50):7.1f} ms  p95 {pct(floor_ms, 95):7.1f} ms"
        f"  (n={len(floor_ms)})"
    )
    print(
        f"  loop p99 tick lateness: 0 browsers {late_a:.3f} ms, {args.browsers} browsers "
        f"{late_b:.3f} ms, Δ {late_b - late_a:+.3f} ms   target Δ ≤ 0.2 ms"
    )
    print(
        f"  3D view pose updates  {v_fps:7.1f} Hz  (pose+send p95 {v_p95:.2f} ms; telemetry"
        f" offered {v_offered:.0f} Hz)   target ≥ 30 Hz"
    )
    print(
        f"  first paint of /       {first_paint:7.1f} ms  (floor: data: page {floor_paint:.1f} ms)"
        f"   target ≤ 1000 ms\n    (HTML received at {html_ms:.0f} ms, styles.css at {css_ms:.0f} ms)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
