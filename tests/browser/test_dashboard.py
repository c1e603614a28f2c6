"""The dashboard in real Chromium against the real server (uvicorn on loopback, temp SQLite,
simulated device): log in, create a patient, start a passive session, watch the 3D view and
the charts update, move the guidance slider, survive a dropped stream, e-stop with the
keyboard, open the report and download a CSV. Screenshots go to test-artifacts/."""

from __future__ import annotations

import csv
import io
import json
import os
import re
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.browser.server import PASSWORD, USERNAME, LiveServer

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"
DEVICE = "treadmill-3dof"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(tmp_path_factory.mktemp("exo-browser")) as srv:
        yield srv


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    # Missing Chromium is a failure, never a skip: CI installs it (.ci/run).
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: install Debian's chromium (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


def shot(page: object, name: str, *, full_page: bool = True) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(  # type: ignore[attr-defined]
        path=str(ARTIFACTS / f"{name}.png"), full_page=full_page, timeout=60_000
    )


@pytest.fixture
def client(server: LiveServer) -> Iterator[httpx.Client]:
    """The API as the same therapist (to check what the browser did)."""
    with httpx.Client(
        base_url=f"{server.url}/api/v1",
        headers={"Authorization": f"Bearer {server.token()}"},
        timeout=10.0,
    ) as c:
        yield c


def _choices_loaded(page: object) -> None:
    """The new-session form has what the chosen device offers the patient (its Start button
    is enabled then; the first answer for a body is computed, seconds on a loaded machine)."""
    page.wait_for_function(  # type: ignore[attr-defined]
        "() => { const b = document.querySelector('#new-session button[type=submit]');"
        " return b && !b.disabled; }",
        timeout=180_000,
    )


def wait_for(predicate: object, timeout_s: float, what: str) -> object:
    deadline = time.monotonic() + timeout_s
    last: object = None
    while time.monotonic() < deadline:
        last = predicate()  # type: ignore[operator]
        if last:
            return last
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what} (last: {last!r})")


def test_clinician_flow(
    server: LiveServer, browser: object, client: httpx.Client, tmp_path: Path
) -> None:
    context = browser.new_context(  # type: ignore[attr-defined]
        viewport={"width": 1400, "height": 1000}, accept_downloads=True
    )
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))

    # -- log in --------------------------------------------------------------------------
    page.goto(server.url + "/")
    page.get_by_label("Username").fill(USERNAME)
    page.get_by_label("Password").fill("wrong-password")
    page.get_by_role("button", name="Log in").click()
    page.get_by_text("Wrong username or password.").wait_for()
    shot(page, "01-login")
    page.get_by_label("Password").fill(PASSWORD)
    page.get_by_role("button", name="Log in").click()
    page.get_by_role("heading", name="Patients", exact=True).wait_for()

    # -- create a patient (client-side validation first) ---------------------------------
    page.get_by_text("New patient").click()
    page.get_by_label("MRN").fill("BRW-001")
    page.get_by_label("First name").fill("Grace")
    page.get_by_label("Last name").fill("Hopper")
    page.get_by_label("Birth date").fill("1956-12-09")
    page.get_by_label("Height (m)").fill("7")  # invalid: refused before sending
    page.get_by_label("Mass (kg)").fill("62")
    page.get_by_label("Affected side").select_option("left")
    page.get_by_role("button", name="Create patient").click()
    page.get_by_text("Height must be more than 0.5 m and at most 2.5 m.").wait_for()
    assert client.get("/patients").json()["total"] == 0
    page.get_by_label("Height (m)").fill("1.68")
    page.get_by_role("button", name="Create patient").click()
    page.get_by_role("heading", name="Hopper, Grace").wait_for()
    patients = client.get("/patients", params={"q": "Hopper"}).json()
    assert patients["total"] == 1
    patient_id = patients["items"][0]["id"]
    page.goto(server.url + "/#/patients")
    page.get_by_label("Search patients").fill("Hopp")
    page.get_by_role("link", name="Hopper, Grace").wait_for()
    shot(page, "02-patients")
    page.get_by_role("link", name="Hopper, Grace").click()
    page.get_by_role("heading", name="New session").wait_for()
    shot(page, "03-patient")

    # -- new session: validated, then a passive gait session -----------------------------
    page.get_by_label("Device").select_option(DEVICE)
    _choices_loaded(page)
    page.get_by_label("Mode").select_option("passive")
    page.get_by_label("Trajectory").select_option("gait")
    page.get_by_label("Duration (s)").fill("2")
    page.get_by_role("button", name="Start session").click()
    page.get_by_text("Duration must be a whole number of seconds, 5–7200.").wait_for()
    assert client.get("/sessions", params={"patient_id": patient_id}).json()["total"] == 0
    # Short enough that the report is there soon after the e-stop even if the stop ramp waits
    # for the session's end; long enough for the whole live part on a slow machine.
    page.get_by_label("Duration (s)").fill("45")
    page.get_by_role("button", name="Start session").click()
    page.wait_for_url("**/#/sessions/*/live")
    session_id = int(page.url.split("/sessions/")[1].split("/")[0])
    assert client.get(f"/sessions/{session_id}").json()["status"] in ("running", "paused")

    # -- the 3D view (viser through the authenticated proxy) and the live charts ---------
    frame = page.frame_locator("#viewer-frame")
    frame.locator("canvas").first.wait_for(state="visible", timeout=40_000)
    assert page.locator("#estop").is_visible()
    wait_for(lambda: page.evaluate("window.exoLive.frames") >= 20, 30, "telemetry frames")
    shot(page, "04-live", full_page=False)
    # Charts below the fold take frames but are not redrawn (CPU for the loop's host)...
    below = page.evaluate(
        "document.querySelector('#live-charts .chart').getBoundingClientRect().top"
        " > window.innerHeight"
    )
    if below:
        assert page.evaluate("window.exoLive.draws") == 0
    # ...until the therapist scrolls to them: then they draw the history they kept.
    page.evaluate("document.getElementById('live-charts').scrollIntoView()")
    wait_for(lambda: page.evaluate("window.exoLive.draws") >= 3, 30, "the live charts to draw")
    shot(page, "04b-live-charts", full_page=False)
    # The rest runs without the 3D view: on a CPU-only machine it costs the most (the toggle
    # unloads it; it is a control the therapist has too).
    page.get_by_role("button", name="Hide 3D view").click()
    assert page.locator("#viewer-frame").is_hidden()
    draws_1 = page.evaluate("window.exoLive.draws")
    wall_1 = page.evaluate("window.exoLive.lastWallS")
    try:
        wait_for(
            lambda: page.evaluate("window.exoLive.draws") >= draws_1 + 5,
            30,
            "the live charts to keep updating",
        )
    except AssertionError as exc:
        stats = page.evaluate("({...window.exoLive, latencyMs: window.exoLive.latencyMs.length})")
        status = client.get(f"/sessions/{session_id}").json()["status"]
        raise AssertionError(f"{exc}; page: {stats}; session {status}") from None
    assert page.evaluate("window.exoLive.lastWallS") > wall_1, "no newer sample was drawn"
    assert page.locator("#live-charts .uplot").count() >= 4

    # -- a dropped stream reconnects and resumes from the newest sample ------------------
    frames_before = page.evaluate("window.exoLive.frames")
    page.evaluate("window.exoStream.drop()")
    wait_for(lambda: page.evaluate("window.exoLive.reconnects") >= 1, 10, "a reconnect")
    wait_for(
        lambda: page.evaluate("window.exoLive.frames") > frames_before + 20,
        15,
        "frames after the reconnect",
    )

    # -- e-stop with the keyboard shortcut (Esc) → the session is estopped in the API ----
    page.locator("body").press("Escape")
    wait_for(
        lambda: client.get(f"/sessions/{session_id}").json()["status"] == "estopped",
        10,
        "status estopped",
    )
    events = client.get(f"/sessions/{session_id}").json()["events"]
    first_fault = next(
        (e for e in events if e["kind"] in ("fault", "device_fault", "estop_applied")), None
    )
    if first_fault is not None and (first_fault["data"] or {}).get("code") == "missed_ticks":
        # the watchdog had already stopped the session for a host stall (browser + server +
        # loop on 2 cores): the banner must name that cause instead
        page.locator("#fault-banner").get_by_text("Missed ticks").wait_for()
    else:
        page.locator("#fault-banner").get_by_text("Emergency stop").wait_for()
    shot(page, "05-estopped")

    # -- report and CSV export -----------------------------------------------------------
    page.locator("#report-link").click()
    page.get_by_role("heading", name="Summary").wait_for(timeout=60_000)
    shot(page, "06-report")
    with page.expect_download(timeout=30_000) as dl:
        page.get_by_role("button", name="Download CSV").click()
    path = tmp_path / "session.csv"
    dl.value.save_as(path)
    rows = list(csv.reader(io.StringIO(path.read_text())))
    header = rows[0]
    assert "t_s" in header and any(c.startswith("q_rad.") for c in header)
    assert len(rows) > 100
    # The patient's page now charts progress across the finished session(s).
    page.get_by_role("link", name="Back to patient").click()
    page.get_by_role("heading", name="Progress across sessions").wait_for()
    page.locator("#progress-charts .uplot").first.wait_for(timeout=20_000)
    page.get_by_role("link", name="Report").first.wait_for()
    shot(page, "07-patient-progress")

    # -- the token is about to expire: refreshed silently; if that fails, the password is
    # asked for in place and the page stays -----------------------------------------------
    old_token = page.evaluate("sessionStorage.getItem('exoclinic.token')")
    page.evaluate("sessionStorage.setItem('exoclinic.token.exp', String(Date.now() + 90000))")
    wait_for(
        lambda: page.evaluate("sessionStorage.getItem('exoclinic.token')") != old_token,
        15,
        "a refreshed token",
    )
    assert page.locator("#relogin").count() == 0
    page.route("**/api/v1/auth/refresh", lambda route: route.fulfill(status=503, body="{}"))
    old_token = page.evaluate("sessionStorage.getItem('exoclinic.token')")
    page.evaluate("sessionStorage.setItem('exoclinic.token.exp', String(Date.now() + 60000))")
    page.get_by_role("heading", name="Your login expires soon").wait_for(timeout=15_000)
    page.locator("#relogin").get_by_label("Password").fill(PASSWORD)
    page.get_by_role("button", name="Stay logged in").click()
    page.locator("#relogin").wait_for(state="detached")
    assert page.evaluate("sessionStorage.getItem('exoclinic.token')") != old_token
    assert page.get_by_role("heading", name="Progress across sessions").is_visible()
    assert not errors, f"page errors: {errors}"
    context.close()


@pytest.mark.parametrize("mode", ["active-assist", "passive"])
def test_guidance_slider_reaches_the_running_loop(
    server: LiveServer, browser: object, client: httpx.Client, mode: str
) -> None:
    """Moving the guidance slider of a live session (keyboard) changes the loop's parameters:
    the API reports the new value and records the change. In a passive session, guidance
    below 100 % switches it to active-assist (Lokomat's practice)."""
    pid = client.post(
        "/patients",
        json={
            "mrn": f"BRW-{mode}",
            "first_name": "Alan",
            "last_name": "Turing",
            "birth_date": "1952-06-23",
            "sex": "male",
            "height_m": 1.78,
            "mass_kg": 70,
            "affected_side": "right",
        },
    ).json()["id"]
    session_id = client.post(
        "/sessions",
        json={
            "patient_id": pid,
            "device": DEVICE,
            "mode": mode,
            "trajectory": "gait",
            "duration_s": 25,
            # the device's default gait (a passive Free normative gait is refused)
            "parameters": {"speed": "VerySlow", "belt_adapted": True},
        },
    ).json()["id"]
    assert client.post(f"/sessions/{session_id}/start").status_code == 200
    context = browser.new_context(viewport={"width": 1400, "height": 1000})  # type: ignore[attr-defined]
    page = context.new_page()
    try:
        page.goto(server.url + "/")
        page.evaluate(
            "([t]) => { sessionStorage.setItem('exoclinic.token', t);"
            " sessionStorage.setItem('exoclinic.hide3d', '1'); }",
            [server.token()],
        )
        page.goto(f"{server.url}/#/sessions/{session_id}/live")
        page.locator("#live-charts .chart").first.scroll_into_view_if_needed(timeout=30_000)
        wait_for(lambda: page.evaluate("window.exoLive.draws") >= 3, 30, "the live charts to draw")
        slider = page.get_by_label("Guidance")
        slider.focus()
        for _ in range(4):
            slider.press("ArrowLeft")  # 100 → 80 %, step 5
        state = page.locator("#slider-guidance_pct-state")
        # On a loaded host the presses may come further apart than the 250 ms debounce: then
        # 95 or 85 % is sent (and applied) first. What counts is that 80 % ends up applied.
        try:
            wait_for(lambda: slider.get_attribute("data-applied") == "80", 20, "80 % applied")
        except AssertionError as exc:
            raise AssertionError(f"{exc}; slider state: {state.inner_text()!r}") from None
        assert state.inner_text().startswith("applied"), state.inner_text()
        row = client.get(f"/sessions/{session_id}").json()
        assert row["parameters"]["guidance_pct"] == 80
        if mode == "passive":  # guidance < 100 % is assist-as-needed
            assert row["parameters"]["mode"] == "active-assist"

            def loop_switched() -> bool:
                evs = client.get(f"/sessions/{session_id}/events").json()
                return any(
                    e["kind"] == "mode_change"
                    and (e.get("data") or {}).get("mode") == "active-assist"
                    for e in evs
                )

            # The loop itself switched (crossfaded) to active-assist and recorded it.
            wait_for(loop_switched, 10, "the loop's mode change event")
        events = client.get(f"/sessions/{session_id}/events").json()
        assert any(e["kind"] == "parameter_change" for e in events)

        shot(page, f"08-guidance-{mode}")
    finally:
        client.post(f"/sessions/{session_id}/stop")  # the server's shutdown need not wait
        context.close()


def test_setting_suspended_runs_hiprot_passive_gait(
    server: LiveServer, browser: object, client: httpx.Client
) -> None:
    """The new-session form offers what the device runs for this patient: hiprot-4dof's passive
    gait is not offered on the loaded treadmill, and the form says why in plain words with
    what to choose instead (the legs free); with Setting = suspended it is offered, starts and
    runs without an e-stop."""
    pid = client.post(
        "/patients",
        json={
            "mrn": "BRW-SUSP", "first_name": "Ada", "last_name": "Lovelace",
            "birth_date": "1955-12-10", "sex": "female", "height_m": 1.65, "mass_kg": 60,
            "affected_side": "right",
        },
    ).json()["id"]  # fmt: skip
    choices = client.get(
        f"/patients/{pid}/session-choices", params={"device": "hiprot-4dof"}, timeout=120
    )
    assert choices.status_code == 200, choices.text
    offered = choices.json()["offered"]
    context = browser.new_context(viewport={"width": 1400, "height": 1000})  # type: ignore[attr-defined]
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    session_id = None
    try:
        page.goto(server.url + "/")
        page.evaluate(
            "([t]) => { sessionStorage.setItem('exoclinic.token', t);"
            " sessionStorage.setItem('exoclinic.hide3d', '1'); }",
            [server.token()],
        )
        page.goto(f"{server.url}/#/patients/{pid}")
        page.get_by_role("heading", name="New session").wait_for()
        page.get_by_label("Device").select_option("hiprot-4dof")
        _choices_loaded(page)
        setting = page.get_by_label("Setting")
        values = "os => os.map(o => o.value)"
        page.wait_for_function(
            "() => [...document.querySelectorAll('#f-mode option')].length < 5"
            " || document.querySelector('details.withheld:not([hidden])')"
        )
        assert setting.input_value() == "treadmill"  # the default
        assert sorted(setting.locator("option").evaluate_all(values)) == sorted(
            {c["scenario"] for c in offered}
        )
        page.get_by_label("Trajectory").select_option("gait")
        modes = page.get_by_label("Mode").locator("option").evaluate_all(values)
        assert "passive" not in modes and "active" in modes, modes
        withheld = page.locator("details.withheld")
        withheld.locator("summary").click()
        withheld.get_by_text(
            "check the device with the legs free (setting Suspended)"
        ).first.wait_for()
        setting.select_option("suspended")
        page.get_by_label("Trajectory").select_option("gait")
        page.get_by_label("Mode").select_option("passive")
        page.get_by_label("Duration (s)").fill("6")
        page.get_by_role("button", name="Start session").click()
        page.wait_for_url("**/#/sessions/*/live")
        session_id = int(page.url.split("/sessions/")[1].split("/")[0])
        row = client.get(f"/sessions/{session_id}").json()
        assert row["parameters"].get("scenario") == "suspended", row["parameters"]

        def ran() -> dict | None:  # type: ignore[type-arg]
            r = client.get(f"/sessions/{session_id}").json()
            done = r["status"] != "running" or (r["live"] or {}).get("t_s", 0) >= 3.0
            return r if done else None

        row = wait_for(ran, 90, "3 s of the session")  # type: ignore[assignment]
        faults = [e for e in row["events"] if e["kind"] in ("fault", "device_fault")]
        if faults and {(f["data"] or {}).get("code") for f in faults} <= {"missed_ticks"}:
            # the watchdog stopped it because this host (browser + server + loop on 2 cores)
            # stalled, recorded as it must be; physics is deterministic: the same plan again,
            # without the browser's load, tells a stall from a plan that faults
            client.post(f"/sessions/{session_id}/stop")
            again = client.post(
                "/sessions",
                json={
                    "patient_id": pid,
                    "device": "hiprot-4dof",
                    "mode": "passive",
                    "trajectory": "gait",
                    "duration_s": 6,
                    "parameters": row["parameters"],
                },
            ).json()["id"]
            assert client.post(f"/sessions/{again}/start").status_code == 200
            session_id = again
            row = wait_for(ran, 90, "3 s of the second session")  # type: ignore[assignment]
        assert row["status"] in ("running", "completed"), row
        assert (row["live"] or {}).get("mode") not in ("estop", "stopping"), row["live"]
        assert not any(e["kind"] == "fault" for e in row["events"]), row["events"]
        shot(page, "09-suspended-hiprot", full_page=False)
        assert not errors, errors
    finally:
        if session_id is not None:
            client.post(f"/sessions/{session_id}/stop")
        context.close()


# -- a therapist's walk-through: report context, units, form limits, refusals ------------


def _patient(client: httpx.Client, mrn: str) -> int:
    r = client.post(
        "/patients",
        json={
            "mrn": mrn, "first_name": "Edsger", "last_name": "Dijkstra",
            "birth_date": "1930-05-11", "sex": "male", "height_m": 1.80, "mass_kg": 75,
            "affected_side": "left",
        },
    )  # fmt: skip
    r.raise_for_status()
    return int(r.json()["id"])


def _scheduled_session(client: httpx.Client, patient_id: int) -> int:
    """A full-7dof session that is never started (no simulation): the page is fed by a
    routed stream or a routed session row."""
    r = client.post(
        "/sessions",
        json={
            "patient_id": patient_id, "device": "full-7dof", "mode": "passive",
            "trajectory": "gait", "duration_s": 30,
            # full-7dof's walking default (its normative gait on the treadmill is refused)
            "parameters": {"speed": "VerySlow", "belt_adapted": True, "scenario": "treadmill"},
        },
    )  # fmt: skip
    r.raise_for_status()
    return int(r.json()["id"])


def _logged_in_page(server: LiveServer, browser: object) -> tuple[object, object, list[str]]:
    context = browser.new_context(viewport={"width": 1400, "height": 1000})  # type: ignore[attr-defined]
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(server.url + "/")
    page.evaluate(
        "([t]) => { sessionStorage.setItem('exoclinic.token', t);"
        " sessionStorage.setItem('exoclinic.hide3d', '1'); }",
        [server.token()],
    )
    return context, page, errors


STREAM_CHANNELS = [
    "t_s",
    "q_rad.left_knee_flexion",
    "q_ref_rad.left_knee_flexion",
    "q_rad.left_knee_displacement",  # prismatic: metres under the q_rad name
    "q_ref_rad.left_knee_displacement",
    "tau_device_nm.left_knee_flexion",
    "tau_device_nm.left_knee_displacement",  # a passive joint: no drive
    "grf_n.left",
    "grf_n.right",
    "cop_m.left.x",
    "cop_m.left.y",
    "cop_m.right.x",
    "cop_m.right.y",
]


def _frame(seq: int, rows: list[list[float]], t0_wall_s: float) -> bytes:
    """One binary frame as backend/services/streaming.py encodes it."""
    cols = len(rows[0])
    wall = [t0_wall_s + 0.001 * r for r in range(len(rows))]
    flat = [v for row in rows for v in row]
    return (
        struct.pack("<IHH", seq, len(rows), cols)
        + struct.pack(f"<{len(rows)}d", *wall)
        + struct.pack(f"<{len(flat)}f", *flat)
    )


def test_live_charts_show_each_joint_in_its_unit_and_no_cop_for_an_unloaded_foot(
    server: LiveServer, browser: object, client: httpx.Client
) -> None:
    """full-7dof's knee_displacement is prismatic (metres): charted in mm as a position, not in
    degrees; a passive joint has no device-torque line; a foot without load has no centre of
    pressure (the stream sends 0 m), so the CoP chart has a gap there, not a jump to 0."""
    session_id = _scheduled_session(client, _patient(client, "BRW-UNITS"))
    rows = []
    for r in range(10):
        loaded = r % 4 < 2  # the left foot is loaded in rows 0, 1, 4, 5, 8, 9
        rows.append(
            [
                0.001 * r,  # t_s
                0.5, 0.6,  # knee flexion q, q_ref (rad)
                0.004, 0.005,  # knee displacement q, q_ref (m)
                10.0, 0.0,  # device torque: knee flexion, knee displacement
                300.0 if loaded else 0.0, 300.0,  # grf left, right (N)
                0.12 if loaded else 0.0, 0.01 if loaded else 0.0,  # left CoP x, y (m)
                0.10, 0.02,  # right CoP x, y (m)
            ]
        )  # fmt: skip

    def on_stream(ws: object) -> None:
        def on_message(message: object) -> None:  # the first message is the token
            ws.send(
                json.dumps(
                    {"type": "header", "session_id": session_id, "channels": STREAM_CHANNELS}
                )
            )  # type: ignore[attr-defined]
            ws.send(_frame(1, rows, time.time()))  # type: ignore[attr-defined]

        ws.on_message(on_message)  # type: ignore[attr-defined]

    context, page, errors = _logged_in_page(server, browser)
    try:
        page.route_web_socket(re.compile(r".*/sessions/\d+/stream$"), on_stream)  # type: ignore[attr-defined]
        page.goto(f"{server.url}/#/sessions/{session_id}/live")  # type: ignore[attr-defined]
        page.locator("#live-charts").scroll_into_view_if_needed(timeout=30_000)  # type: ignore[attr-defined]
        charts = wait_for(
            lambda: (c := page.evaluate("window.exoCharts()")) and c[0]["ys"][0] and c,  # type: ignore[attr-defined]
            20,
            "the routed frame in the charts",
        )
        by_title = {c["title"]: c for c in charts}  # type: ignore[union-attr]
        assert "Knee displacement: position vs reference (mm)" in by_title, list(by_title)
        disp = by_title["Knee displacement: position vs reference (mm)"]
        assert disp["labels"] == ["left", "left ref"]
        assert disp["ys"][0][-1] == pytest.approx(4.0, abs=1e-4)  # 0.004 m
        assert disp["ys"][1][-1] == pytest.approx(5.0, abs=1e-4)
        flex = by_title["Knee flexion: angle vs reference (°)"]
        assert flex["ys"][0][-1] == pytest.approx(28.648, abs=1e-2)  # 0.5 rad
        torque = by_title["Device torque, left leg (N·m)"]
        assert torque["labels"] == ["Knee flexion"]
        cop = by_title["Centre of pressure (cm)"]
        left_ap = cop["ys"][cop["labels"].index("left AP")]
        assert None in left_ap, left_ap  # unloaded samples: gaps
        assert [v for v in left_ap if v is not None] == pytest.approx(
            [12.0] * (len(left_ap) - left_ap.count(None)), abs=1e-4
        )
        right_ap = cop["ys"][cop["labels"].index("right AP")]
        assert None not in right_ap and right_ap[-1] == pytest.approx(10.0, abs=1e-4)
        # a reference's legend marker is dashed like its line, the measured one solid
        markers = page.evaluate(  # type: ignore[attr-defined]
            "[...document.querySelectorAll('#live-charts .u-legend .u-series')]"
            ".map(s => [s.innerText.trim(), s.querySelector('.u-marker')?.style.borderStyle])"
        )
        assert ["left ref", "dashed"] in markers and ["left", "solid"] in markers, markers
        # the tables' number format: a tiny negative is "0.0", not "-0.0"
        fmts = page.evaluate(  # type: ignore[attr-defined]
            "import('/static/js/dom.js').then(m => [m.fmt(-0.01, 1), m.fmt(-0.06, 1), m.fmt(2, 2)])"
        )
        assert fmts == ["0.0", "-0.1", "2.00"], fmts
        shot(page, "10-live-units", full_page=False)
        assert not errors, errors
    finally:
        context.close()


@pytest.mark.parametrize(
    ("first_code", "banner"),
    [
        (
            "missed_ticks",
            "Fault: Missed ticks (tick 21.9 ms late; the computer itself stalled for 21 ms"
            " (the host witness was held up too): not this session's doing) — the device"
            " stopped itself",
        ),
        ("estop", "Emergency stop: the actuators are off."),
    ],
)
def test_estopped_session_names_what_stopped_it(
    server: LiveServer, browser: object, client: httpx.Client, first_code: str, banner: str
) -> None:
    """A session that a fault ended in an e-stop says so (the fault and its message), not
    "Emergency stop" as if the therapist had pressed it; a therapist's e-stop followed by a
    fault is still shown as the e-stop. The session row is routed (no simulation)."""
    session_id = _scheduled_session(client, _patient(client, f"BRW-STOP-{first_code}"))
    # (the missed-ticks message as the runner writes it when the host witness saw the pause)
    host = "the computer itself stalled for 21 ms (the host witness was held up too)"
    messages = {
        "missed_ticks": f"tick 21.9 ms late; {host}: not this session's doing",
        "estop": "emergency stop requested",
    }
    later = "estop" if first_code != "estop" else "missed_ticks"
    events = [
        {"id": 1, "kind": "start", "t_s": None, "data": {}},
        {"id": 2, "kind": "fault", "t_s": 12.5, "data": {"code": first_code, "message": messages[first_code]}},
        {"id": 3, "kind": "fault", "t_s": 12.7, "data": {"code": later, "message": messages[later]}},
        {"id": 4, "kind": "finished", "t_s": None, "data": {"status": "estopped"}},
    ]  # fmt: skip

    def estopped_row(route: object) -> None:
        real = route.fetch()  # type: ignore[attr-defined]
        row = real.json()
        row.update(status="estopped", live=None, events=events)
        route.fulfill(response=real, json=row)  # type: ignore[attr-defined]

    context, page, errors = _logged_in_page(server, browser)
    try:
        page.route(re.compile(rf".*/api/v1/sessions/{session_id}$"), estopped_row)  # type: ignore[attr-defined]
        page.goto(f"{server.url}/#/sessions/{session_id}/live")  # type: ignore[attr-defined]
        page.locator("#fault-banner").get_by_text(banner).wait_for(timeout=20_000)  # type: ignore[attr-defined]
        assert page.locator("#report-link").is_visible()  # type: ignore[attr-defined]
        if first_code != "estop":
            assert "Emergency stop:" not in page.locator("#fault-banner").inner_text()  # type: ignore[attr-defined]
        # E-STOP on an ended session: the server's 409 does not read as a failed e-stop.
        page.locator("#estop").click()  # type: ignore[attr-defined]
        page.locator("#toast").get_by_text(  # type: ignore[attr-defined]
            "The session had already ended (estopped): the actuators are off."
        ).wait_for(timeout=10_000)
        assert "Starting the 3D view" not in page.locator("#viewer-note").inner_text()  # type: ignore[attr-defined]
        assert page.locator("#viewer-frame").is_hidden()  # type: ignore[attr-defined]
        assert page.locator("#viewer-toggle").is_hidden()  # type: ignore[attr-defined]
        # The report names the patient and what stopped the session (its report routed too).
        page.route(  # type: ignore[attr-defined]
            re.compile(rf".*/api/v1/sessions/{session_id}/report$"),
            lambda route: route.fulfill(
                json={"session_id": session_id, "report": {"duration_s": 12.7}}
            ),
        )
        page.goto(f"{server.url}/#/sessions/{session_id}/report")  # type: ignore[attr-defined]
        page.get_by_role("heading", name="Summary").wait_for(timeout=20_000)  # type: ignore[attr-defined]
        summary = page.locator("#report-body dl").inner_text()  # type: ignore[attr-defined]
        assert "Dijkstra, Edsger" in summary, summary
        stopped_by = (
            f"Fault: Missed ticks (tick 21.9 ms late; {host}"
            if first_code != "estop"
            else "Emergency stop (E-STOP pressed)"
        )
        assert stopped_by in summary, summary
        shot(page, f"11-stopped-by-{first_code}", full_page=False)
        assert not errors, errors
    finally:
        context.close()


def test_report_gives_a_sliding_joint_in_mm_and_lists_the_tracking_warnings(
    server: LiveServer, browser: object, client: httpx.Client
) -> None:
    """The report page (its report routed): full-7dof's knee displacement in mm beside the
    angular joints in degrees, and the session's tracking warnings with joint, worst error,
    duration and time."""
    session_id = _scheduled_session(client, _patient(client, "BRW-REPORT-MM"))
    warning = {"joint": "left_knee_flexion", "t_s": 1.752, "t_end_s": 4.0, "duration_s": 2.248,
               "error_max_deg": 51.25, "t_max_s": 3.1, "threshold_deg": 15.0, "hold_s": 1.0,
               "rearm_s": 0.5}  # fmt: skip
    report = {
        "duration_s": 4.0,
        "summary": {"tracking_rms_deg": 12.0, "tracking_max_deg": 51.25, "tracking_warnings": 1},
        "joints": {
            "left_knee_flexion": {"rom_deg": 61.0, "q_min_deg": -0.5, "q_max_deg": 60.5,
                                  "tracking_rms_deg": 20.0, "tracking_max_deg": 51.25},
            "left_knee_displacement": {"rom_mm": 6.2, "q_min_mm": -0.1, "q_max_mm": 6.1,
                                       "tracking_rms_mm": None, "tracking_max_mm": None},
        },
        "strides": [],
        "tracking_warnings": [warning],
    }  # fmt: skip
    context, page, errors = _logged_in_page(server, browser)
    try:
        page.route(  # type: ignore[attr-defined]
            re.compile(rf".*/api/v1/sessions/{session_id}/report$"),
            lambda route: route.fulfill(json={"session_id": session_id, "report": report}),
        )
        page.goto(f"{server.url}/#/sessions/{session_id}/report")  # type: ignore[attr-defined]
        page.get_by_role("heading", name="Joints").wait_for(timeout=20_000)  # type: ignore[attr-defined]
        rows = page.evaluate(  # type: ignore[attr-defined]
            "[...document.querySelectorAll('#report-body table tbody tr')]"
            ".map(r => [...r.children].map(c => c.innerText.trim()))"
        )
        assert ["Left knee flexion", "°", "61.0", "-0.5", "60.5", "20.0", "51.3"] in rows, rows
        assert ["Left knee displacement", "mm", "6.2", "-0.1", "6.1", "–", "–"] in rows, rows
        summary = page.locator("#report-body dl").inner_text()  # type: ignore[attr-defined]
        assert "Tracking warnings" in summary, summary
        items = page.locator("#tracking-warnings li").all_inner_texts()  # type: ignore[attr-defined]
        assert items == [
            "Left knee flexion: 51.3° off its reference at worst, for 2.2 s from 1.8 s"
            " (warning above 15° for more than 1.0 s)"
        ], items
        shot(page, "12-report-units-and-warnings")
        assert not errors, errors
    finally:
        context.close()


def test_patient_form_bounds_match_the_server_and_its_errors_go_under_the_fields(
    server: LiveServer, browser: object, client: httpx.Client
) -> None:
    """10 kg is refused by the server (more than 10 kg): the form refuses it before sending; a
    server 422 (NUL byte in a name) is shown under that field, without pydantic's prefix."""
    context, page, errors = _logged_in_page(server, browser)
    try:
        page.goto(f"{server.url}/#/patients")  # type: ignore[attr-defined]
        page.get_by_text("New patient").click()  # type: ignore[attr-defined]
        page.get_by_label("MRN").fill("BRW-FORM")  # type: ignore[attr-defined]
        page.get_by_label("First name").fill("Bar\u0000bara")  # type: ignore[attr-defined]
        page.get_by_label("Last name").fill("Liskov")  # type: ignore[attr-defined]
        page.get_by_label("Birth date").fill("1939-11-07")  # type: ignore[attr-defined]
        page.get_by_label("Height (m)").fill("1.65")  # type: ignore[attr-defined]
        page.get_by_label("Mass (kg)").fill("10")  # type: ignore[attr-defined]
        page.get_by_role("button", name="Create patient").click()  # type: ignore[attr-defined]
        page.locator("#f-mass_kg-error").get_by_text("Mass must be more than 10 kg").wait_for()  # type: ignore[attr-defined]
        assert client.get("/patients", params={"q": "BRW-FORM"}).json()["total"] == 0
        page.get_by_label("Mass (kg)").fill("58")  # type: ignore[attr-defined]
        page.get_by_role("button", name="Create patient").click()  # type: ignore[attr-defined]
        err = page.locator("#f-first_name-error")  # type: ignore[attr-defined]
        err.get_by_text("must not contain NUL bytes").wait_for()
        assert not err.inner_text().startswith("Value error"), err.inner_text()
        assert page.get_by_label("First name").get_attribute("aria-invalid") == "true"  # type: ignore[attr-defined]
        assert client.get("/patients", params={"q": "BRW-FORM"}).json()["total"] == 0
        page.get_by_label("First name").fill("Barbara")  # type: ignore[attr-defined]
        page.get_by_role("button", name="Create patient").click()  # type: ignore[attr-defined]
        page.get_by_role("heading", name="Liskov, Barbara").wait_for()  # type: ignore[attr-defined]
        assert not errors, errors
    finally:
        context.close()


def test_the_session_clock_stops_while_paused(
    server: LiveServer, browser: object, client: httpx.Client
) -> None:
    """Pause holds the limb while the loop keeps ticking (the telemetry's t_s runs on), but
    the therapist's session clock shows therapy time: it stops, says "paused", and after
    Resume goes on from where it stopped instead of jumping by the pause."""
    pid = _patient(client, "BRW-clock")
    session_id = client.post(
        "/sessions",
        json={
            "patient_id": pid, "device": DEVICE, "mode": "passive", "trajectory": "gait",
            "duration_s": 30, "parameters": {"speed": "VerySlow", "belt_adapted": True},
        },
    ).json()["id"]  # fmt: skip
    assert client.post(f"/sessions/{session_id}/start").status_code == 200
    context, page, errors = _logged_in_page(server, browser)

    def clock() -> tuple[float, str]:
        text = page.locator("#session-clock").inner_text()
        m = re.match(r"t = ([0-9.]+) s", text)
        assert m, text
        return float(m.group(1)), text

    try:
        page.goto(f"{server.url}/#/sessions/{session_id}/live")
        wait_for(lambda: clock()[0] >= 1.0, 30, "the session clock to run")
        page.locator("#pause").click()
        wait_for(lambda: "paused" in clock()[1], 10, "the clock to say paused")
        frozen, _ = clock()
        time.sleep(2.0)
        still, text = clock()
        assert still == frozen, (frozen, text)
        # the loop did tick on: the live status' device time moved while the clock stood
        live = client.get(f"/sessions/{session_id}").json()["live"]
        assert live["status"] == "paused" and live["t_s"] >= frozen + 1.5, live
        # a page opened during the pause learns it from the session's pause event
        page.reload()
        wait_for(lambda: "paused" in clock()[1], 30, "the reloaded clock to say paused")
        reloaded, text = clock()
        assert abs(reloaded - frozen) < 0.5, (frozen, text)
        page.locator("#pause").click()  # Resume
        wait_for(lambda: "paused" not in clock()[1], 10, "the clock to run again")
        wait_for(lambda: clock()[0] > frozen + 0.3, 10, "the clock to advance after resume")
        after, text = clock()
        # it went on from the paused value; the 2 s pause is not in it
        assert after < frozen + 1.5, (frozen, after, text)
        shot(page, "12-clock-after-pause")
        assert not errors, errors
    finally:
        client.post(f"/sessions/{session_id}/stop")
        context.close()


def test_a_session_that_stops_itself_is_shown_stopped_at_once(
    server: LiveServer, browser: object, client: httpx.Client
) -> None:
    """A real session whose device makes itself safe (its plan's own e-stop at 4 s, as a fault
    would): the page's badge, controls, end note and charts ("device off") say so within a
    status period, while the loop still holds the legs (before the runner's ``finished``), and the clock stops."""
    pid = _patient(client, "BRW-SELFSTOP")
    r = client.post(
        "/sessions",
        json={
            "patient_id": pid, "device": DEVICE, "mode": "passive", "trajectory": "gait",
            "duration_s": 30,
            "parameters": {"scenario": "suspended", "speed": "Slow", "estop_at_s": 4.0},
        },
    )  # fmt: skip
    r.raise_for_status()
    sid = int(r.json()["id"])
    context, page, errors = _logged_in_page(server, browser)
    try:
        client.post(f"/sessions/{sid}/start").raise_for_status()
        page.goto(f"{server.url}/#/sessions/{sid}/live")  # type: ignore[attr-defined]
        page.locator("#session-status").get_by_text("estopped").wait_for(timeout=60_000)  # type: ignore[attr-defined]
        events = [e["kind"] for e in client.get(f"/sessions/{sid}").json()["events"]]
        assert "safety_stop" in events and "finished" not in events, events
        assert page.locator("#pause").is_disabled()  # type: ignore[attr-defined]
        assert page.locator("#stop").is_disabled()  # type: ignore[attr-defined]
        assert page.locator("#end-note").is_visible()  # type: ignore[attr-defined]
        assert "Emergency stop" in page.locator("#fault-banner").inner_text()  # type: ignore[attr-defined]
        note = page.locator("#live-charts .device-off-note")  # type: ignore[attr-defined]
        assert note.is_visible() and note.inner_text().startswith("Device off at t = "), note
        clock = page.locator("#session-clock").inner_text()  # type: ignore[attr-defined]
        time.sleep(1.0)  # the loop still holds the legs: the clock does not count on
        assert page.locator("#session-clock").inner_text() == clock  # type: ignore[attr-defined]
        shot(page, "12-stopped-itself", full_page=False)
        assert not errors, errors
    finally:
        context.close()


def test_a_live_page_opened_before_start_shows_the_session_once_it_runs(
    server: LiveServer, browser: object, client: httpx.Client
) -> None:
    """The live page of a scheduled session (opened before Start) keeps its stream open, and
    draws the session's data once it runs."""
    pid = _patient(client, "BRW-EARLY")
    r = client.post(
        "/sessions",
        json={"patient_id": pid, "device": DEVICE, "mode": "passive", "trajectory": "gait",
              "duration_s": 8, "parameters": {"scenario": "suspended", "speed": "Slow"}},
    )  # fmt: skip
    r.raise_for_status()
    sid = int(r.json()["id"])
    context, page, errors = _logged_in_page(server, browser)
    try:
        page.goto(f"{server.url}/#/sessions/{sid}/live")  # type: ignore[attr-defined]
        wait_for(
            lambda: page.evaluate("() => window.exoLive?.state") == "connecting",  # type: ignore[attr-defined]
            30.0,
            "the page's stream opened",
        )
        time.sleep(1.5)  # scheduled: the stream waits (neither refused nor live)
        assert page.evaluate("() => window.exoLive?.state") == "connecting"  # type: ignore[attr-defined]
        client.post(f"/sessions/{sid}/start").raise_for_status()
        wait_for(
            lambda: page.evaluate(  # type: ignore[attr-defined]
                "(sid) => String(window.exoLive?.sessionId) === String(sid)"
                " && (window.exoLive?.draws || 0) > 0",
                sid,
            ),
            60.0,
            "the page drew the session's live data",
        )
        assert not errors, errors
    finally:
        context.close()
