"""The Calibration view's Re-register card in headless Chromium: an admin ticks a calibrated head whose base
was moved, starts a registration from the page, follows its run to success and reads how far the base moved;
a viewer sees the card with every control disabled.

Real service, real simulator (the half-size rig with a quicker head), the rig's truth uploaded as the active
calibration; the base is then carried (the simulator's T_base_world changed), which only the images show.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from tests.dashboard.conftest import Page, Running
from tests.dashboard.test_verification_panel import small_rig_file

pytestmark = pytest.mark.timeout(120)

TURN_DEG, SHIFT_M = (0.0, 0.0, 1.5), (0.03, -0.02, 0.02)


@pytest.fixture(scope="module")
def reg_service(tmp_path_factory):
    from calibration.result import jsonable, result_from_model
    tmp = tmp_path_factory.mktemp("registration")
    small = small_rig_file(tmp / "small.toml")
    running = Running(tmp, rigs={"ptu1": small, "ptu2": small})
    with running.client("admin") as c:
        truth = jsonable(result_from_model(running.sim.rig.model(), head="ptu1", rms_px=0.05, stations=25))
        r = c.put("/heads/ptu1/calibration", json=truth)
        assert r.status_code == 200, r.text
        running.old_id = r.json()["id"]
    yield running
    running.close()


def carry_base(sim, turn_deg=TURN_DEG, shift_m=SHIFT_M):
    """Turn and shift the simulated head's base in the world; how far its origin moved (m) and turned (deg)."""
    from calibration.transforms import T_from_R_t, invert, matrix_from_rotvec, rotation_error_rad
    motion = T_from_R_t(matrix_from_rotvec(np.radians(turn_deg)), np.array(shift_m, float))
    old = sim.rig.T_base_world.copy()
    sim.place_base(old @ invert(motion))
    new = sim.rig.T_base_world
    turn = float(np.degrees(rotation_error_rad(new[:3, :3], old[:3, :3])))
    shift = float(np.linalg.norm(invert(new)[:3, 3] - invert(old)[:3, 3]))
    return turn, shift


def test_an_admin_re_registers_a_moved_head_from_the_page(browser, reg_service):
    svc = reg_service
    turn, shift = carry_base(svc.sim)
    pg = Page(browser, svc, "admin", width=1440, height=1000)
    try:
        page = pg.open("calibration")
        box = page.locator("#register-heads label[data-head='ptu1'] input")
        page.wait_for_function("document.querySelector(\"#register-heads label[data-head='ptu1'] input\") && "
                               "!document.querySelector(\"#register-heads label[data-head='ptu1'] input\").disabled")
        assert box.is_checked()                  # the selected, calibrated head is ticked
        other = page.locator("#register-heads label[data-head='ptu2']")
        assert other.locator("input").is_disabled() and "uncalibrated" in other.inner_text()
        box.uncheck()
        assert page.locator("#register-start").is_disabled()   # nothing ticked: nothing to start
        box.check()
        page.select_option("#register-stations", "3")
        assert page.locator("#register-activate").is_checked()
        page.click("#register-start")
        row = page.locator("#register-table tr[data-head='ptu1']")
        row.wait_for()
        assert page.locator("#register-start").is_disabled()   # one registration at a time
        page.wait_for_selector("#register-table tr[data-head='ptu1'][data-state='succeeded']", timeout=60000)
        page.wait_for_function("!document.querySelector(\"#register-table tr[data-head='ptu1'] td.moved\")"
                               ".textContent.startsWith('—')", timeout=10000)
        cells = row.locator("td")
        run_id = cells.nth(1).inner_text()
        moved = cells.nth(4).inner_text()
        m = re.fullmatch(r"([\d.]+)° · ([\d.]+) mm", moved)
        assert m, moved
        # the page shows what the service found, and that is the move the base really made
        with svc.client("admin") as c:
            run = c.get(f"/calibrations/{run_id}").json()
            active = c.get("/heads/ptu1/calibration").json()
        assert run["state"] == "succeeded" and run["kind"] == "register"
        assert active["id"] == run["calibration"] and active["registered_from"] == svc.old_id
        reg = active["registration"]
        assert float(m.group(1)) == pytest.approx(reg["moved_deg"], abs=1e-3)
        assert float(m.group(2)) == pytest.approx(reg["moved_m"] * 1000, abs=0.1)
        assert abs(reg["moved_deg"] - turn) < 0.1 and abs(reg["moved_m"] - shift) < 0.005, (reg, turn, shift)
        assert cells.nth(6).inner_text() == str(len(reg["stations"]))
        assert run["calibration"] in cells.nth(7).inner_text() and "(active)" in cells.nth(7).inner_text()
        assert cells.nth(3).inner_text() == "100 %"
        # the head list and the checkbox now name the new calibration
        page.wait_for_function(f"document.getElementById('head-ptu1').innerText.includes({run['calibration']!r})")
        page.wait_for_function("document.querySelector(\"#register-heads label[data-head='ptu1']\").innerText"
                               f".includes({run['calibration']!r})")
        assert not page.locator("#register-start").is_disabled()
        card = page.locator("#register-card")
        card.scroll_into_view_if_needed()
        b = card.bounding_box()
        top = page.evaluate("window.scrollY")
        pg.screenshot("registration", full_page=True,
                      clip={"x": 0, "y": top + b["y"] - 20, "width": 1440, "height": b["height"] + 40})
        assert pg.errors == [], pg.errors
    finally:
        pg.close()


def test_a_run_that_fails_shows_its_error_on_the_head_row(browser, reg_service):
    svc = reg_service
    with svc.sim.head.lock:
        saved = svc.sim.rig.T_base_world.copy()
    carry_base(svc.sim, (0.0, 0.0, 120.0), (0.0, 0.0, 0.0))   # turned away: the board is nowhere the run looks
    with svc.client("admin") as c:
        before = c.get("/heads/ptu1/calibration").json()["id"]
    pg = Page(browser, svc, "admin")
    try:
        page = pg.open("calibration")
        page.wait_for_function("document.querySelector(\"#register-heads label[data-head='ptu1'] input\")?.checked")
        page.click("#register-start")
        page.wait_for_selector("#register-table tr[data-head='ptu1'][data-state='failed']", timeout=40000)
        row = page.locator("#register-table tr[data-head='ptu1']")
        outcome = row.locator("td.outcome")
        assert "board is not in view" in outcome.inner_text(), outcome.inner_text()
        assert "error" in (outcome.get_attribute("class") or "")
        assert row.locator("td.moved").inner_text() == "—"
        assert not page.locator("#register-start").is_disabled()   # the run is over: another may start
        with svc.client("admin") as c:
            run = c.get(f"/calibrations/{row.locator('td').nth(1).inner_text()}").json()
            assert run["state"] == "failed" and run["error"] in outcome.inner_text()
            assert c.get("/heads/ptu1/calibration").json()["id"] == before        # nothing activated
        assert pg.errors == [], pg.errors
    finally:
        pg.close()
        svc.sim.place_base(saved)


def test_a_viewer_sees_the_card_with_its_controls_disabled(browser, reg_service):
    pg = Page(browser, reg_service, "viewer")
    try:
        page = pg.open("calibration")
        page.wait_for_selector("#register-heads label[data-head='ptu1'] input")
        for sel in ("#register-start", "#register-stations", "#register-activate",
                    "#register-heads label[data-head='ptu1'] input"):
            assert page.locator(sel).is_disabled(), sel
        assert "admin" in page.locator("#register-start").get_attribute("title")
        assert pg.errors == [], pg.errors
    finally:
        pg.close()
