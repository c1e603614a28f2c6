"""Live parameter changes (the dashboard's guidance slider) on a running session, on SQLite and
PostgreSQL, against a real server: never refused because the session row changed meanwhile
(status, summary, version: the runner's and other control updates); ``If-Match`` with the
session's ``parameters_etag`` still refuses the second of two edits made on the same view."""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import httpx
from sqlalchemy import update

from backend.db.models import TherapySession
from backend.main import create_app
from tests.backend.conftest import SettingsFactory, patient_body, token_for, user_ids
from tests.backend.live_server import live_server

V1 = "/api/v1"


class SlowRunner:
    """The runner seam: ``set_parameters`` takes ``delay_s`` (a loaded worker replying late)
    and meanwhile, like the runner's own updates of the session, bumps the session row."""

    def __init__(self, delay_s: float = 0.15) -> None:
        self.delay_s = delay_s
        self.live: set[int] = set()
        self.applied: list[tuple[int, dict[str, Any]]] = []
        self.lock = threading.Lock()
        self.app: Any = None
        self.bump_row = True

    def start(self, spec: Any, sink: Any) -> None:
        self.live.add(int(spec["session_id"]))

    def set_parameters(self, session_id: int, parameters: Mapping[str, Any]) -> None:
        if session_id not in self.live:
            raise KeyError(session_id)
        if self.bump_row:  # the row changes while the change is in flight (not its parameters)
            with self.app.state.db.session() as db:
                db.execute(
                    update(TherapySession)
                    .where(TherapySession.id == session_id)
                    .values(
                        summary={"live_t_s": time.monotonic()}, version=TherapySession.version + 1
                    )
                )
        time.sleep(self.delay_s)
        with self.lock:
            self.applied.append((session_id, dict(parameters)))

    def pause(self, session_id: int) -> None: ...

    def resume(self, session_id: int) -> None: ...

    def stop(self, session_id: int) -> None:
        self.live.discard(session_id)

    def estop(self, session_id: int) -> None: ...

    def live_status(self, session_id: int) -> dict[str, Any] | None:
        return {"status": "running"} if session_id in self.live else None

    def shutdown(self) -> None:
        self.live.clear()


@contextmanager
def running_session(
    make_settings: SettingsFactory, runner: SlowRunner
) -> Iterator[tuple[httpx.Client, str, int]]:
    app = create_app(make_settings(start_runner=True), runner_factory=lambda s: runner)  # type: ignore[arg-type,return-value]
    runner.app = app
    auth = {"Authorization": f"Bearer {token_for(user_ids(app)['ther1'])}"}
    with live_server(app) as base, httpx.Client(base_url=base, headers=auth, timeout=60) as c:
        pid = c.post(f"{V1}/patients", json=patient_body()).json()["id"]
        sid = c.post(
            f"{V1}/sessions",
            json={"patient_id": pid, "device": "treadmill-3dof", "mode": "active-assist",
                  "trajectory": "gait", "duration_s": 600},
        ).json()["id"]  # fmt: skip
        r = c.post(f"{V1}/sessions/{sid}/start")
        assert r.status_code == 200, r.text
        yield c, base, sid


def _parallel(n: int, work: Any) -> list[Any]:
    results: list[Any] = [None] * n
    errors: list[BaseException] = []
    barrier = threading.Barrier(n)

    def run(i: int) -> None:
        try:
            barrier.wait()
            results[i] = work(i)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    return results


def test_a_live_change_succeeds_while_the_row_is_updated(make_settings: SettingsFactory) -> None:
    runner = SlowRunner()
    with running_session(make_settings, runner) as (c, _, sid):
        before = c.get(f"{V1}/sessions/{sid}").json()
        r = c.patch(f"{V1}/sessions/{sid}/parameters", json={"parameters": {"guidance_pct": 40}})
        assert r.status_code == 200, r.text  # never 412 "record changed while you edited it"
        after = c.get(f"{V1}/sessions/{sid}").json()
        assert after["parameters"]["guidance_pct"] == 40
        assert after["version"] > before["version"] + 1  # the runner's bump and this change
        assert "live_t_s" in after["summary"]  # the other update is kept, too
        assert runner.applied == [(sid, {"guidance_pct": 40})]
        assert r.headers["ETag"] == after["parameters_etag"] != before["parameters_etag"]
        kinds = [e["kind"] for e in after["events"]]
        assert kinds.count("parameter_change") == 1


def test_concurrent_live_changes_all_apply_in_one_order(make_settings: SettingsFactory) -> None:
    """Two sliders (and a slider sent twice) at once while the runner updates the row: every
    change is applied, no key is lost, and the record ends where the runner ends."""
    runner = SlowRunner(delay_s=0.05)
    with running_session(make_settings, runner) as (c, base, sid):
        auth = dict(c.headers)

        def change(i: int) -> int:
            key = ("guidance_pct", "speed", "resistance")[i % 3]
            value = 10 + i
            with httpx.Client(base_url=base, headers=auth, timeout=60) as client:
                r = client.patch(
                    f"{V1}/sessions/{sid}/parameters", json={"parameters": {key: value}}
                )
            assert r.status_code == 200, r.text
            return r.status_code

        _parallel(6, change)
        record = c.get(f"{V1}/sessions/{sid}").json()["parameters"]
        final: dict[str, Any] = {}
        for _, params in runner.applied:
            final.update(params)
        assert len(runner.applied) == 6
        assert {k: record[k] for k in final} == final  # same order in the runner and the record


def test_two_edits_on_the_same_stale_view_give_one_412(make_settings: SettingsFactory) -> None:
    runner = SlowRunner()
    with running_session(make_settings, runner) as (c, base, sid):
        tag = c.get(f"{V1}/sessions/{sid}").json()["parameters_etag"]
        # The status and the row's version changing does not make the view stale.
        assert c.post(f"{V1}/sessions/{sid}/pause").status_code == 200
        assert c.post(f"{V1}/sessions/{sid}/resume").status_code == 200
        assert c.get(f"{V1}/sessions/{sid}").json()["parameters_etag"] == tag
        auth = dict(c.headers)
        statuses: Counter[int] = Counter()

        def edit(i: int) -> int:
            with httpx.Client(base_url=base, headers=auth, timeout=60) as client:
                r = client.patch(
                    f"{V1}/sessions/{sid}/parameters",
                    json={"parameters": {"guidance_pct": 30 + 20 * i}},
                    headers={"If-Match": tag},
                )
            statuses[r.status_code] += 1
            return r.status_code

        codes = _parallel(2, edit)
        assert sorted(codes) == [200, 412], statuses
        winner = 30 + 20 * codes.index(200)
        assert c.get(f"{V1}/sessions/{sid}").json()["parameters"]["guidance_pct"] == winner
        assert [p for _, p in runner.applied] == [{"guidance_pct": winner}]  # the loser never ran
        # Sequentially too: the stale tag is refused, the current one accepted.
        stale = c.patch(
            f"{V1}/sessions/{sid}/parameters",
            json={"parameters": {"guidance_pct": 5}},
            headers={"If-Match": tag},
        )
        assert stale.status_code == 412, stale.text
        now = c.get(f"{V1}/sessions/{sid}").json()["parameters_etag"]
        ok = c.patch(
            f"{V1}/sessions/{sid}/parameters",
            json={"parameters": {"guidance_pct": 5}},
            headers={"If-Match": now},
        )
        assert ok.status_code == 200, ok.text
