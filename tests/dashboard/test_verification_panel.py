"""The Calibration view's verification card in headless Chromium: the history plotted against the threshold,
the drift verdicts, the schedules (edit, run now), and the head's card turning amber when it drifted.

Real service, real simulator (the half-size example rig with a quicker head, tests/small_rigs.py), verifications
run by the service itself."""

from __future__ import annotations

import re

import pytest

from tests.dashboard.conftest import RIG, Page, Running
from tests.dashboard.test_dashboard import wait_until

pytestmark = pytest.mark.timeout(180)


def small_rig_file(path):
    """The example rig at 640x480 (f = 550 px) with a quicker head, as a rig file."""
    text = RIG.read_text()
    text = re.sub(r"(?m)^width = .*$", "width = 640", text)
    text = re.sub(r"(?m)^height = .*$", "height = 480", text)
    text = re.sub(r"(?m)^K = .*$", "K = [[550.0, 0.0, 322.0], [0.0, 550.0, 239.0], [0.0, 0.0, 1.0]]", text)
    text = re.sub(r"(?m)^max_speed = .*$", "max_speed = 12000", text)
    text = re.sub(r"(?m)^acceleration = .*$", "acceleration = 48000", text)
    text = re.sub(r"(?m)^baudrate = .*$", "baudrate = 38400", text)
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def small_service(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("verification")
    running = Running(tmp, rigs={"ptu1": small_rig_file(tmp / "small.toml")})
    yield running
    running.close()


def verifications(c):
    return c.get("/heads/ptu1/verifications").json()


def run_schedule_and_wait(c, index=0):
    n = len(verifications(c))
    r = c.post(f"/heads/ptu1/schedules/{index}/run")
    assert r.status_code == 202, r.text
    wait_until(lambda: len(verifications(c)) > n, 40, what="the verification")
    wait_until(lambda: c.get("/heads/ptu1").json()["leased_by"] is None, 10, what="the lease to end")
    return verifications(c)[0]


def test_the_verification_card_plots_the_history_and_edits_and_runs_schedules(browser, small_service):
    from calibration.result import jsonable, result_from_model
    svc = small_service
    with svc.client("admin") as c:
        truth = jsonable(result_from_model(svc.sim.rig.model(), head="ptu1", rms_px=0.05, stations=25))
        assert c.put("/heads/ptu1/calibration", json=truth).status_code == 200
        put = c.put("/heads/ptu1/schedules", json=[{"kind": "verify", "every": "1h", "stations": 5, "drift_px": 1.0}])
        assert put.status_code == 200, put.text
        ok = run_schedule_and_wait(c)
        assert ok["verdict"] == "ok"
        svc.sim.disturb(camera_rotvec_deg=[0.0, 0.2, 0.0])
        drifted = run_schedule_and_wait(c)
        assert drifted["verdict"] == "drifted"

    pg = Page(browser, svc, "admin", width=1440, height=1000)
    try:
        page = pg.open("calibration")
        page.wait_for_selector("#verify-plot circle.verif.drifted")
        assert page.locator("#verify-plot circle.verif.ok").count() == 1
        assert page.locator("#verify-plot line.threshold").count() == 1
        assert "threshold 1 px" in page.locator("#verify-plot").text_content()
        # the threshold line sits at 1 px: below the drifted point, above the ok one
        y = {k: page.locator(f"#verify-plot circle.verif.{k}").first.bounding_box()["y"] for k in ("ok", "drifted")}
        line = page.locator("#verify-plot line.threshold").bounding_box()["y"]
        assert y["drifted"] < line < y["ok"]
        rows = page.locator("#verify-table tbody tr")
        assert rows.count() == 2 and "drifted" in rows.nth(0).inner_text() and "ok" in rows.nth(1).inner_text()
        assert "pan" in rows.nth(0).locator("td.drift").inner_text()       # the drift the detections imply
        assert page.inner_text("#verify-verdict").startswith("drifted")
        item = page.locator("#head-ptu1")
        assert "drifted" in (item.get_attribute("class") or "") and "drifted" in item.inner_text()
        border = item.evaluate("e => getComputedStyle(e).borderTopColor")
        assert border == "rgb(251, 191, 36)", border                      # amber (--warn)

        # edit the schedule: every 2h
        sched = page.locator("#schedule-table tbody tr[data-index='0']")
        assert "every 1h" in sched.inner_text()
        sched.locator("button", has_text="Edit").click()
        page.fill("#sf-value", "2h")
        page.click("#sf-save")
        page.wait_for_function("document.querySelector(\"#schedule-table tr[data-index='0']\")"
                               ".innerText.includes('every 2h')")
        with svc.client("admin") as c:
            assert c.get("/heads/ptu1/schedules").json()[0]["every"] == "2h"
        svc.sim.restore()
        page.locator("#schedule-table").scroll_into_view_if_needed()
        box = page.locator("#verify-card").bounding_box()
        top = page.evaluate("window.scrollY")
        pg.screenshot("verification", full_page=True, clip={"x": 0, "y": top + box["y"] - 60, "width": 1440,
                                                            "height": box["height"] + 80})

        # run now, from the page: a third point arrives by itself (events), ok again, and the card is no longer amber
        page.locator("#schedule-table tbody tr[data-index='0'] button", has_text="Run now").click()
        page.wait_for_function("document.querySelectorAll('#verify-plot circle.verif').length === 3", timeout=40000)
        page.wait_for_function("!document.getElementById('head-ptu1').classList.contains('drifted')", timeout=10000)
        assert page.locator("#verify-plot circle.verif.ok").count() == 2
        assert page.inner_text("#verify-verdict").startswith("ok")
        assert pg.errors == [], pg.errors
    finally:
        pg.close()
        svc.sim.restore()


def test_a_viewer_sees_the_card_but_cannot_change_or_run_schedules(browser, small_service):
    pg = Page(browser, small_service, "viewer")
    try:
        page = pg.open("calibration")
        page.wait_for_selector("#schedule-table tbody tr[data-index='0']")
        for sel in ("#verify-now", "#schedule-add", "#schedule-table button"):
            buttons = page.locator(sel)
            for i in range(buttons.count()):
                assert buttons.nth(i).is_disabled(), sel
        assert "admin" in page.locator("#verify-now").get_attribute("title")
        assert pg.errors == [], pg.errors
    finally:
        pg.close()
