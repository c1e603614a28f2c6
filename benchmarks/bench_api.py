"""API throughput and latency against a floor measured in the same run, same server.

    python benchmarks/bench_api.py [--db sqlite|postgresql] [--seconds 8] [--connections 32]
                                   [--no-session]

One real uvicorn server on loopback (its own process) serves the ExoClinic app plus a bare
route ``GET /bare/patients``: the floor. It returns the same 50 rows from the same database
through the same code (`patients.patient_page_json`: read session, one statement, pydantic
validation and JSON of the page) on the same worker threads, minus everything that is auth:
no token, no care-team filter, no audit row. The run checks that both bodies are identical.
The load generator (this process) is a raw asyncio HTTP/1.1 client on N keep-alive
connections (uvloop when installed): ~0.05 ms of CPU per request, printed next to the
server's CPU per request (from /proc) so that it is visibly not what saturates a 2-core host.
It alternates floor and ``GET /api/v1/patients?limit=50`` (bearer JWT, care-team filter, an
audit row committed before the answer). Targets: authenticated ≥ 50 % of the floor's
throughput, p99 ≤ 50 ms at 32 connections (closed loop: 32 requests always in flight, so by
Little's law p99 ≥ 32 / throughput).

With the session part (default): a 1 kHz passive session (simulated device, product loop in
the runner's worker process) runs in the same server while the authenticated load runs; its
p99 tick lateness is printed next to the same session run without load (target ≤ 1 ms).
The worker's scheduling follows ``EXO_REALTIME`` (auto: SCHED_FIFO where allowed; off).
A session the watchdog stops (``missed_ticks``) prints the host witness's figure for the stall
(backend/services/host_witness.py): how long the whole machine was paused meanwhile — on this
VM the rare 25–95 ms stalls are the hypervisor's, seen by the witness as well.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import secrets
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path
from typing import Any

from starlette.requests import Request  # module level: FastAPI resolves the floor's annotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SECRET = "bench-secret-" + "z" * 40
N_PATIENTS = 50


# ----------------------------------------------------------------------------- server side
def serve(url: str, port: int, data_dir: str) -> None:
    """The server process: the product app plus the bare floor route."""
    import uvicorn
    from starlette.responses import Response

    from backend.api.deps import run_read
    from backend.api.principal import Principal
    from backend.api.routes.patients import patient_page_json
    from backend.config import Settings
    from backend.main import create_app

    app = create_app(
        Settings(database_url=url, secret_key=SECRET, data_dir=Path(data_dir), start_runner=True)
    )
    everyone = Principal(id=0, username="floor", role="admin")  # sees every patient

    @app.get("/bare/patients")
    async def bare_patients(request: Request) -> Response:
        # The same query, rows, validation and JSON as the product route, on the same
        # threadpool; no token, no access filter, no audit row.
        body, _ = await run_read(
            request, patient_page_json, app.state.db, everyone, sort="last_name", limit=N_PATIENTS
        )
        return Response(content=body, media_type="application/json")

    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", access_log=False)


# ----------------------------------------------------------------------------- set-up
def seed(url: str) -> dict[str, Any]:
    from backend.db import crud
    from backend.db.engine import Database
    from backend.db.migrate import upgrade
    from backend.schemas.patients import PatientCreate
    from backend.security import create_access_token

    database = Database(url)
    upgrade(database.engine)
    with database.session() as db:
        ther = crud.create_user(
            db,
            username=f"bench-{secrets.token_hex(3)}",
            password="bench-password",
            role="therapist",
        )
        for i in range(N_PATIENTS):
            body = PatientCreate(
                mrn=f"B-{ther.id}-{i:03d}",
                first_name=f"First{i}",
                last_name=f"Last{i:03d}",
                birth_date=date(1950 + i % 40, 1 + i % 12, 1 + i % 28),
                sex=("female", "male")[i % 2],
                height_m=1.5 + 0.01 * i,
                mass_kg=50 + i,
                affected_side=("left", "right", "none")[i % 3],
                diagnosis="stroke",
            )
            crud.create_patient(db, user=ther, data=body.model_dump())
        pid = crud.search_patients(db, user=ther, limit=1)[0][0].id
        token = create_access_token(
            user_id=ther.id, role="therapist", secret=SECRET, expire_minutes=60
        )[0]
    database.dispose()
    return {"token": token, "patient_id": pid}


def pg_database() -> tuple[str, str]:
    from sqlalchemy import create_engine, text

    name = f"exo_bench_{secrets.token_hex(4)}"
    admin = create_engine(
        "postgresql+psycopg://postgres@127.0.0.1:5432/postgres", isolation_level="AUTOCOMMIT"
    )
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    return f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}", name


def pg_drop(name: str) -> None:
    from sqlalchemy import create_engine, text

    admin = create_engine(
        "postgresql+psycopg://postgres@127.0.0.1:5432/postgres", isolation_level="AUTOCOMMIT"
    )
    with admin.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


# ----------------------------------------------------------------------------- load
def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (all its threads), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _one_connection(
    host: str,
    port: int,
    request: bytes,
    deadline: float,
    lat: list[float],
    statuses: dict[int, int],
    interval_s: float = 0.0,
    offset_s: float = 0.0,
) -> int:
    """One keep-alive connection: send, read the whole response, repeat. Closed loop when
    ``interval_s`` is 0; else one request every ``interval_s`` on a fixed schedule, latency
    counted from the scheduled send (a late answer delays the next send and is charged for
    it: no coordinated omission)."""
    reader, writer = await asyncio.open_connection(host, port)
    errors = 0
    next_send = time.perf_counter() + offset_s
    try:
        while time.perf_counter() < deadline:
            t0 = time.perf_counter()
            if interval_s > 0:
                if next_send > t0:
                    await asyncio.sleep(next_send - t0)
                t0, next_send = next_send, next_send + interval_s
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            status = int(head[9:12])
            length = 0
            for line in head.split(b"\r\n")[1:]:
                if line[:15].lower() == b"content-length:":
                    length = int(line[15:])
                    break
            await reader.readexactly(length)
            dt = time.perf_counter() - t0
            statuses[status] = statuses.get(status, 0) + 1
            if status == 200:
                lat.append(dt)
            else:
                errors += 1
    finally:
        writer.close()
    return errors


async def _load(
    host: str,
    port: int,
    path: str,
    headers: dict[str, str],
    seconds: float,
    conns: int,
    rate: float = 0.0,
) -> dict[str, Any]:
    head = f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\n" + "".join(
        f"{k}: {v}\r\n" for k, v in headers.items()
    )
    request = (head + "\r\n").encode()
    lat: list[float] = []
    statuses: dict[int, int] = {}
    deadline = time.perf_counter() + seconds
    t_start = time.perf_counter()
    interval = conns / rate if rate > 0 else 0.0
    results = await asyncio.gather(
        *(
            _one_connection(
                host, port, request, deadline, lat, statuses, interval, i * interval / conns
            )
            for i in range(conns)
        ),
        return_exceptions=True,
    )
    elapsed = time.perf_counter() - t_start
    errors = sum(r if isinstance(r, int) else 1 for r in results)
    lat.sort()

    def pct(q: float) -> float:
        return lat[min(len(lat) - 1, int(q * len(lat)))] * 1e3 if lat else float("nan")

    return {
        "rps": len(lat) / elapsed,
        "p50_ms": pct(0.50),
        "p99_ms": pct(0.99),
        "max_ms": lat[-1] * 1e3 if lat else float("nan"),
        "errors": float(errors),
        "n": float(len(lat)),
        "statuses": statuses,
    }


def load(
    base: str,
    path: str,
    headers: dict[str, str],
    seconds: float,
    conns: int,
    server_pid: int | None = None,
    rate: float = 0.0,
) -> dict[str, Any]:
    """``conns`` keep-alive connections for ``seconds``, closed loop (or ``rate`` requests/s
    offered in all, on a fixed schedule); latency per response.

    A raw asyncio HTTP/1.1 client (uvloop when installed), a pre-encoded request and a
    Content-Length read: ~0.1 ms of client CPU per request, so on a 2-core host the
    generator is not what saturates (its CPU per request is printed next to the server's).
    """
    try:
        import uvloop

        runner: Any = uvloop.run
    except ImportError:
        runner = asyncio.run
    host, _, port = base.removeprefix("http://").partition(":")
    c0 = time.process_time()
    s0 = _cpu_s(server_pid) if server_pid else 0.0
    out: dict[str, Any] = runner(_load(host, int(port), path, headers, seconds, conns, rate))
    n = max(out["n"] + out["errors"], 1.0)
    out["client_cpu_ms_per_req"] = (time.process_time() - c0) / n * 1e3
    if server_pid:
        out["server_cpu_ms_per_req"] = (_cpu_s(server_pid) - s0) / n * 1e3
    return out


#: The session's setting (``--session-setting``): the treadmill at full-7dof's walking default,
#: or the legs free (paper 002's setting, the normative Free gait).
SESSION_PARAMETERS = {
    "treadmill": {"speed": "VerySlow", "belt_adapted": True},
    "suspended": {"speed": "Free", "scenario": "suspended"},
}
SESSION_SETTING = "treadmill"


def session_lateness(
    base: str, token: str, patient_id: int, seconds: float, during: Any = None
) -> dict[str, Any]:
    """Run a 1 kHz passive session for ``seconds`` (optionally while ``during()`` runs)."""
    import httpx

    h = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=base, headers=h, timeout=60) as c:
        sid = c.post(
            "/api/v1/sessions",
            json={"patient_id": patient_id, "device": "full-7dof", "mode": "passive",
                  "trajectory": "gait", "duration_s": seconds, "parameters": SESSION_PARAMETERS[SESSION_SETTING]},
        ).json()["id"]  # fmt: skip
        started = c.post(f"/api/v1/sessions/{sid}/start")
        assert started.status_code == 200, f"start: {started.status_code} {started.text}"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # wait for the worker's first ticks
            live = c.get(f"/api/v1/sessions/{sid}").json().get("live") or {}
            if live.get("t_s", 0) > 0.2:
                break
            time.sleep(0.1)
        result = during() if during is not None else None
        row: dict[str, Any] = {"summary": {}, "status": "?", "events": []}
        deadline = time.monotonic() + seconds + 120
        while time.monotonic() < deadline:
            row = c.get(f"/api/v1/sessions/{sid}").json()
            # PostgreSQL reads each statement of a request at READ COMMITTED: the events may
            # show "finished" before the row's status does; wait for both
            done = any(e["kind"] == "finished" for e in row["events"])
            if done and row["status"] not in ("running", "paused"):
                break
            time.sleep(0.2)
        faults = [e["data"].get("code") for e in row["events"] if e["kind"] == "fault"]
        # a missed-ticks stop names the host witness's verdict: did the whole computer pause?
        host_pauses = [
            e["data"].get("host_pause_ms")
            for e in row["events"]
            if e["kind"] == "fault" and e["data"].get("code") == "missed_ticks"
        ]
        return {
            "summary": row["summary"],
            "status": row["status"],
            "faults": faults,
            "host_pause_ms": host_pauses,
            "load": result,
        }


def _print_session(label: str, res: dict[str, Any]) -> None:
    s = res["summary"]
    print(f"1 kHz session, {label}: p99 tick lateness {s.get('lateness_p99_ms', float('nan')):.3f} ms, "
          f"max {s.get('lateness_max_ms', float('nan')):.3f} ms, ticks {s.get('ticks')}, "
          f"status {res['status']}, faults {res['faults']}"
          + (f"; host witness over the stall: machine paused {res['host_pause_ms']} ms" if res.get("host_pause_ms") else ""),
          flush=True)  # fmt: skip


# ----------------------------------------------------------------------------- main
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--db", choices=("sqlite", "postgresql"), default="sqlite")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--connections", type=int, default=32)
    ap.add_argument("--no-session", action="store_true")
    ap.add_argument("--session-setting", choices=tuple(SESSION_PARAMETERS), default="treadmill")
    ap.add_argument("--serve", nargs=3, metavar=("URL", "PORT", "DATA_DIR"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    global SESSION_SETTING
    SESSION_SETTING = args.session_setting
    if args.serve:
        serve(args.serve[0], int(args.serve[1]), args.serve[2])
        return 0

    tmp = Path(tempfile.mkdtemp(prefix="exo-bench-"))
    pg_name = None
    if args.db == "postgresql":
        url, pg_name = pg_database()
    else:
        url = f"sqlite:///{tmp / 'bench.db'}"
    seeded = seed(url)
    from tests.backend.live_server import free_port

    port = free_port()
    base = f"http://127.0.0.1:{port}"
    env = {k: v for k, v in os.environ.items() if k != "EXO_RUNNER_LOOP"}
    env["PYTHONPATH"] = str(ROOT)
    server = subprocess.Popen(
        [sys.executable, __file__, "--serve", url, str(port), str(tmp / "data")], env=env, cwd=ROOT
    )
    try:
        import httpx

        for _ in range(600):
            try:
                if httpx.get(f"{base}/api/v1/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        auth = {"Authorization": f"Bearer {seeded['token']}"}
        authed_page = httpx.get(f"{base}/api/v1/patients?limit=50", headers=auth).json()
        floor_page = httpx.get(f"{base}/bare/patients").json()
        # The floor serves exactly what the product route serves (minus auth and audit).
        assert authed_page["total"] == N_PATIENTS and floor_page == authed_page
        conns, secs = args.connections, args.seconds
        load(base, "/bare/patients", {}, 1.5, conns)  # warm-up
        load(base, "/api/v1/patients?limit=50", auth, 1.5, conns)
        floors, auths = [], []
        for _ in range(2):  # interleaved: machine drift hits both alike
            floors.append(load(base, "/bare/patients", {}, secs / 2, conns, server.pid))
            auths.append(load(base, "/api/v1/patients?limit=50", auth, secs / 2, conns, server.pid))

        def merge(runs: list[dict[str, Any]]) -> dict[str, float]:
            def mean(key: str) -> float:
                return float(sum(r[key] for r in runs) / len(runs))

            return {
                "rps": mean("rps"),
                "p50_ms": max(r["p50_ms"] for r in runs),
                "p99_ms": max(r["p99_ms"] for r in runs),
                "errors": sum(r["errors"] for r in runs),
                "server_cpu_ms": mean("server_cpu_ms_per_req"),
                "client_cpu_ms": mean("client_cpu_ms_per_req"),
            }

        floor, authd = merge(floors), merge(auths)
        ratio = authd["rps"] / floor["rps"]
        out: dict[str, Any] = {"db": args.db, "connections": conns, "floor": floor, "auth": authd,
                               "ratio": ratio}  # fmt: skip
        print(f"db={args.db} connections={conns} cores={os.cpu_count()} "
              f"load_avg={os.getloadavg()[0]:.1f} EXO_REALTIME={os.environ.get('EXO_REALTIME', 'auto')}")  # fmt: skip
        print(f"floor  GET /bare/patients        {floor['rps']:8.1f} req/s  p50 {floor['p50_ms']:6.1f} ms  p99 {floor['p99_ms']:6.1f} ms  errors {floor['errors']:.0f}  cpu/req server {floor['server_cpu_ms']:.2f} ms client {floor['client_cpu_ms']:.2f} ms")  # fmt: skip
        print(f"auth   GET /api/v1/patients (50) {authd['rps']:8.1f} req/s  p50 {authd['p50_ms']:6.1f} ms  p99 {authd['p99_ms']:6.1f} ms  errors {authd['errors']:.0f}  cpu/req server {authd['server_cpu_ms']:.2f} ms client {authd['client_cpu_ms']:.2f} ms")  # fmt: skip
        print(f"auth/floor throughput {100 * ratio:.0f} %  (target >= 50 %);  auth p99 {authd['p99_ms']:.1f} ms (target <= 50 ms)")  # fmt: skip
        # Below saturation: the same 32 connections offered half the measured capacity.
        rate = 0.5 * authd["rps"]
        offered = load(base, "/api/v1/patients?limit=50", auth, secs / 2, conns, server.pid, rate)
        out["auth_offered_half"] = offered
        print(f"auth   at {rate:.0f} req/s offered over {conns} conns: {offered['rps']:.1f} req/s  p50 {offered['p50_ms']:.1f} ms  p99 {offered['p99_ms']:.1f} ms  (latency from the scheduled send)")  # fmt: skip

        if not args.no_session:
            quiet = session_lateness(base, seeded["token"], seeded["patient_id"], secs + 4)
            _print_session("no load ", quiet)
            loaded = session_lateness(
                base, seeded["token"], seeded["patient_id"], secs + 4,
                during=lambda: load(base, "/api/v1/patients?limit=50", auth, secs, conns, server.pid),
            )  # fmt: skip
            _print_session("API load", loaded)
            lr = loaded["load"]
            print(f"   (API during the session: {lr['rps']:.1f} req/s, p99 {lr['p99_ms']:.1f} ms; target: session p99 lateness <= 1 ms)")  # fmt: skip
            out["session_quiet"], out["session_loaded"] = quiet, loaded
        (tmp / "result.json").write_text(json.dumps(out, default=str, indent=1))
        print(f"result: {tmp / 'result.json'}")
    finally:
        server.terminate()
        server.wait(30)
        if pg_name:
            pg_drop(pg_name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
