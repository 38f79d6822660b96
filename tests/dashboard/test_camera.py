"""The Operate view's camera in headless Chromium: the live MJPEG stream, its box, click-to-centre's depth."""

from __future__ import annotations

import time

import pytest

from tests.dashboard.conftest import SCREENSHOTS
from tests.dashboard.test_dashboard import move_api, wait_idle, wait_until

pytestmark = pytest.mark.timeout(120)

LOADED = "document.getElementById('camera').naturalWidth > 0 && !document.getElementById('camera').classList.contains('stale')"


def feed(service, head="ptu1"):
    return service.app.state.feeds.get(head)


def test_the_camera_is_one_live_stream_that_ends_when_nobody_looks(page_factory, service):
    pg = page_factory("viewer")
    page = pg.page
    urls: list[str] = []
    page.on("request", lambda r: urls.append(r.url))
    pg.open()
    page.wait_for_function(LOADED, timeout=15000)
    # frames keep coming on that one connection
    page.evaluate("""() => { window.__srcs = 0;
        new MutationObserver(() => window.__srcs++).observe(document.getElementById('camera'),
                                                            {attributes: true, attributeFilter: ['src']}); }""")
    page.wait_for_function("window.__srcs >= 3", timeout=10000)
    page.wait_for_function("document.getElementById('cam-fps').textContent.endsWith('fps')", timeout=5000)
    streams = [u for u in urls if u.endswith("/heads/ptu1/stream.mjpeg")]
    assert len(streams) == 1, urls
    assert not [u for u in urls if "/snapshot" in u], "the page still polls snapshots"
    assert not [u for u in streams if "token=" in u], "the page put its token into the stream's URL"
    assert feed(service).watchers == 1
    # any MJPEG viewer: Chromium's own <img> shows the stream (the token in the query: it sends no header)
    page.evaluate("""(token) => { const i = document.createElement('img'); i.id = 'plain-mjpeg';
        i.src = '/api/v1/heads/ptu1/stream.mjpeg?token=' + encodeURIComponent(token); document.body.append(i); }""",
                  service.tokens["viewer"])
    page.wait_for_function("document.getElementById('plain-mjpeg').naturalWidth === 1280", timeout=15000)
    wait_until(lambda: feed(service).watchers == 2, 5.0, what="the <img> to watch")
    page.evaluate("document.getElementById('plain-mjpeg').src = ''; document.getElementById('plain-mjpeg').remove()")
    wait_until(lambda: feed(service).watchers == 1, 5.0, what="the <img>'s stream to close")
    # another tab: the page closes the stream, the service stops reading the camera for it
    page.click("#tab-calibration")
    wait_until(lambda: feed(service).watchers == 0, 5.0, what="the stream to close")
    page.click("#tab-operate")
    wait_until(lambda: feed(service).watchers == 1, 5.0, what="the stream to reopen")
    page.wait_for_function("window.__srcs >= 6", timeout=10000)
    # another head: its stream replaces this one
    page.click("#head-pelco1")
    wait_until(lambda: feed(service, "pelco1").watchers == 1 and feed(service).watchers == 0, 5.0,
               what="the stream to follow the selected head")
    page.wait_for_function(LOADED, timeout=15000)
    assert pg.errors == []


def test_the_image_keeps_its_box_when_the_head_is_reselected(page_factory, service):
    pg = page_factory("viewer")
    page = pg.open()
    page.wait_for_function(LOADED, timeout=15000)
    before = page.locator("#camera-wrap").bounding_box()["height"]
    presets_y = page.locator(".presets-card").bounding_box()["y"]
    assert before > 400
    # every height the image's box takes from here on
    page.evaluate("""() => { window.__heights = [];
        const wrap = document.getElementById('camera-wrap'), img = document.getElementById('camera');
        new ResizeObserver(() => window.__heights.push(wrap.getBoundingClientRect().height,
                                                       img.getBoundingClientRect().height)).observe(wrap);
        new ResizeObserver(() => window.__heights.push(img.getBoundingClientRect().height)).observe(img); }""")
    for head in ("pelco1", "ptu1"):
        page.click(f"#head-{head}")
        page.wait_for_function(f"document.getElementById('head-title').textContent.startsWith('{head}')")
        page.wait_for_function(LOADED, timeout=15000)
        page.wait_for_timeout(300)
    heights = page.evaluate("window.__heights")
    assert heights and min(heights) == pytest.approx(before, abs=1.0), heights
    assert page.locator(".presets-card").bounding_box()["y"] == pytest.approx(presets_y, abs=1.0)
    assert pg.errors == []


@pytest.fixture
def calibrated(service):
    from calibration.result import result_from_model
    truth = result_from_model(service.sim.rig.model(), head="ptu1", rms_px=0.0, stations=0, method="truth")
    with service.client("admin") as c:
        assert c.put("/heads/ptu1/calibration", json=truth).status_code == 200
    move_api(service, pan_deg=0.0, tilt_deg=0.0)
    return service


def click_pixel(page, service, pixel):
    box = page.locator("#camera").bounding_box()
    W, H = service.sim.rig.camera.width, service.sim.rig.camera.height
    with page.expect_request(lambda r: r.url.endswith("/heads/ptu1/center") and r.method == "POST") as req:
        page.mouse.click(box["x"] + pixel[0] / W * box["width"], box["y"] + pixel[1] / H * box["height"])
    return req.value.post_data_json


def test_board_plane_clicks_leave_the_depth_to_the_service(page_factory, calibrated):
    service = calibrated
    pg = page_factory("operator")
    page = pg.open()
    page.wait_for_function(LOADED, timeout=15000)
    page.wait_for_function("document.getElementById('camera-hint').textContent.includes('principal point of')")
    assert page.input_value("#depth-mode") == "plane"
    start = service.true_steps()
    body = click_pixel(page, service, (930.0, 310.0))
    # the page's own depth ignored the lens distortion: it sends none, the service finds the board plane
    assert set(body) == {"pixel"}, body
    assert page.is_disabled("#depth-value")
    assert body["pixel"] == pytest.approx([930.0, 310.0], abs=2.0)
    page.wait_for_selector(".toast:not(.error) >> text=board plane")
    wait_until(lambda: service.true_steps() != pytest.approx(start, abs=5), 5.0, what="the centring move")
    wait_idle(service)

    # a typed depth is sent as typed
    page.select_option("#depth-mode", "typed")
    assert not page.is_disabled("#depth-value")
    page.fill("#depth-value", "3.5")
    body = click_pixel(page, service, (640.0, 480.0))
    assert body["depth"] == 3.5
    wait_idle(service)
    # ... and a depth that isn't one is refused on the page: no request, no move
    page.fill("#depth-value", "-1")
    sent: list[str] = []
    page.on("request", lambda r: sent.append(r.url) if r.url.endswith("/center") else None)
    before = service.true_steps()
    box = page.locator("#camera").bounding_box()
    page.mouse.click(box["x"] + 20, box["y"] + 20)
    page.wait_for_selector(".toast.error >> text=type a depth")
    time.sleep(0.3)
    assert sent == [] and service.true_steps() == pytest.approx(before, abs=0.01)
    assert pg.errors == []


# -- Follow (issue 21): click a moving marker, the head follows it; Stop, HALT ------------------------------

def crossing(sim, start_deg=-4.0, end_deg=10.0, distance=1.5, rate_deg_s=3.0) -> dict:
    """ArUco marker 7 moving along world x, ``distance`` ahead of the camera at pan 0, tilt 0."""
    import math

    import numpy as np
    c = np.linalg.inv(sim.rig.model().T_cam_world(0.0, 0.0))[:3, 3]

    def at(deg):
        return [float(c[0] + distance * math.tan(math.radians(deg))), float(c[1]), float(c[2] + distance)]
    return {"id": 7, "size_m": 0.2, "path": [at(start_deg), at(end_deg)], "speed_m_s": distance * math.radians(rate_deg_s),
            "loop": True, "start_s": 0.0}


@pytest.fixture
def marker(calibrated):
    """Marker 7 in the calibrated head's view (the test sets its path); afterwards no track and no target
    (``calibrated`` brings the head home for whoever is next)."""
    yield calibrated
    with calibrated.client("admin") as c:
        c.delete("/heads/ptu1/track")
        calibrated.sim.set_targets([])


def track(service) -> dict:
    with service.client("viewer") as c:
        return c.get("/heads/ptu1/track").json()


def at_rest(service):
    """The true steps, once they stay put for 0.4 s (the marker moving on meanwhile)."""
    def still():
        a = service.true_steps()
        time.sleep(0.4)
        return not service.sim.head.moving() and service.true_steps() == a and a
    return wait_until(still, 10, what="the head at rest")


def test_click_on_a_marker_follows_it_and_stop_then_halt_end_the_track(page_factory, marker):
    import numpy as np
    service = marker
    service.sim.set_targets([dict(crossing(service.sim), start_s=600.0)])   # still, at its first waypoint
    start = time.monotonic()
    pg = page_factory("operator")
    page = pg.open()
    page.wait_for_function(LOADED, timeout=15000)

    # the markers route: the still marker within a pixel of where the rig's true model draws it
    time.sleep(max(0.0, 0.6 - (time.monotonic() - start)))   # past the route's 0.5 s: a frame with the marker still
    with service.client("viewer") as c:
        seen = c.get("/heads/ptu1/track/markers").json()
        truth = service.sim.truth()
        assert c.get("/heads/nohead/track/markers").status_code == 404
    assert seen["head"] == "ptu1" and seen["dictionary"] == "DICT_4X4_50" and seen["age_s"] < 2.0
    assert seen["image_size"] == [service.sim.rig.camera.width, service.sim.rig.camera.height]
    assert [m["id"] for m in seen["markers"]] == [7], seen
    world = np.array(truth["targets"][0]["world"], float)
    true_px = service.sim.rig.model().project_steps(world[None], *service.true_steps())[0]
    assert np.linalg.norm(np.array(seen["markers"][0]["center"]) - true_px) < 1.0, (seen, true_px)

    service.sim.set_targets([crossing(service.sim)])   # now it crosses the view at 3 deg/s
    page.click("#follow-mode")
    assert page.get_attribute("#follow-mode", "aria-pressed") == "true"
    # the markers the camera sees are offered: outlined on the image, listed as buttons
    page.wait_for_selector('#track-markers button[data-marker="7"]', timeout=10000)
    centre = page.evaluate("""() => {
        const pts = document.querySelector('#track-overlay polygon.marker-seen').points;
        let u = 0, v = 0; for (const p of pts) { u += p.x / pts.length; v += p.y / pts.length; } return [u, v]; }""")
    box = page.locator("#camera").bounding_box()
    W, H = service.sim.rig.camera.width, service.sim.rig.camera.height
    page.mouse.click(box["x"] + centre[0] / W * box["width"], box["y"] + centre[1] / H * box["height"])

    page.wait_for_selector("#track-state[data-state=tracking]", timeout=15000)
    t = track(service)
    assert t["state"] == "tracking" and t["source"] == "marker" and t["marker"] == 7, t
    assert page.get_attribute("#follow-mode", "aria-pressed") == "false"   # the click went to the target
    assert "marker 7" in page.inner_text("#track-facts")
    # the error and the rate, plotted as they come
    page.wait_for_function("+document.getElementById('track-plot').dataset.points >= 4", timeout=10000)
    # each detection's error a point, joined into a line while the track stays "tracking" between them (no
    # line at all in one suite run, twice: frames further apart than the tracker's 0.4 s coast, as a loaded
    # machine's can be, leave it "lost" between two, and the line breaks at each)
    assert page.locator("#track-plot circle.track-pt").count() >= 4
    assert page.locator("#track-plot polyline.track-rate.pan").count() == 1
    wait_until(lambda: service.true_steps()[0] != 0.0, 5, what="the head to turn after the marker")
    # docs/screenshots: the panel at a desktop's width and at a phone's
    page.locator("#track-card").screenshot(path=str(SCREENSHOTS / "tracking.png"))
    page.set_viewport_size({"width": 390, "height": 844})
    page.locator("#track-card").screenshot(path=str(SCREENSHOTS / "tracking-phone.png"))
    page.set_viewport_size({"width": 1440, "height": 900})

    page.click("#track-stop")
    page.wait_for_selector("#track-state[data-state=stopped]", timeout=5000)
    assert track(service)["reason"] == "stopped"
    rest = at_rest(service)
    assert page.is_disabled("#track-stop")

    # again from the keyboard, the marker picked from the list; HALT (Esc) ends it in the core
    page.focus("#follow-mode")
    page.keyboard.press("Enter")
    page.wait_for_selector('#track-markers button[data-marker="7"]', timeout=10000)
    page.focus('#track-markers button[data-marker="7"]')
    page.keyboard.press("Enter")
    page.wait_for_selector("#track-state[data-state=tracking]", timeout=15000)
    wait_until(lambda: service.true_steps() != rest, 5, what="the head to follow again")
    page.keyboard.press("Escape")
    page.wait_for_selector("#track-state[data-state=stopped]", timeout=5000)
    assert track(service)["reason"] == "halt"
    at_rest(service)
    assert pg.errors == []

    # a click off every marker asks to follow what is there by its appearance, at the size typed
    page.click("#follow-mode")
    page.fill("#follow-size", "48")
    page.evaluate("document.getElementById('camera').scrollIntoView({block: 'center'})")   # not under the top bar
    box = page.locator("#camera").bounding_box()
    with page.expect_request(lambda r: r.url.endswith("/heads/ptu1/track") and r.method == "POST") as req:
        page.mouse.click(box["x"] + 0.1 * box["width"], box["y"] + 0.9 * box["height"])
    body = req.value.post_data_json
    assert set(body) == {"target"} and body["target"]["size_px"] == 48, body
    assert body["target"]["pixel"] == pytest.approx([0.1 * W, 0.9 * H], abs=2.0)
    # (what is there, the board's corner or the wall, the service follows or refuses by its own rules)
