"""The telemetry WebSocket and the 3D view's proxy: authentication is refused before any data
flows, frames decode to what the runner published, a stalled browser does not hold up the
others, a reconnect resumes from the newest sample, and the viewer is reachable only with the
cookie the authenticated dashboard call sets."""

from __future__ import annotations

import asyncio
import collections
import json
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from backend.api.routes.viewer import VIEWER_COOKIE, make_viewer_token
from backend.services.streaming import StreamHub, decode_frame, encode_frame, pump
from tests.backend.conftest import TEST_SECRET, Api, ApiFactory, _seeded, patient_body
from therapy.device import TAXEL_NAMES

JOINTS = ("hip_flexion", "knee_flexion", "ankle_dorsiflexion")


def channels() -> tuple[str, ...]:
    cols = ["t_s"]
    for prefix in ("q_rad", "q_ref_rad", "tau_device_nm"):
        cols += [f"{prefix}.{s}_{j}" for s in ("left", "right") for j in JOINTS]
    for s in ("left", "right"):
        cols += [f"plantar_n.{s}.{t}" for t in TAXEL_NAMES]
        cols += [f"grf_n.{s}", f"cop_m.{s}.x", f"cop_m.{s}.y"]
    return (*cols, "harness_n", "guidance_pct")


class Batch:
    def __init__(self, wall_s: np.ndarray, values: np.ndarray) -> None:
        self.wall_s = wall_s
        self.values = values


class FakeSubscription:
    """Like the runner's: bounded, drop-oldest, thread-safe."""

    def __init__(self, chans: tuple[str, ...], max_queue: int, owner: FakeRunner) -> None:
        self.channels = chans
        self._q: collections.deque[Batch] = collections.deque(maxlen=max_queue)
        self._cond = threading.Condition()
        self._ended = False
        self._owner = owner

    def push(self, batch: Batch) -> None:
        with self._cond:
            self._q.append(batch)
            self._cond.notify_all()

    def end(self) -> None:
        with self._cond:
            self._ended = True
            self._cond.notify_all()

    def get(self, timeout_s: float | None = None) -> Batch | None:
        with self._cond:
            if not self._q and not self._ended:
                self._cond.wait(timeout_s)
            return self._q.popleft() if self._q else None

    @property
    def closed(self) -> bool:
        with self._cond:
            return self._ended and not self._q

    def close(self) -> None:
        self.end()
        with self._owner.lock:
            if self in self._owner.subs:
                self._owner.subs.remove(self)


class FakeRunner:
    """The runner seam with a publisher the test drives (no worker process)."""

    def __init__(self) -> None:
        self.live: set[int] = set()
        self.subs: list[FakeSubscription] = []
        self.lock = threading.Lock()
        self.tick = 0

    def start(self, spec: Any, sink: Any) -> None:
        self.live.add(int(spec["session_id"]))

    def subscribe(self, session_id: int, *, max_queue: int = 64) -> FakeSubscription:
        if session_id not in self.live:
            raise KeyError(session_id)
        sub = FakeSubscription(channels(), max_queue, self)
        with self.lock:
            self.subs.append(sub)
        return sub

    def live_status(self, session_id: int) -> dict[str, Any] | None:
        if session_id not in self.live:
            return None
        return {"status": "running", "mode": "passive", "fault": "", "guidance_pct": 100.0}

    def publish(self, rows: int = 2) -> Batch:
        n = len(channels())
        values = np.empty((rows, n), dtype=np.float32)
        for r in range(rows):
            self.tick += 1
            values[r] = np.arange(n, dtype=np.float32) * 0.01 + self.tick
            values[r, 0] = self.tick * 0.01  # t_s
        batch = Batch(time.time() + np.zeros(rows), values)
        with self.lock:
            subs = list(self.subs)
        for s in subs:
            s.push(batch)
        return batch

    def end_all(self) -> None:
        with self.lock:
            subs = list(self.subs)
        for s in subs:
            s.end()
        self.live.clear()

    def shutdown(self) -> None:
        self.end_all()


@pytest.fixture(scope="module")
def db_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """SQLite only: streaming and the proxy do not touch the database beyond the auth checks,
    which the records suite runs on both databases."""
    yield from _seeded(f"sqlite:///{tmp_path_factory.mktemp('stream-db') / 'exo.db'}")


@pytest.fixture
def live(make_api: ApiFactory) -> Iterator[tuple[Api, FakeRunner, int]]:
    """An app whose runner is a FakeRunner, with one running session of ther1's patient."""
    runner = FakeRunner()
    api = make_api(start_runner=True, runner_factory=lambda _: runner)
    pid = api.post("/api/v1/patients", "ther1", json=patient_body()).json()["id"]
    sid = api.post(
        "/api/v1/sessions",
        "ther1",
        json={
            "patient_id": pid,
            "device": "treadmill-3dof",
            "mode": "passive",
            "trajectory": "gait",
            "duration_s": 60,
            # the device's default gait (a passive Free normative gait is refused)
            "parameters": {"speed": "VerySlow", "belt_adapted": True},
        },
    ).json()["id"]
    r = api.post(f"/api/v1/sessions/{sid}/start", "ther1")
    assert r.status_code == 200, r.text
    yield api, runner, sid
    runner.end_all()


def _refused_code(client: TestClient, url: str, first: str | None = None) -> int:
    with pytest.raises(WebSocketDisconnect) as info, client.websocket_connect(url) as ws:
        if first is not None:
            ws.send_text(first)
        ws.receive_text()  # must not get the header
    return int(info.value.code)


def test_encode_decode_frame_roundtrip() -> None:
    wall = np.array([1.7e9 + 0.123456, 1.7e9 + 0.133456])
    values = np.arange(10, dtype=np.float32).reshape(2, 5) / 3
    seq, w, v = decode_frame(encode_frame(7, wall, values))
    assert seq == 7
    np.testing.assert_array_equal(w, wall)  # float64: sub-microsecond wall clock survives
    np.testing.assert_array_equal(v, values)
    with pytest.raises(ValueError, match="rows"):
        encode_frame(1, wall, values[:1])


def test_stream_refuses_without_valid_token_before_any_data(
    live: tuple[Api, FakeRunner, int],
) -> None:
    api, _, sid = live
    url = f"/api/v1/sessions/{sid}/stream"
    assert _refused_code(api.client, url, first="{}") == 4401  # no token
    assert _refused_code(api.client, url + "?token=not-a-jwt") == 4401
    assert _refused_code(api.client, url, first=json.dumps({"token": "x" * 10})) == 4401
    # A valid token of a therapist outside the patient's care team: as if it did not exist.
    assert _refused_code(api.client, url + f"?token={api.tokens['ther2']}") == 4404
    assert (
        _refused_code(api.client, f"/api/v1/sessions/999/stream?token={api.tokens['ther1']}")
        == 4404
    )


def test_stream_refuses_a_session_that_is_not_live(live: tuple[Api, FakeRunner, int]) -> None:
    api, runner, sid = live
    runner.live.discard(sid)
    url = f"/api/v1/sessions/{sid}/stream?token={api.tokens['ther1']}"
    assert _refused_code(api.client, url) == 4410


def test_a_stream_opened_before_start_waits_and_carries_the_session_once_it_runs(
    make_api: ApiFactory,
) -> None:
    """The live page is often open before Start: its stream stays open while the session is
    scheduled and gets the header and the first frame as soon as the session runs (no
    reconnect); a session that is over is refused (4410)."""
    runner = FakeRunner()
    api = make_api(start_runner=True, runner_factory=lambda _: runner)
    pid = api.post("/api/v1/patients", "ther1", json=patient_body()).json()["id"]
    body = {"patient_id": pid, "device": "treadmill-3dof", "mode": "passive",
            "trajectory": "gait", "duration_s": 60,
            "parameters": {"speed": "VerySlow", "belt_adapted": True}}  # fmt: skip
    sid = api.post("/api/v1/sessions", "ther1", json=body).json()["id"]
    with api.client.websocket_connect(f"/api/v1/sessions/{sid}/stream") as ws:
        ws.send_text(json.dumps({"token": api.tokens["ther1"]}))
        time.sleep(1.5)  # scheduled: it waits (a refusal would close it here)
        assert api.post(f"/api/v1/sessions/{sid}/start", "ther1").status_code == 200
        header = json.loads(ws.receive_text())
        assert header["type"] == "header"
        sent = runner.publish(rows=2)
        while (msg := ws.receive()).get("bytes") is None:
            pass
        np.testing.assert_array_equal(decode_frame(msg["bytes"])[2], sent.values)
    runner.end_all()  # the session ends as the runner reports it
    api.app.state.session_sink.on_finished(sid, "completed", None, {"ticks": 0})
    url = f"/api/v1/sessions/{sid}/stream?token={api.tokens['ther1']}"
    assert _refused_code(api.client, url) == 4410


def test_stream_header_then_frames_equal_to_what_the_runner_published(
    live: tuple[Api, FakeRunner, int],
) -> None:
    api, runner, sid = live
    with api.client.websocket_connect(f"/api/v1/sessions/{sid}/stream") as ws:
        ws.send_text(json.dumps({"token": api.tokens["ther1"]}))  # browsers: first message
        header = json.loads(ws.receive_text())
        assert header["type"] == "header" and tuple(header["channels"]) == channels()
        sent = [runner.publish(rows=2) for _ in range(5)]
        got: list[tuple[int, np.ndarray, np.ndarray]] = []
        while len(got) < 5:
            msg = ws.receive()
            if msg.get("bytes") is not None:
                got.append(decode_frame(msg["bytes"]))
            else:
                assert json.loads(msg["text"])["type"] == "status"
        seqs = [g[0] for g in got]
        assert seqs == sorted(seqs) and len(set(seqs)) == 5
        for batch, (_, wall, values) in zip(sent, got, strict=True):
            np.testing.assert_array_equal(wall, batch.wall_s)
            np.testing.assert_array_equal(values, batch.values)
        # ≥ 50 Hz to the charts: every published row arrives (no decimation at this rate).
        assert sum(v.shape[0] for _, _, v in got) == 10


def test_stream_reconnect_resumes_from_the_newest_sample(
    live: tuple[Api, FakeRunner, int],
) -> None:
    api, runner, sid = live
    url = f"/api/v1/sessions/{sid}/stream?token={api.tokens['ther1']}"

    def first_frame(ws: Any) -> tuple[int, np.ndarray]:
        while True:
            msg = ws.receive()
            if msg.get("bytes") is not None:
                seq, _, values = decode_frame(msg["bytes"])
                return seq, values

    with api.client.websocket_connect(url) as ws:
        assert json.loads(ws.receive_text())["type"] == "header"
        runner.publish()
        seq1, v1 = first_frame(ws)
    wait_until(lambda: not runner.subs, "the feed to drop its subscription")
    missed = [runner.publish() for _ in range(20)]  # while nobody is connected: not queued
    with api.client.websocket_connect(url) as ws:
        assert json.loads(ws.receive_text())["type"] == "header"
        wait_until(lambda: bool(runner.subs), "the new subscription")
        newest = runner.publish()
        _, v2 = first_frame(ws)
    np.testing.assert_array_equal(v2, newest.values)
    assert v2[0, 0] > missed[-1].values[-1, 0] > v1[0, 0]


def test_stream_end_is_announced_and_closes_cleanly(live: tuple[Api, FakeRunner, int]) -> None:
    api, runner, sid = live
    with api.client.websocket_connect(
        f"/api/v1/sessions/{sid}/stream?token={api.tokens['ther1']}"
    ) as ws:
        assert json.loads(ws.receive_text())["type"] == "header"
        wait_until(lambda: bool(runner.subs), "the subscription")
        runner.end_all()
        kinds = []
        with pytest.raises(WebSocketDisconnect) as info:
            while True:
                msg = ws.receive()
                if msg["type"] == "websocket.close":
                    raise WebSocketDisconnect(msg.get("code", 1000))
                if msg.get("text"):
                    kinds.append(json.loads(msg["text"])["type"])
        assert "end" in kinds and info.value.code == 1000


def wait_until(predicate: Any, what: str, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_stalled_client_drops_its_oldest_frames_and_never_slows_the_others() -> None:
    """Two clients on one feed: one never reads (a frozen tab), one reads. Every batch reaches
    the reader, in order; the stalled one keeps only its newest ``client_queue_frames``; the
    feed consumed the runner's subscription as fast as it was published."""
    runner = FakeRunner()
    runner.live.add(1)
    n_batches, queue_frames = 200, 4

    async def scenario() -> tuple[list[int], Any, float]:
        hub = StreamHub(runner, asyncio.get_running_loop(), client_queue_frames=queue_frames)
        stalled, _ = await hub.connect(1)
        reader, _ = await hub.connect(1)
        received: list[int] = []

        async def send_bytes(b: bytes) -> None:
            received.append(decode_frame(b)[0])

        async def send_text(_: str) -> None:
            return None

        task = asyncio.create_task(pump(reader, send_bytes, send_text))
        t0 = time.perf_counter()
        for _ in range(n_batches):
            runner.publish()
            await asyncio.sleep(0.001)  # ~1 kHz publishing, much faster than the runner's 50 Hz
        publish_s = time.perf_counter() - t0
        for _ in range(500):
            if len(received) >= n_batches:
                break
            await asyncio.sleep(0.01)
        reader.end()
        await task
        hub.close()
        return received, stalled, publish_s

    received, stalled, _ = asyncio.run(scenario())
    assert received == list(range(1, n_batches + 1))  # nothing lost, in order, for the reader
    queued = stalled._queue
    assert len(queued) <= queue_frames
    assert stalled.dropped >= n_batches - queue_frames - 1  # drop-oldest
    newest = [decode_frame(m)[0] for m in queued if isinstance(m, bytes)]
    assert newest == sorted(newest) and newest[-1] == n_batches  # it kept the newest
    assert all(not s._q for s in runner.subs)  # the feed kept up with the subscription


# -- the 3D view's proxy ---------------------------------------------------------------------
def test_viewer_refuses_without_the_cookie(live: tuple[Api, FakeRunner, int]) -> None:
    api, _, sid = live
    base = f"/api/v1/sessions/{sid}/viewer"
    assert api.client.post(base).status_code == 401  # no bearer
    assert api.client.get(base + "/").status_code == 401  # no cookie
    forged = make_viewer_token(user_id=1, session_id=sid, secret="not-the-secret" * 4, ttl_s=60)
    assert (
        api.client.get(base + "/", headers={"Cookie": f"{VIEWER_COOKIE}={forged}"}).status_code
        == 401
    )
    other = make_viewer_token(user_id=1, session_id=sid + 1, secret=TEST_SECRET, ttl_s=60)
    assert (
        api.client.get(base + "/", headers={"Cookie": f"{VIEWER_COOKIE}={other}"}).status_code
        == 401
    )
    expired = make_viewer_token(user_id=1, session_id=sid, secret=TEST_SECRET, ttl_s=-5)
    assert (
        api.client.get(base + "/", headers={"Cookie": f"{VIEWER_COOKIE}={expired}"}).status_code
        == 401
    )
    # A bearer token is not a viewer cookie.
    assert (
        api.client.get(
            base + "/", headers={"Cookie": VIEWER_COOKIE + "=" + api.tokens["ther1"]}
        ).status_code
        == 401
    )
    with pytest.raises(WebSocketDisconnect) as info, api.client.websocket_connect(base):
        pass
    assert info.value.code == 4401
    # Object-level: another therapist cannot open it.
    assert api.post(base, "ther2").status_code == 404


def test_viewer_through_the_authenticated_proxy(live: tuple[Api, FakeRunner, int]) -> None:
    api, runner, sid = live
    base = f"/api/v1/sessions/{sid}/viewer"
    r = api.post(base, "ther1")
    assert r.status_code == 200, r.text
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and f"Path={base}" in cookie and "samesite=strict" in cookie.lower()
    viewer = api.app.state.viewer_manager.get(sid)
    assert viewer is not None
    assert viewer.server.get_host() == "127.0.0.1"  # never open on the network
    page = api.client.get(base + "/")
    assert page.status_code == 200 and '<div id="root">' in page.text
    # The WebSocket goes through too (viser's own protocol), and the scene arrives.
    import viser

    with api.client.websocket_connect(base, subprotocols=[f"viser-v{viser.__version__}"]) as ws:
        assert isinstance(ws.receive_bytes(), bytes)
    # Telemetry poses the scene: the render thread sees the newest row.
    for _ in range(5):
        runner.publish()
    wait_until(lambda: viewer.frames_rendered >= 1, "a rendered frame")
    api.app.state.viewer_manager.close()


# -- server shutdown ---------------------------------------------------------------------------
def test_server_shutdown_ends_streams_and_closes_viewers(make_settings: Any) -> None:
    """Stopping the real server (uvicorn, the app's lifespan) with a browser stream and a 3D view
    open: the stream is closed, the feed and viewer threads stop and unsubscribe from the runner,
    the viser server's port is closed — all before the runner itself is shut down."""
    import socket

    import httpx
    import uvicorn
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from backend.main import create_app
    from tests.backend.conftest import token_for, user_ids

    runner = FakeRunner()
    at_shutdown: list[int] = []
    runner.shutdown = lambda: at_shutdown.append(len(runner.subs))  # type: ignore[method-assign]
    app = create_app(
        make_settings(start_runner=True),
        runner_factory=lambda _: runner,  # type: ignore[arg-type,return-value]
    )
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, name="test-uvicorn", daemon=True)
    thread.start()
    try:
        wait_until(lambda: server.started, "uvicorn to start", timeout_s=20.0)
        token = token_for(user_ids(app)["ther1"])
        http = httpx.Client(
            base_url=f"http://127.0.0.1:{port}/api/v1",
            headers={"Authorization": f"Bearer {token}"},
            timeout=10.0,
        )
        pid = http.post("/patients", json=patient_body()).json()["id"]
        sid = http.post(
            "/sessions",
            json={
                "patient_id": pid,
                "device": "treadmill-3dof",
                "mode": "passive",
                "trajectory": "gait",
                "duration_s": 60,
                # the device's default gait (a passive Free normative gait is refused)
                "parameters": {"speed": "VerySlow", "belt_adapted": True},
            },
        ).json()["id"]
        assert http.post(f"/sessions/{sid}/start").status_code == 200
        assert http.post(f"/sessions/{sid}/viewer").status_code == 200
        manager = app.state.viewer_manager
        viewer_port = manager.get(sid).port
        ws = connect(f"ws://127.0.0.1:{port}/api/v1/sessions/{sid}/stream?token={token}")
        assert json.loads(ws.recv(timeout=5))["type"] == "header"
        runner.publish()
        while not isinstance(ws.recv(timeout=5), bytes):
            pass
        hub = app.state.stream_hub
        assert hub.threads_alive() and manager.threads_alive()
        assert len(runner.subs) == 2  # the browser's feed and the 3D view's

        server.should_exit = True  # Ctrl-C / SIGTERM: uvicorn's graceful shutdown
        thread.join(20.0)
        assert not thread.is_alive(), "the server did not shut down"
        with pytest.raises(ConnectionClosed):
            while True:
                ws.recv(timeout=5)
        assert hub.threads_alive() == []
        assert manager.threads_alive() == []
        assert at_shutdown == [0], "the dashboard still held subscriptions at runner shutdown"
        with pytest.raises(OSError), socket.create_connection(("127.0.0.1", viewer_port), 1.0):
            pass
        with pytest.raises(KeyError):  # and nothing new starts
            hub._open_feed(sid)
        http.close()
    finally:
        runner.end_all()
        server.should_exit = True
        thread.join(20.0)


def test_dashboard_index_inlines_its_stylesheet(make_api: ApiFactory) -> None:
    """The first paint needs one request: ``/`` carries styles.css inline (the file itself is
    still served, and the inlined text is the file's)."""
    from backend.api.routes.dashboard import ROOT, STYLESHEET_LINK

    api = make_api()
    page = api.client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    css = (ROOT / "styles.css").read_text(encoding="utf-8")
    assert STYLESHEET_LINK in (ROOT / "index.html").read_text(encoding="utf-8")
    assert STYLESHEET_LINK not in page.text
    assert f"<style>\n{css}</style>" in page.text
    assert '<script type="module" src="/static/js/app.js">' in page.text
    assert api.client.get("/static/styles.css").text == css
