"""Dependable sessions on a clinic PC's ordinary load: the acceptance run.

    .venv/bin/python benchmarks/load_acceptance.py [--sessions 20] [--seconds 60]
        [--browsers 2] [--no-stress] [--no-suite]

The real server (uvicorn on loopback, temp SQLite, simulated device) runs ``--sessions``
consecutive sessions of ``--seconds`` each (the dashboard form's default: the device's passive
treadmill gait), while the machine carries the load a clinic PC may have:

- ``--browsers`` Chromium instances (separate browser processes) showing the session's live
  page *with* the 3D view (software WebGL);
- ``stress-ng --cpu 2 --io 1 --vm 1 --vm-bytes 1G`` at normal priority (Debian's stress-ng);
- the test suite's therapy and simulator tests, run over and over.

For each session it prints the outcome, each fault with the host witness's verdict (the
computer itself stalled, or the stall was the session's), the time from the start request
to the first live data drawn on each page, and where that time went: the start request, the
loop's start-up (``summary.start_up``: session assigned, built, ready) and, per page, the first
sample's tick, its arrival and its drawing. ``--no-suite`` when the suite runs beside it anyway
(a CI run). The floor, measured in the same run before the load
starts: the first-data time of one session with one browser on the idle machine.
Pass: no stop that the witness attributes to the session; first live data ≤ 2 s.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.browser.server import LiveServer  # noqa: E402
from tests.browser.test_dashboard import CHROMIUM, CHROMIUM_ARGS  # noqa: E402

DEVICE = "treadmill-3dof"
SESSION_STALL = "the stall was this session's"
HOST_STALL = "the computer itself stalled"


def _patient(client: httpx.Client) -> int:
    r = client.post(
        "/patients",
        json={
            "mrn": f"LOAD-{time.time_ns()}", "first_name": "Load", "last_name": "Test",
            "birth_date": "1960-05-05", "sex": "female", "height_m": 1.70, "mass_kg": 70,
            "affected_side": "left",
        },
    )  # fmt: skip
    r.raise_for_status()
    return int(r.json()["id"])


def _session(client: httpx.Client, pid: int, seconds: float) -> int:
    dev = client.get(f"/devices/{DEVICE}").json()
    parameters: dict[str, Any] = {"speed": dev["default_gait_speed"]}
    if dev.get("default_belt_adapted"):
        parameters["belt_adapted"] = True
    r = client.post(
        "/sessions",
        json={"patient_id": pid, "device": DEVICE, "mode": "passive", "trajectory": "gait",
              "duration_s": seconds, "parameters": parameters},
    )  # fmt: skip
    r.raise_for_status()
    return int(r.json()["id"])


def _first_data_s(
    pages: list[Any], sid: int, started: float, timeout_s: float = 60.0
) -> list[float]:
    """Seconds from the start request until each page drew this session's live data (nan:
    never). The page's counters are its current session's (`window.exoLive.sessionId`)."""
    out = [float("nan")] * len(pages)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(x != x for x in out):
        for i, page in enumerate(pages):
            if out[i] != out[i]:
                with contextlib.suppress(Exception):
                    drew = page.evaluate(
                        "(sid) => String(window.exoLive?.sessionId) === String(sid)"
                        " && (window.exoLive?.draws || 0) > 0",
                        sid,
                    )
                    if drew:
                        out[i] = time.monotonic() - started
        time.sleep(0.02)
    return out


def _run_one(
    client: httpx.Client, server: LiveServer, pages: list[Any], pid: int, seconds: float
) -> dict[str, Any]:
    sid = _session(client, pid, seconds)
    for page in pages:  # the therapist opens the live page as the session starts
        page.goto(f"{server.url}/#/sessions/{sid}/live")
    started = time.monotonic()
    started_unix = time.time()
    client.post(f"/sessions/{sid}/start").raise_for_status()
    start_request_s = time.monotonic() - started
    first = _first_data_s(pages, sid, started)
    legs = []  # per page: start → first tick (the loop's start-up), → arrived, → drawn (s)
    for page in pages:
        with contextlib.suppress(Exception):
            f = page.evaluate("() => window.exoLive?.first")
            if f and f.get("tickS"):
                legs.append((f["tickS"] - started_unix, f["arriveS"] - f["tickS"],
                             f["drawnS"] - f["arriveS"] if f.get("drawnS") else float("nan")))  # fmt: skip
    deadline = time.monotonic() + seconds + 120.0
    row: dict[str, Any] = {}
    while time.monotonic() < deadline:
        got = client.get(f"/sessions/{sid}")
        got.raise_for_status()
        row = got.json()
        if row["status"] not in ("scheduled", "running", "paused"):
            break
        time.sleep(1.0)
    # (a safety_stop repeats its fault's code and message: the fault carries the verdict)
    faults = [
        e.get("data") or {} for e in row.get("events", []) if e["kind"] in ("fault", "device_fault")
    ]
    verdicts = []
    for f in faults:
        msg = str(f.get("message", ""))
        who = "session" if SESSION_STALL in msg else "host" if HOST_STALL in msg else "physics"
        verdicts.append((f.get("code"), who, msg[:160]))
    start_up = (row.get("summary") or {}).get("start_up") or {}
    return {"id": sid, "status": row.get("status"), "first_data_s": first, "faults": verdicts,
            "legs": legs, "start_request_s": start_request_s, "start_up": start_up}  # fmt: skip


def _launch(pw: Any, nice: int) -> Any:
    wrapper = Path(tempfile.mkdtemp(prefix="load-chromium-")) / "chromium"
    wrapper.write_text(f'#!/bin/sh\nexec nice -n {nice} {CHROMIUM} "$@"\n')
    wrapper.chmod(0o755)
    return pw.chromium.launch(executable_path=str(wrapper), args=CHROMIUM_ARGS)


def _page(browser: Any, server: LiveServer, token: str) -> Any:
    page = browser.new_context(viewport={"width": 1280, "height": 900}).new_page()
    page.goto(server.url + "/")
    page.evaluate("([t]) => { sessionStorage.setItem('exoclinic.token', t); }", [token])
    return page


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sessions", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--browsers", type=int, default=2)
    ap.add_argument("--no-stress", action="store_true")
    ap.add_argument("--no-suite", action="store_true")
    a = ap.parse_args()
    from playwright.sync_api import sync_playwright

    load: list[subprocess.Popen[bytes]] = []
    results: list[dict[str, Any]] = []
    # tokens that outlast the run (20 sessions take ~30 min; the default expiry is 15 min)
    env = {"EXO_ACCESS_TOKEN_EXPIRE_MINUTES": "240"}
    with LiveServer(Path(tempfile.mkdtemp(prefix="load-acceptance-")), env_extra=env) as server:
        token = server.token()
        client = httpx.Client(
            base_url=f"{server.url}/api/v1",
            headers={"Authorization": f"Bearer {token}"},
            timeout=30.0,
        )
        pid = _patient(client)
        with sync_playwright() as pw:
            # floor: one browser, idle machine, a short session
            browser = _launch(pw, 0)
            floor = _run_one(client, server, [_page(browser, server, token)], pid, 15.0)
            browser.close()
            legs = "; ".join("/".join(f"{x:.2f}" for x in leg) for leg in floor["legs"])
            print(f"floor (idle, 1 browser): first live data {floor['first_data_s'][0]:.2f} s "
                  f"(first tick/arrived/drawn {legs})")  # fmt: skip
            try:
                if not a.no_stress and shutil.which("stress-ng"):
                    load.append(
                        subprocess.Popen(
                            [
                                "stress-ng",
                                "--cpu",
                                "2",
                                "--io",
                                "1",
                                "--vm",
                                "1",
                                "--vm-bytes",
                                "1G",
                                "--timeout",
                                "0",
                            ],
                            stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL,
                        )  # fmt: skip
                    )
                elif not a.no_stress:
                    print("stress-ng not installed (apt-get install stress-ng): no CPU load")
                if not a.no_suite:
                    suite = (
                        f"while true; do {sys.executable} -m pytest -q -p no:cacheprovider "
                        "tests/therapy tests/sim >/dev/null 2>&1; done"
                    )
                    # a process group of its own: the loop and the pytest it runs end together
                    load.append(
                        subprocess.Popen(["sh", "-c", suite], cwd=ROOT, start_new_session=True)
                    )
                browsers = [_launch(pw, 0) for _ in range(a.browsers)]
                pages = [_page(b, server, token) for b in browsers]
                for k in range(a.sessions):
                    r = _run_one(client, server, pages, pid, a.seconds)
                    results.append(r)
                    first = ", ".join(f"{x:.2f}" for x in r["first_data_s"])
                    legs = "; ".join("/".join(f"{x:.2f}" for x in leg) for leg in r["legs"])
                    print(f"session {k + 1:2d}: {r['status']:10s} first data {first} s "
                          f"(start request {r['start_request_s']:.2f} s; loop {r['start_up']};"
                          f" first tick/arrived/drawn {legs}) {r['faults'] or ''}",
                          flush=True)  # fmt: skip
                health = client.get("/health").json().get("host")
            finally:
                for p in load:
                    with contextlib.suppress(Exception):
                        if os.getpgid(p.pid) == p.pid:  # the suite loop's group: its pytest too
                            os.killpg(p.pid, signal.SIGTERM)
                    with contextlib.suppress(Exception):
                        p.terminate()
                        p.wait(10)
                subprocess.run(["pkill", "-f", "stress-ng"], check=False)
    firsts = sorted(x for r in results for x in r["first_data_s"] if x == x)
    by_session = [r for r in results if any(v[1] == "session" for v in r["faults"])]
    by_host = [r for r in results if any(v[1] == "host" for v in r["faults"])]
    physics = [r for r in results if any(v[1] == "physics" for v in r["faults"])]
    done = sum(r["status"] == "completed" for r in results)
    print(f"\n{done} of {len(results)} sessions completed")
    print(f"stops the witness gives the session: {len(by_session)}; the host: {len(by_host)}; "
          f"other faults: {len(physics)}")  # fmt: skip
    if firsts:
        print(f"first live data: median {firsts[len(firsts) // 2]:.2f} s, max {firsts[-1]:.2f} s "
              f"(floor {floor['first_data_s'][0]:.2f} s; target 2 s)")  # fmt: skip
    missing = sum(1 for r in results for x in r["first_data_s"] if x != x)
    if missing:
        print(f"pages that never drew live data: {missing}")
    print(f"/health host: {health}")
    ok = not by_session and firsts and firsts[-1] <= 2.0 and not missing
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
