"""The dashboard's safety in headless Chromium (issue 25): HALT in view on every page at every width, arrows
that turn the view the way they point, who may halt, toasts that leave the controls free, and jogging from
the keyboard (Enter/Space on an arrow, the arrow keys after picking a speed).

Where the head went is checked against the simulator's truth: the board's centre projected through the rig's
own geometry (tests/truth.py), so "the view turned right" means the board moved left in the real image."""

from __future__ import annotations

import numpy as np
import pytest

from tests.dashboard.test_dashboard import move_api, wait_idle, wait_until
from tests.truth import projected_truth

pytestmark = pytest.mark.timeout(120)

ON_TOP = """(sel) => {
  const el = document.querySelector(sel);
  const r = el.getBoundingClientRect();
  const inView = r.top >= 0 && r.left >= 0 && r.bottom <= innerHeight && r.right <= innerWidth;
  const hit = document.elementFromPoint((r.left + r.right) / 2, (r.top + r.bottom) / 2);
  return {inView, onTop: !!hit && (hit === el || el.contains(hit)), top: r.top, scrollY};
}"""


def board_centre_px(sim) -> np.ndarray:
    """Where the simulated camera sees the board's centre now (the rig's truth, not our model)."""
    centre = sim.rig.board.corners_world().mean(axis=0)[None]
    ps, ts = sim.head.steps()
    return projected_truth(sim.rig, centre, ps, ts)[0]


def true_view_signs(sim) -> dict:
    """The sign of a step change that turns this rig's view right (the board goes left) and up (it goes down)."""
    centre = sim.rig.board.corners_world().mean(axis=0)[None]
    at = lambda ps, ts: projected_truth(sim.rig, centre, ps, ts)[0]   # noqa: E731
    x0, y0 = at(0, 0)
    return {"pan": 1 if at(100, 0)[0] < x0 else -1, "tilt": 1 if at(0, 100)[1] > y0 else -1}


def service_view_signs(service) -> dict:
    """The head's view_signs as the service reports them (core/view.py), checked against the rig's truth."""
    with service.client() as c:
        reported = c.get("/heads/ptu1").json()["view_signs"]
    assert reported == true_view_signs(service.sim), reported
    return reported


def hold(page, selector, ms=450):
    box = page.locator(selector).bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.wait_for_timeout(ms)
    page.mouse.up()


def test_halt_stays_in_view_and_stops_the_head_at_the_bottom_of_long_pages(page_factory, service):
    move_api(service, pan_deg=0.0, tilt_deg=0.0)
    pg = page_factory("operator", width=390, height=844)
    page = pg.open()
    for width, height, tab in ((390, 844, "operate"), (390, 844, "calibration"), (1440, 400, "calibration"),
                               (900, 500, "operate")):
        page.set_viewport_size({"width": width, "height": height})
        page.click(f"#tab-{tab}")
        page.evaluate("window.scrollTo(0, document.documentElement.scrollHeight)")
        page.wait_for_function("scrollY > 0")
        at = page.evaluate(ON_TOP, "#halt")
        # the page is more than two screens long, so a bar sticky for one screen only would be gone
        assert page.evaluate("document.documentElement.scrollHeight") > 2 * height, (width, tab)
        assert at["inView"] and at["onTop"], (width, height, tab, at)
    # and it works from down there: a long continuous move stops
    with service.client("operator") as c:
        assert c.post("/heads/ptu1/velocity", json={"pan_deg_s": 10.0, "timeout_s": 5.0}).status_code == 202
    wait_until(lambda: service.sim.head.moving(), 2.0, what="the move to start")
    page.click("#halt")
    wait_until(lambda: not service.sim.head.moving(), 1.0, what="HALT to stop the head")
    assert pg.errors == []


def test_the_arrows_and_a_relative_go_to_turn_the_view_the_way_they_point(page_factory, service):
    move_api(service, pan_deg=0.0, tilt_deg=0.0)
    signs = service_view_signs(service)
    pg = page_factory("operator")
    assert signs["pan"] == -1, "the FLIR rig's +pan turns its view left: the case this test is about"
    page = pg.open()
    page.wait_for_function("document.getElementById('jog-channel') !== null")

    x0, y0 = board_centre_px(service.sim)
    hold(page, '#jog-pad [data-jog="1,0"]')           # ▶: the view turns right, the board goes left
    wait_idle(service)
    x1, y1 = board_centre_px(service.sim)
    assert x1 < x0 - 15, (x0, x1)
    hold(page, '#jog-pad [data-jog="0,1"]')           # ▲: the view turns up, the board goes down
    wait_idle(service)
    x2, y2 = board_centre_px(service.sim)
    assert y2 > y1 + 15, (y1, y2)

    # a relative go-to reads "right" and "up" in the same sense
    page.check("#goto-relative")
    assert page.inner_text("label:has(#goto-pan)").startswith("right")
    assert page.inner_text("label:has(#goto-tilt)").startswith("up")
    page.fill("#goto-pan", "3")
    page.fill("#goto-tilt", "")
    page.click("#goto-go")
    wait_until(lambda: service.sim.head.moving(), 2.0, what="the relative move")
    wait_idle(service)
    x3, _ = board_centre_px(service.sim)
    assert x3 < x2 - 50, (x2, x3)
    assert pg.errors == []


def test_jog_from_the_keyboard_enter_space_and_arrows_after_a_speed_is_picked(page_factory, service):
    move_api(service, pan_deg=0.0, tilt_deg=0.0)
    signs = service_view_signs(service)
    pg = page_factory("operator")
    page = pg.open()
    # Enter held on ◀ jogs left while held, as a held click does
    x0, _ = board_centre_px(service.sim)
    page.focus('#jog-pad [data-jog="-1,0"]')
    page.keyboard.down("Enter")
    wait_until(lambda: service.sim.head.moving(), 2.0, what="Enter to start the jog")
    page.wait_for_timeout(400)
    page.keyboard.up("Enter")
    wait_until(lambda: not service.sim.head.moving(), 1.5, what="the jog to stop on release")
    x1, y1 = board_centre_px(service.sim)
    assert x1 > x0 + 15, (x0, x1)                      # the view turned left: the board went right
    # Space on ▼
    page.focus('#jog-pad [data-jog="0,-1"]')
    page.keyboard.down(" ")
    page.wait_for_timeout(450)
    page.keyboard.up(" ")
    wait_idle(service)
    x2, y2 = board_centre_px(service.sim)
    assert y2 < y1 - 15, (y1, y2)
    # pick a speed: the arrow keys then jog, they do not change the speed
    page.select_option("#jog-speed", "1")
    p0 = service.true_steps()[0]
    page.keyboard.down("ArrowRight")
    page.wait_for_timeout(450)
    page.keyboard.up("ArrowRight")
    wait_idle(service)
    assert page.input_value("#jog-speed") == "1"
    assert signs["pan"] * (service.true_steps()[0] - p0) > 20
    assert pg.errors == []


def test_a_viewer_may_not_halt_and_the_page_says_so(page_factory, service):
    wait_idle(service)
    pg = page_factory("viewer")
    page = pg.open()
    halts = []
    page.on("request", lambda r: halts.append(r.url) if r.url.endswith("/halt") else None)
    assert page.is_disabled("#halt")
    assert "operator" in page.get_attribute("#halt", "title")
    assert "HALT" in page.inner_text("#role-hint")
    page.keyboard.press("Escape")
    toast = page.wait_for_selector(".toast.warn")
    assert "operator" in toast.inner_text()
    assert halts == []
    # the service's rule the page follows (docs/architecture.md, "Who may halt")
    with service.client("viewer") as c:
        assert c.post("/heads/ptu1/halt").status_code == 403
    assert pg.errors == []


def overlaps(page, a, b) -> bool:
    return page.evaluate("""([a, b]) => {
      const r = document.querySelector(a).getBoundingClientRect(), s = b.getBoundingClientRect ? b : document.querySelector(b).getBoundingClientRect();
      return r.width > 0 && s.width > 0 && r.left < s.right && s.left < r.right && r.top < s.bottom && s.top < r.bottom;
    }""", [a, b])


def test_error_toasts_leave_the_controls_free(page_factory, service):
    wait_idle(service)
    pg = page_factory("operator", width=1280, height=720)
    page = pg.open()
    controls = ["#halt", "#jog-pad", "#goto-form", "#camera-wrap", "#head-list"]
    for width, height in ((1280, 720), (390, 844)):
        page.set_viewport_size({"width": width, "height": height})
        page.evaluate("document.getElementById('toasts').replaceChildren()")
        # the go-to at the foot of the screen, where an operator scrolling down to it has it
        page.evaluate("document.getElementById('goto-form').scrollIntoView({block: 'end'})")
        page.fill("#goto-pan", "500")
        page.fill("#goto-tilt", "0")
        page.click("#goto-go")
        page.wait_for_selector(".toast.error")
        for sel in controls:
            assert not overlaps(page, ".toast.error", sel), (width, sel)
    assert all("422" in e for e in pg.errors), pg.errors
