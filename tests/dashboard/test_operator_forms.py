"""What the operator reads and types on the dashboard, in headless Chromium (issue 25): forms that offer only
what the service accepts, presets that ask before replacing and can be undone, the events as sentences, a
refused token said as such. Real service and simulator; what was (not) sent is read from the page's requests
and the service's own state."""

from __future__ import annotations

import pytest

from tests.dashboard.test_dashboard import move_api, wait_idle, wait_until

pytestmark = pytest.mark.timeout(120)


def requests_to(page, method, fragment):
    seen = []
    page.on("request", lambda r: seen.append(r.url) if r.method == method and fragment in r.url else None)
    return seen


def test_forms_offer_only_what_the_service_accepts(page_factory, service):
    with service.client("admin") as c:
        assert c.get("/heads/ptu1").json()["calibration"] is None
        refused = c.post("/heads/ptu1/calibrations", json={"stations": 5})
    assert refused.status_code == 422, refused.text   # the plan needs 9 stations at least
    pg = page_factory("admin")
    page = pg.open("calibration")
    starts = requests_to(page, "POST", "/calibrations")
    puts = requests_to(page, "PUT", "/schedules")

    # a run of fewer stations than a plan has is not offered
    page.fill("#run-stations", "5")
    page.click("#run-start")
    assert not page.evaluate("document.getElementById('run-stations').checkValidity()")
    assert "9" in page.evaluate("document.getElementById('run-stations').validationMessage")
    page.fill("#run-stations", "9")
    assert page.evaluate("document.getElementById('run-stations').checkValidity()")

    # nothing to verify yet: the button is off, and the card says why
    page.wait_for_selector("#verify-now")
    assert page.is_disabled("#verify-now")
    assert "calibration" in page.get_attribute("#verify-now", "title")
    assert "needs an active calibration" in page.inner_text("#verify-message")

    # a schedule: too often is refused on the page, with the reason
    page.click("#schedule-add")
    for too_often in ("1s", "4m", "2m30s"):
        page.fill("#sf-value", too_often)
        page.click("#sf-save")
        assert "5 minutes" in page.evaluate("document.getElementById('sf-value').validationMessage"), too_often
    page.fill("#sf-value", "fortnightly")
    page.click("#sf-save")
    assert "not an interval" in page.evaluate("document.getElementById('sf-value').validationMessage")
    # a verification has 5 to 9 stations; a calibration schedule 9 or more
    page.fill("#sf-value", "5m")
    page.fill("#sf-stations", "10")
    page.click("#sf-save")
    assert not page.evaluate("document.getElementById('sf-stations').checkValidity()")
    assert puts == []
    page.select_option("#sf-kind", "calibrate")
    assert page.evaluate("document.getElementById('sf-stations').checkValidity()")
    page.select_option("#sf-kind", "verify")
    page.fill("#sf-stations", "7")
    page.click("#sf-save")
    page.wait_for_selector("#schedule-table tbody tr >> text=every 5m")
    assert len(puts) == 1 and starts == []
    with service.client() as c:
        assert [s["every"] for s in c.get("/heads/ptu1/schedules").json()] == ["5m"]
        assert c.put("/heads/ptu1/schedules", json=[]).status_code == 200
    assert all("422" in e for e in pg.errors), pg.errors


def presets(service):
    with service.client() as c:
        return {p["name"]: (p["pan"]["steps"], p["tilt"]["steps"]) for p in c.get("/heads/ptu1/presets").json()}


def test_presets_ask_before_replacing_undo_a_delete_and_name_bad_names(page_factory, service):
    a = move_api(service, pan_deg=5.0, tilt_deg=0.0)
    pg = page_factory("operator")
    page = pg.open()
    posts = requests_to(page, "POST", "/presets")
    page.fill("#preset-name", "door")
    page.click("#preset-save")
    page.wait_for_selector('#preset-list li[data-preset="door"]')
    here_a = (a["pan"]["steps"], a["tilt"]["steps"])
    assert presets(service) == {"door": here_a}

    # the same name again: asked first, nothing replaced until confirmed
    b = move_api(service, pan_deg=-8.0, tilt_deg=3.0)
    page.fill("#preset-name", "door")
    page.click("#preset-save")
    assert "exists" in page.inner_text("#preset-message")
    assert page.inner_text("#preset-save") == "Replace"
    assert len(posts) == 1 and presets(service) == {"door": here_a}
    page.click("#preset-save")
    page.wait_for_selector(".toast >> text=replaced")
    here_b = (b["pan"]["steps"], b["tilt"]["steps"])
    assert presets(service) == {"door": here_b}

    # blank and too long: a message, no request, no silent cut
    page.fill("#preset-name", "   ")
    page.click("#preset-save")
    assert "name" in page.inner_text("#preset-message")
    page.fill("#preset-name", "x" * 65)
    page.click("#preset-save")
    assert "64" in page.inner_text("#preset-message") and "65" in page.inner_text("#preset-message")
    assert page.input_value("#preset-name") == "x" * 65
    assert len(posts) == 2 and set(presets(service)) == {"door"}

    # delete, then undo: back where it was
    page.click('#preset-list li[data-preset="door"] button[aria-label="delete preset door"]')
    page.wait_for_selector('#preset-list li[data-preset="door"]', state="detached")
    assert presets(service) == {}
    page.click(".toast button:has-text('Undo')")
    page.wait_for_selector('#preset-list li[data-preset="door"]')
    assert presets(service) == {"door": here_b}

    # labels of presets close together on the limits plot do not overlap
    with service.client("operator") as c:
        for name, pan in (("dock", -7.0), ("deck", -6.0), ("dune", -9.0)):
            assert c.post("/heads/ptu1/presets", json={"name": name, "pan_deg": pan, "tilt_deg": 3.0}).status_code == 201
    page.reload()
    page.wait_for_selector('#preset-list li[data-preset="dune"]')
    page.wait_for_function("document.querySelectorAll('#limits-plot path.preset').length === 4")
    boxes = page.evaluate("[...document.querySelectorAll('#limits-plot text.preset-label')].map(t => t.getBBox())"
                          ".map(b => [b.x, b.y, b.x + b.width, b.y + b.height])")
    assert len(boxes) >= 2
    boxes.append(page.evaluate("(b => [b.x, b.y, b.x + b.width, b.y + b.height])(document.getElementById('limits-pos').getBBox())"))
    for i, p in enumerate(boxes):   # nor over the head's own position (the last box)
        for q in boxes[i + 1:]:
            assert p[2] <= q[0] or q[2] <= p[0] or p[3] <= q[1] or q[3] <= p[1], (p, q)
    with service.client("operator") as c:
        for name in presets(service):
            assert c.delete(f"/heads/ptu1/presets/{name}").status_code == 204
    assert pg.errors == []


def test_the_events_table_reads_a_line_per_event(page_factory, service):
    at = move_api(service, pan_deg=2.0, tilt_deg=1.0)
    with service.client("operator") as c:
        assert c.post("/heads/ptu1/velocity", json={"pan_deg_s": 5.0, "timeout_s": 3.0}).status_code == 202
        wait_until(lambda: service.sim.head.moving(), 2.0, what="the move")
        assert c.post("/heads/ptu1/halt").status_code == 200
    wait_idle(service)
    pg = page_factory("viewer")
    page = pg.open("diagnostics")
    page.wait_for_selector("#events tbody tr >> text=stopped by HALT at pan")
    # in degrees, as the readout has them
    page.wait_for_selector(f"#events tbody tr >> text=arrived at pan {at['pan']['deg']:.2f}°, tilt {at['tilt']['deg']:.2f}°")
    details = page.locator("#events tbody tr td:nth-child(4)").all_inner_texts()
    assert details
    for text in details:
        for raw in ("event_id", "replayed", "_steps", "{", "["):
            assert raw not in text, text
    assert pg.errors == []


def test_a_wrong_token_is_said_so_on_the_button_and_the_status(page_factory, service):
    pg = page_factory(None)
    pg.context.add_init_script("sessionStorage.setItem('pantilt.token', 'not-a-token-of-this-service')")
    page = pg.page
    page.goto(service.url + "/")
    page.wait_for_selector("#token-dialog[open]")
    assert "did not accept" in page.inner_text("#token-reason")
    page.evaluate("document.getElementById('token-dialog').close()")
    page.wait_for_function("document.getElementById('service-state').textContent === 'token refused'")
    assert "refused" in page.inner_text("#token-button")
    assert "✓" not in page.inner_text("#token-button")
    # a good token then: the status and the button follow
    page.click("#token-button")
    page.fill("#token-input", service.tokens["operator"])
    page.click("#token-ok")
    page.wait_for_selector("#service-state.ok")
    assert page.inner_text("#token-button") == "Token ✓"
    assert page.inner_text("#service-state") == "live"
