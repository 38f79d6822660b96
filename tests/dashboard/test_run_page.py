"""The Calibration view's run card and form in headless Chromium, against the real service and simulator."""

from __future__ import annotations

import json

import pytest

from tests.dashboard.test_dashboard import move_api, wait_idle, wait_until

pytestmark = pytest.mark.timeout(120)


def test_the_run_form_fits_its_card_at_1440_px(page_factory, service):
    from calibration.result import result_from_model
    truth = result_from_model(service.sim.rig.model(), head="ptu1", rms_px=0.05, stations=60, method="truth")
    with service.client("admin") as c:   # the intrinsics choice then lists it, a long option
        cid = c.put("/heads/ptu1/calibration", json=truth).json()["id"]
    pg = page_factory("admin", width=1440, height=900)
    page = pg.open("calibration")
    page.wait_for_selector(f'#run-intrinsics option[value="{cid}"]', state="attached")
    card = page.locator("#run-form").locator("xpath=ancestor::div[contains(@class, 'card')][1]")
    c = card.bounding_box()
    pad = float(card.evaluate("e => parseFloat(getComputedStyle(e).paddingRight)"))
    controls = page.locator("#run-form input, #run-form select, #run-form button")
    assert controls.count() >= 8
    for i in range(controls.count()):
        el = controls.nth(i)
        b = el.bounding_box()
        what = el.get_attribute("id")
        assert b["x"] >= c["x"] + pad - 0.5, what
        assert b["x"] + b["width"] <= c["x"] + c["width"] - pad + 0.5, (what, b, c)
    # the two ends of a range sit side by side, equally wide
    lo, hi = page.locator("#run-pan-min").bounding_box(), page.locator("#run-pan-max").bounding_box()
    assert lo["y"] == hi["y"] and lo["width"] == pytest.approx(hi["width"], abs=1) and lo["width"] > 40
    assert pg.errors == []


def test_a_station_rejected_for_too_few_corners_shows_its_image_marked_rejected(page_factory, service):
    move_api(service, pan_deg=0.0, tilt_deg=0.0)
    pg = page_factory("admin")
    page = pg.open("calibration")
    # at pan -44 deg (the plan's 4th station) the camera sees only a few of the board's corners
    for sel, value in (("#run-pan-min", "-44"), ("#run-pan-max", "44"), ("#run-tilt-min", "-12"),
                       ("#run-tilt-max", "12"), ("#run-stations", "9")):
        page.fill(sel, value)
    page.uncheck("#run-activate")
    page.click("#run-start")
    page.wait_for_function("document.getElementById('run-id').textContent.startsWith('r-')")
    run_id = page.inner_text("#run-id")
    rejected = page.locator("#run-stations-grid .station.rejected").first
    rejected.wait_for(timeout=60000)
    page.wait_for_function("(() => { const i = document.querySelector('#run-stations-grid .station.rejected img');"
                           " return i && i.complete && i.naturalWidth > 0; })()", timeout=15000)
    assert rejected.locator(".badge").inner_text() == "rejected"
    index = int(rejected.get_attribute("data-index"))
    assert "fewer than" in rejected.get_attribute("title")
    with service.client("admin") as c:
        c.post(f"/calibrations/{run_id}/cancel")
        wait_until(lambda: c.get(f"/calibrations/{run_id}").json()["state"] not in ("queued", "running"), 30,
                   what="the run to end")
        wait_until(lambda: c.get("/heads/ptu1").json()["leased_by"] is None, 10, what="the lease to end")
        # the service kept the rejected station's image, and its event says it was rejected and why
        img = c.get(f"/calibrations/{run_id}/stations/{index}/image")
        assert img.status_code == 200 and img.content[:2] == b"\xff\xd8"
        events = [json.loads(ln[6:]) for ln in c.get(f"/calibrations/{run_id}/events").text.splitlines()
                  if ln.startswith("data: ")]
    ev = next(e for e in events if e.get("index") == index and e["type"] in ("station", "skipped"))
    assert ev["type"] == "skipped" and ev["rejected"] is True and 0 < ev["corners"] < 12
    assert "fewer than" in ev["reason"]
    assert ev["image_url"] == f"/api/v1/calibrations/{run_id}/stations/{index}/image"
    wait_idle(service)
    assert pg.errors == [], pg.errors
