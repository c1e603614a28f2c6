"""The dashboard in real Chromium against the real server (uvicorn on loopback, temp SQLite,
simulated device): log in, create a patient, start a passive session, watch the 3D view and
the charts update, move the guidance slider, survive a dropped stream, e-stop with the
keyboard, open the report and download a CSV. Screenshots go to test-artifacts/."""

from __future__ import annotations

import csv
import io
import os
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
    page.get_by_text("Height must be 0.5–2.5 m.").wait_for()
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
    """The new-session form's Setting (the simulator's scenario): hiprot-4dof's passive gait is
    refused on the loaded treadmill (the message offers the legs free); with Setting =
    suspended it is created, starts and runs without an e-stop."""
    import sim

    pid = client.post(
        "/patients",
        json={
            "mrn": "BRW-SUSP", "first_name": "Ada", "last_name": "Lovelace",
            "birth_date": "1955-12-10", "sex": "female", "height_m": 1.65, "mass_kg": 60,
            "affected_side": "right",
        },
    ).json()["id"]  # fmt: skip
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
        setting = page.get_by_label("Setting")
        options = setting.locator("option").evaluate_all("os => os.map(o => o.value)")
        assert sorted(options) == sorted(sim.SCENARIOS), options
        assert setting.input_value() == "treadmill"  # the default
        page.get_by_label("Device").select_option("hiprot-4dof")
        page.get_by_label("Mode").select_option("passive")
        page.get_by_label("Trajectory").select_option("gait")
        page.get_by_label("Duration (s)").fill("6")
        page.get_by_role("button", name="Start session").click()
        page.get_by_text("or run it with the legs free: scenario suspended").wait_for()
        assert client.get("/sessions", params={"patient_id": pid}).json()["total"] == 0
        setting.select_option("suspended")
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
        assert row["status"] in ("running", "completed"), row
        assert (row["live"] or {}).get("mode") not in ("estop", "stopping"), row["live"]
        assert not any(e["kind"] == "fault" for e in row["events"]), row["events"]
        shot(page, "09-suspended-hiprot", full_page=False)
        assert not errors, errors
    finally:
        if session_id is not None:
            client.post(f"/sessions/{session_id}/stop")
        context.close()
