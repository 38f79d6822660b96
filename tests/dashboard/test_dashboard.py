"""The operator dashboard in headless Chromium against the real service on the simulator.

Each test drives the page like an operator and checks the outcome where it really
happens: the simulator's true position, the service's state, what is drawn.
"""

from __future__ import annotations

import math
import re
import time

import numpy as np
import pytest

pytestmark = pytest.mark.timeout(150)


def wait_until(pred, timeout=10.0, step=0.05, what="condition"):
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(step)


def wait_idle(service, timeout=15.0):
    """The simulated head has stopped and the service says IDLE."""
    with service.client() as c:
        def idle():
            s = c.get("/heads/ptu1").json()
            return not service.sim.head.moving() and s["move_status"] == "IDLE" and s
        return wait_until(idle, timeout, what="the head to stop")


def view_signs(service, head="ptu1") -> dict:
    """The sign of a step change that turns the head's view right/up, as the service reports it (+1 while it
    does not): the page's arrows are in the view's sense, so a test of steps goes by it."""
    with service.client() as c:
        return {"pan": 1, "tilt": 1, **(c.get(f"/heads/{head}").json().get("view_signs") or {})}


def move_api(service, **body):
    with service.client("operator") as c:
        r = c.post("/heads/ptu1/move", json=body)
        assert r.status_code == 202, r.text
    time.sleep(0.3)
    return wait_idle(service)


def test_page_loads_with_live_state_and_no_console_errors(page_factory, service):
    state = move_api(service, pan_deg=4.0, tilt_deg=-2.0)
    pg = page_factory("admin")
    page = pg.open()
    page.wait_for_function("document.getElementById('camera').naturalWidth > 0", timeout=15000)
    page.wait_for_selector("#service-state.ok", timeout=10000)
    assert page.inner_text("#role-badge").lower() == "admin"
    # the readout shows the service's position, in degrees and steps
    page.wait_for_function(f"document.getElementById('pan-steps').textContent.startsWith('{state['pan']['steps']} ')")
    assert float(page.inner_text("#pan-deg")) == pytest.approx(state["pan"]["deg"], abs=0.01)
    assert float(page.inner_text("#tilt-deg")) == pytest.approx(state["tilt"]["deg"], abs=0.01)
    assert page.inner_text("#move-status") == "IDLE"
    assert "IDLE" in page.inner_text("#head-ptu1")
    # the camera image is drawn at its own size, the crosshair at the image centre (uncalibrated)
    w, h = page.evaluate("[document.getElementById('camera').naturalWidth, document.getElementById('camera').naturalHeight]")
    assert (w, h) == (service.sim.rig.camera.width, service.sim.rig.camera.height)
    assert float(page.get_attribute("#crosshair", "cx")) == pytest.approx(w / 2)
    # the position dot sits inside the limits box
    assert page.locator("#limits-plot rect.limits").count() == 1
    assert page.locator("#limits-pos").count() == 1
    assert pg.errors == []


def test_every_head_is_listed_and_selecting_one_switches_the_console(page_factory, service):
    with service.client("operator") as c:
        assert c.post("/heads/pelco1/move", json={"pan_deg": 12.0, "tilt_deg": -3.0}).status_code == 202
    pg = page_factory("operator")
    page = pg.open()
    assert page.locator("#head-list .head-item").count() == 2
    assert "pelco-d" in page.inner_text("#head-pelco1")
    # the other head's state is live in the list too
    page.wait_for_function("document.getElementById('head-pelco1').textContent.includes('pan 12.00')", timeout=8000)
    page.click("#head-pelco1")
    page.wait_for_function("document.getElementById('head-title').textContent.startsWith('pelco1')")
    page.wait_for_function("document.getElementById('pan-deg').textContent === '12.00'")
    assert page.is_visible("#head-pelco1.selected")
    # a jog now moves the Pelco head, not the PTU
    ptu_before, pelco_before = service.true_steps(), service.sims["pelco1"].head.steps()
    page.locator("#camera").hover()
    page.keyboard.down("ArrowDown")
    page.wait_for_timeout(700)
    page.keyboard.up("ArrowDown")
    wait_until(lambda: not service.sims["pelco1"].head.moving(), 2.0, what="the Pelco head to stop")
    assert view_signs(service, "pelco1")["tilt"] * (service.sims["pelco1"].head.steps()[1] - pelco_before[1]) < -10
    assert service.true_steps() == pytest.approx(ptu_before, abs=0.01)
    assert pg.errors == []


def test_jog_buttons_and_arrow_keys_move_the_simulated_head(page_factory, service):
    move_api(service, pan_deg=0.0, tilt_deg=0.0)
    pg = page_factory("operator")
    page = pg.open()
    p0, t0 = service.true_steps()
    right = page.locator('#jog-pad [data-jog="1,0"]').bounding_box()
    page.mouse.move(right["x"] + right["width"] / 2, right["y"] + right["height"] / 2)
    page.mouse.down()
    page.wait_for_timeout(400)
    p_early = service.true_steps()[0]
    page.wait_for_timeout(900)
    # still moving well past the service's 500 ms dead-man: the keep-alives arrive
    assert service.sim.head.moving()
    p_late = service.true_steps()[0]
    page.mouse.up()
    sign = view_signs(service)
    assert sign["pan"] * (p_early - p0) > 5 and sign["pan"] * (p_late - p_early) > 20, (p0, p_early, p_late)
    assert "WebSocket" in page.inner_text("#jog-channel")
    t_release = time.monotonic()
    wait_until(lambda: not service.sim.head.moving(), 2.0, what="the head to stop after release")
    assert time.monotonic() - t_release < 1.5
    # arrow keys jog too (tilt up), and stop on release
    t_before = service.true_steps()[1]
    page.locator("#camera").hover()
    page.keyboard.down("ArrowUp")
    page.wait_for_timeout(900)
    page.keyboard.up("ArrowUp")
    wait_until(lambda: not service.sim.head.moving(), 2.0, what="the head to stop after the key")
    assert sign["tilt"] * (service.true_steps()[1] - t_before) > 20
    # the page's readout follows the head
    state = wait_idle(service)
    page.wait_for_function(f"document.getElementById('tilt-steps').textContent.startsWith('{state['tilt']['steps']} ')",
                           timeout=5000)
    assert pg.errors == []


def test_jog_falls_back_to_post_velocity_when_the_socket_fails(page_factory, service):
    wait_idle(service)
    pg = page_factory("operator")
    page = pg.page
    # every jog socket is closed by the "network" before it reaches the service
    page.route_web_socket(re.compile(r".*/jog.*"), lambda ws: ws.close(code=1011, reason="proxy says no"))
    pg.open()
    p0 = service.true_steps()[0]
    left = page.locator('#jog-pad [data-jog="-1,0"]').bounding_box()
    page.mouse.move(left["x"] + left["width"] / 2, left["y"] + left["height"] / 2)
    page.mouse.down()
    page.wait_for_timeout(1300)
    assert service.sim.head.moving()   # past the 0.5 s velocity timeout: refreshed by the page
    page.mouse.up()
    assert "POST velocity" in page.inner_text("#jog-channel")
    wait_until(lambda: not service.sim.head.moving(), 1.5, what="the head to stop after release")
    assert view_signs(service)["pan"] * (service.true_steps()[0] - p0) < -20
    assert pg.errors == []


def test_halt_button_and_escape_stop_the_head(page_factory, service):
    wait_idle(service)
    pg = page_factory("operator")
    page = pg.open()
    # a continuous move that would run for 5 s on its own
    with service.client("operator") as c:
        assert c.post("/heads/ptu1/velocity", json={"pan_deg_s": 15.0, "timeout_s": 5.0}).status_code == 202
    wait_until(lambda: service.sim.head.moving(), 2.0, what="the velocity move to start")
    page.click("#halt")
    t0 = time.monotonic()
    wait_until(lambda: not service.sim.head.moving(), 1.0, what="HALT to stop the head")
    assert time.monotonic() - t0 < 1.0
    page.wait_for_selector(".toast.warn >> text=halted")
    # Escape halts too, even while an arrow key is still held down
    page.locator("#camera").hover()
    page.keyboard.down("ArrowLeft")
    wait_until(lambda: service.sim.head.moving(), 2.0, what="the jog to start")
    page.wait_for_timeout(300)
    page.keyboard.press("Escape")
    t0 = time.monotonic()
    wait_until(lambda: not service.sim.head.moving(), 1.0, what="Escape to stop the head")
    page.wait_for_timeout(400)
    assert not service.sim.head.moving()
    page.keyboard.up("ArrowLeft")
    assert pg.errors == []


def test_go_to_presets_home_and_a_refusal_shown_with_its_reason(page_factory, service):
    pg = page_factory("operator")
    page = pg.open()
    page.fill("#goto-pan", "10")
    page.fill("#goto-tilt", "-5")
    page.select_option("#goto-unit", "deg")
    page.click("#goto-go")
    time.sleep(0.3)
    state = wait_idle(service)
    assert state["pan"]["deg"] == pytest.approx(10.0, abs=0.06)
    assert state["tilt"]["deg"] == pytest.approx(-5.0, abs=0.06)
    assert service.true_steps() == pytest.approx((state["pan"]["steps"], state["tilt"]["steps"]), abs=0.01)

    # a preset here, home, back to the preset, delete it
    page.fill("#preset-name", "door")
    page.click("#preset-save")
    page.wait_for_selector('#preset-list li[data-preset="door"]')
    page.click("#home")
    time.sleep(0.3)
    home = wait_idle(service)
    assert (home["pan"]["steps"], home["tilt"]["steps"]) == (0, 0)
    page.click('#preset-list li[data-preset="door"] button:has-text("Go")')
    time.sleep(0.3)
    back = wait_idle(service)
    assert (back["pan"]["steps"], back["tilt"]["steps"]) == (state["pan"]["steps"], state["tilt"]["steps"])
    page.click('#preset-list li[data-preset="door"] button[title="delete this preset"]')
    page.wait_for_selector('#preset-list li[data-preset="door"]', state="detached")
    with service.client() as c:
        assert c.get("/heads/ptu1/presets").json() == []

    # outside the limits: refused, the head stays, the reason is on screen
    with service.client("operator") as c:
        expected = c.post("/heads/ptu1/move", json={"pan_deg": 500.0, "tilt_deg": 0.0})
    assert expected.status_code == 422
    page.fill("#goto-pan", "500")
    page.fill("#goto-tilt", "0")
    page.click("#goto-go")
    toast = page.wait_for_selector(".toast.error")
    assert expected.json()["detail"] in toast.inner_text()
    assert "422" in toast.inner_text()
    assert service.true_steps() == pytest.approx((back["pan"]["steps"], back["tilt"]["steps"]), abs=0.01)
    # the console shows the browser's own "failed to load resource" for the 422; nothing else
    assert all("422" in e for e in pg.errors), pg.errors


def board_point(model, pixel, pan, tilt):
    """Where the ray through ``pixel`` meets the board plane (world z = 0), world frame."""
    origin, d = model.ray_world(np.asarray(pixel, float), pan, tilt)
    s = -origin[2] / d[2]
    return origin + s * d


def test_clicking_the_image_centres_that_point(page_factory, service):
    from calibration.result import result_from_model
    model = service.sim.rig.model()
    truth = result_from_model(model, head="ptu1", rms_px=0.0, stations=0, method="truth")
    with service.client("admin") as c:
        r = c.put("/heads/ptu1/calibration", json=truth)
        assert r.status_code == 200, r.text
    with service.client("operator") as c:   # presets show on the limits plot of the screenshot
        for name, pan, tilt in (("door", -40.0, 5.0), ("gate", 60.0, -12.0)):
            assert c.post("/heads/ptu1/presets", json={"name": name, "pan_deg": pan, "tilt_deg": tilt}).status_code == 201
    move_api(service, pan_deg=0.0, tilt_deg=0.0)
    pg = page_factory("operator")
    page = pg.open()
    page.wait_for_function("document.getElementById('camera').naturalWidth > 0", timeout=15000)
    page.wait_for_selector('#preset-list li[data-preset="gate"]')
    # the crosshair moves to the calibration's principal point
    cx, cy = model.principal_point
    page.wait_for_function(f"Math.abs(+document.getElementById('crosshair').getAttribute('cx') - {cx}) < 0.01")
    assert float(page.get_attribute("#crosshair", "cy")) == pytest.approx(cy)

    pixel = (930.0, 310.0)
    pan0, tilt0 = service.sim.head.angles()
    P_world = board_point(model, pixel, pan0, tilt0)
    box = page.locator("#camera").bounding_box()   # CSS-scaled: the page maps back to image pixels
    W, H = service.sim.rig.camera.width, service.sim.rig.camera.height
    assert box["width"] < W
    page.mouse.click(box["x"] + pixel[0] / W * box["width"], box["y"] + pixel[1] / H * box["height"])
    wait_until(lambda: service.sim.head.moving(), 3.0, what="the centring move to start")
    wait_idle(service)
    pan1, tilt1 = service.sim.head.angles()
    seen = model.project(P_world[None], pan1, tilt1)[0]
    before = math.dist(pixel, (cx, cy))
    after = math.dist(seen, (cx, cy))
    # one click of CSS pixel is ~1.8 image px here, a step ~1 px: within a few pixels
    assert before > 250 and after < 5.0, (before, after, seen)
    toast = page.wait_for_selector(".toast:not(.error)")
    assert "board plane" in toast.inner_text()
    # two frames drawn after the move: the first may have been read while the head still moved
    drawn = int(page.get_attribute("#camera", "data-frames"))
    page.wait_for_function(f"+document.getElementById('camera').dataset.frames >= {drawn + 2}", timeout=15000)
    pg.screenshot("operate")
    with service.client("operator") as c:
        for name in ("door", "gate"):
            assert c.delete(f"/heads/ptu1/presets/{name}").status_code == 204
    assert pg.errors == []


def test_viewer_token_cannot_move(page_factory, service):
    wait_idle(service)
    pg = page_factory("viewer")
    page = pg.open()
    assert page.inner_text("#role-badge").lower() == "viewer"
    for sel in ['#jog-pad [data-jog="1,0"]', "#goto-go", "#home", "#preset-save", "#halt", "#run-start"]:
        assert page.is_disabled(sel), sel
    before = service.true_steps()
    page.locator("#camera").hover()
    page.keyboard.down("ArrowRight")
    page.wait_for_timeout(600)
    page.keyboard.up("ArrowRight")
    page.click("#camera", force=True)
    page.wait_for_timeout(400)
    assert not service.sim.head.moving()
    assert service.true_steps() == pytest.approx(before, abs=0.01)
    # and the API itself refuses the viewer's move, whatever the page does
    status = page.evaluate("""async (token) => (await fetch('/api/v1/heads/ptu1/move', {method: 'POST',
        headers: {'Authorization': 'Bearer ' + token, 'Content-Type': 'application/json'},
        body: JSON.stringify({pan_deg: 5})})).status""", service.tokens["viewer"])
    assert status == 403
    assert service.true_steps() == pytest.approx(before, abs=0.01)


def test_without_a_token_the_page_asks_for_one(page_factory, service):
    pg = page_factory(None)
    page = pg.context.new_page()
    page.goto(service.url + "/")
    page.wait_for_selector("#token-dialog[open]")
    page.fill("#token-input", service.tokens["operator"])
    page.click("#token-ok")
    page.wait_for_selector("#head-ptu1")
    page.wait_for_function("document.getElementById('role-badge').textContent === 'operator'")
    assert not page.is_disabled('#jog-pad [data-jog="1,0"]')
    assert page.is_disabled("#run-start")   # calibrating needs admin
    assert page.evaluate("sessionStorage.getItem('pantilt.token')") == service.tokens["operator"]


def test_diagnostics_show_serial_frames_and_events(page_factory, service):
    pg = page_factory("admin")
    page = pg.open("diagnostics")
    page.wait_for_selector("#frames tbody tr.dir-tx")
    page.wait_for_selector("#frames tbody tr.dir-rx")
    # make some events
    move_api(service, pan_deg=3.0, tilt_deg=1.0)
    page.wait_for_selector("#events tbody tr >> text=move_completed", timeout=5000)
    first = page.locator("#frames tbody tr.dir-tx").first
    assert first.locator("td.hex").inner_text().strip() != ""
    page.wait_for_timeout(1200)   # the frames of the move too
    pg.screenshot("diagnostics")
    assert pg.errors == []


def test_the_event_log_starts_with_what_happened_before_the_page_opened(page_factory, service):
    state = move_api(service, pan_deg=-6.0, tilt_deg=2.0)
    pg = page_factory("viewer")
    page = pg.open("diagnostics")
    # the move finished before the page existed: its events come from the service's recent history
    row = page.locator("#events tbody tr", has_text="move_completed").first
    row.wait_for(timeout=5000)
    assert "ptu1" in row.inner_text()
    # ... and that history did not overwrite the live state: the readout is where the head is now
    page.wait_for_function(f"document.getElementById('pan-steps').textContent.includes('{state['pan']['steps']}')",
                           timeout=5000)
    assert pg.errors == []


@pytest.mark.slow
def test_a_calibration_run_started_from_the_page_finishes_and_shows_its_plots(page_factory, service):
    from calibration.result import result_from_model
    truth = result_from_model(service.sim.rig.model(), head="ptu1", rms_px=0.0, stations=0, method="truth")
    with service.client("admin") as c:   # an older calibration to switch back to from the history
        older = c.put("/heads/ptu1/calibration", json=truth).json()["id"]
    move_api(service, pan_deg=0.0, tilt_deg=0.0)
    pg = page_factory("admin")
    page = pg.open("calibration")
    page.fill("#run-pan-min", "-20")
    page.fill("#run-pan-max", "20")
    page.fill("#run-tilt-min", "-12")
    page.fill("#run-tilt-max", "12")
    page.fill("#run-stations", "9")
    page.check("#run-activate")
    page.click("#run-start")
    page.wait_for_function("document.getElementById('run-id').textContent.startsWith('r-')")
    run_id = page.inner_text("#run-id")
    # progress shows while it runs, with station images as they arrive; the head is held by the run
    page.wait_for_selector("#run-stations-grid .station", timeout=60000)
    # ... and how long it has taken and about how long it will take
    page.wait_for_function("/^elapsed \\d+ s|^elapsed \\d+ min/.test(document.getElementById('run-elapsed').textContent)")
    page.wait_for_function("document.getElementById('run-remaining').textContent.startsWith('remaining about ')",
                           timeout=30000)
    assert page.is_disabled("#run-start") and not page.is_disabled("#run-cancel")
    assert page.is_disabled('#jog-pad [data-jog="1,0"]') and not page.is_disabled("#halt")
    page.wait_for_function("document.getElementById('run-state').textContent === 'succeeded'", timeout=110000)
    page.wait_for_selector("#result-body:not([hidden])")
    page.wait_for_function("!document.getElementById('run-start').disabled")
    with service.client() as c:
        run = c.get(f"/calibrations/{run_id}").json()
        head = c.get("/heads/ptu1").json()
    assert run["state"] == "succeeded"
    assert head["calibration"] == run["calibration"]
    # the result card names the calibration as the history and the head list do (c-N), not the run
    assert run["calibration"].startswith("c-")
    page.wait_for_function(f"document.getElementById('result-id').textContent === '{run['calibration']}'")
    assert page.inner_text("#run-remaining") == "succeeded"
    assert page.inner_text("#run-elapsed").startswith("elapsed ")
    res = run["result"]
    assert page.inner_text("#run-pct") == "100 %"
    assert page.locator("#run-stations-grid .station").count() >= len([s for s in res["stations_detail"] if s["used"]])
    page.wait_for_function("[...document.querySelectorAll('#run-stations-grid img')].some(i => i.naturalWidth > 0)")
    # the plots: one bar per station, the residual cloud, both step fits, the frames
    assert page.locator("#plot-stations rect.bar").count() == len(res["stations_detail"])
    assert page.locator("#plot-scatter circle.pt").count() == len(res["residuals"]["errors"])
    assert page.locator("#plot-vectors line.vec").count() == len(res["residuals"]["pixels"])
    for axis in ("pan", "tilt"):
        assert page.locator(f"#plot-fit-{axis} circle.pt").count() == len(res["step_fit"][axis]["steps"])
    for view in ("top", "side"):
        assert page.locator(f"#plot-{view} text.label").count() == 3
    # decoupled and refined side by side
    fx_row = page.locator("#result-table tbody tr", has_text="fx (px)")
    cells = fx_row.locator("td").all_inner_texts()
    assert float(cells[2]) == pytest.approx(res["K"][0][0], abs=0.01)
    assert float(cells[1]) == pytest.approx(res["decoupled"]["K"][0][0], abs=0.01)
    # the history lists the run and its calibration, the new one active
    page.wait_for_selector(f'#history tbody tr[data-id="{run_id}"]')
    page.wait_for_selector(f'#history tbody tr.active[data-id="{run["calibration"]}"]')
    pg.screenshot("calibration", full_page=True)
    # activate the older one from the history
    page.click(f'#history tbody tr[data-id="{older}"] button:has-text("Activate")')
    page.wait_for_selector(f'#history tbody tr.active[data-id="{older}"]')
    with service.client() as c:
        assert c.get("/heads/ptu1").json()["calibration"] == older
    page.wait_for_function(f"document.getElementById('result-id').textContent === '{older}'")
    assert pg.errors == []


def test_a_run_can_keep_the_intrinsics_of_a_stored_calibration(page_factory, service):
    from calibration.result import result_from_model
    truth = result_from_model(service.sim.rig.model(), head="ptu1", rms_px=0.05, stations=60, method="truth")
    with service.client("admin") as c:
        cid = c.put("/heads/ptu1/calibration", json=truth).json()["id"]
    pg = page_factory("admin")
    page = pg.open("calibration")
    page.wait_for_selector(f'#run-intrinsics option[value="{cid}"]', state="attached")
    assert page.input_value("#run-intrinsics") == ""   # the default: estimate them from the run's views
    assert "estimate" in page.locator("#run-intrinsics option").first.inner_text()
    page.select_option("#run-intrinsics", cid)
    page.fill("#run-stations", "9")
    page.uncheck("#run-activate")
    page.click("#run-start")
    page.wait_for_function("document.getElementById('run-id').textContent.startsWith('r-')")
    run_id = page.inner_text("#run-id")
    with service.client("admin") as c:
        assert c.get(f"/calibrations/{run_id}").json()["params"]["intrinsics_from"] == cid
        c.post(f"/calibrations/{run_id}/cancel")
        wait_until(lambda: c.get(f"/calibrations/{run_id}").json()["state"] not in ("queued", "running"), 20,
                   what="the run to end")
        wait_until(lambda: c.get("/heads/ptu1").json()["leased_by"] is None, 10, what="the lease to end")
    wait_idle(service)
    assert pg.errors == []
