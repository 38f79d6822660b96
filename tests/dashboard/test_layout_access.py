"""The dashboard's layout and access in headless Chromium (issue 25): what fits on a 1280x720 screen, the
phone width (390 px), accessible names, tabs and panels, the heads list by keyboard, state shown by more
than colour. Takes the phone screenshots of docs/screenshots/ (the others are taken at 1440 px)."""

from __future__ import annotations

import pytest

from tests.dashboard.test_dashboard import wait_idle

pytestmark = pytest.mark.timeout(120)


def rect(page, sel):
    return page.evaluate("(s) => document.querySelector(s).getBoundingClientRect().toJSON()", sel)


def test_at_1280x720_the_pad_and_go_to_fit_and_hand_off_is_folded_and_follow_fits_at_360_and_1920(page_factory, service):
    wait_idle(service)
    pg = page_factory("operator", width=1280, height=720)
    page = pg.open()
    assert page.evaluate("scrollY") == 0
    for sel in ("#jog-pad", "#goto-form", "#goto-go", "#halt"):
        r = rect(page, sel)
        assert r["top"] >= 0 and r["bottom"] <= 720 and r["right"] <= 1280, (sel, r)
    # no calibrated pair of heads: the hand-off card is its title and why, not its tools
    page.wait_for_selector("#handoff-card.folded")
    assert not page.is_visible("#handoff-near")
    assert rect(page, "#handoff-card")["height"] < 90
    assert "two or more calibrated heads" in page.inner_text("#handoff-card")

    # the Follow panel, at a phone's width and a wide screen's: inside the page and its card, its controls named
    for width in (360, 1920):
        page.set_viewport_size({"width": width, "height": 800})
        widths = page.evaluate("[document.documentElement.scrollWidth, document.documentElement.clientWidth]")
        assert widths[0] <= widths[1], (width, widths)
        card = rect(page, "#track-card")
        assert card["left"] >= 0 and card["right"] <= width, (width, card)
        for sel in ("#follow-mode", "#follow-size", "#track-stop", "#track-plot", "#track-state"):
            r = rect(page, sel)
            assert r["left"] >= card["left"] and r["right"] <= card["right"] + 0.5, (width, sel, r, card)
    names = page.evaluate("""() => ['follow-mode', 'track-stop', 'follow-size', 'track-plot', 'track-state'].map((id) => {
        const e = document.getElementById(id);
        return [e.getAttribute('role'), e.getAttribute('aria-label') || e.textContent.trim()]; })""")
    assert names[0][1] == "Follow…" and names[1][1] == "Stop" and names[2][1] == "size of the target (px)", names
    assert names[3] == ["img", "the track's error from the hold pixel (px) and the head's rate (°/s) over the last 30 s"]
    assert names[4] == ["status", "no track"]
    assert pg.errors == []


def test_at_phone_width_nothing_overflows_the_tabs_read_and_tables_scroll_in_their_cards(page_factory, service):
    with service.client("admin") as c:   # a wide table to hold
        assert c.put("/heads/ptu1/schedules", json=[{"kind": "verify", "every": "6h", "stations": 7}]).status_code == 200
    pg = page_factory("admin", width=390, height=844)
    page = pg.open()
    for tab in ("operate", "calibration", "diagnostics"):
        page.click(f"#tab-{tab}")
        page.wait_for_selector(f"#view-{tab}:not([hidden])")
        if tab == "calibration":
            page.wait_for_selector("#schedule-table tbody tr >> text=every 6h")
        widths = page.evaluate("[document.documentElement.scrollWidth, document.documentElement.clientWidth]")
        assert widths[0] <= widths[1], (tab, widths)
        # whole words on each tab, none cut or squeezed
        for t in page.locator("#tabs [role=tab]").all():
            box = t.bounding_box()
            assert box["width"] >= 80 and box["x"] >= 0 and box["x"] + box["width"] <= 390, (tab, box)
            assert t.evaluate("e => e.scrollWidth <= e.clientWidth + 1")
        if tab == "operate":
            pg.screenshot("operate-phone", full_page=True)
        if tab == "calibration":
            # the schedule table is wider than the phone: it scrolls inside its card
            assert page.locator("#schedule-table").evaluate("e => e.scrollWidth > e.clientWidth")
            assert rect(page, "#schedule-table")["right"] <= rect(page, "#verify-card")["right"]
            pg.screenshot("calibration-phone")
    with service.client("admin") as c:
        assert c.put("/heads/ptu1/schedules", json=[]).status_code == 200
    assert pg.errors == []


def test_names_tabs_and_the_heads_list_serve_the_keyboard_and_screen_readers(page_factory, service):
    with service.client("operator") as c:
        assert c.post("/heads/ptu1/presets", json={"name": "door", "pan_deg": 1.0, "tilt_deg": 0.0}).status_code == 201
    pg = page_factory("admin")
    page = pg.open()
    page.wait_for_selector('#preset-list li[data-preset="door"]')
    named = [("button", "turn the view right"), ("button", "turn the view left"), ("button", "turn the view up"),
             ("button", "turn the view down"), ("button", "delete preset door"), ("combobox", "go-to unit"),
             ("combobox", "jog speed")]
    for role, name in named:
        assert page.get_by_role(role, name=name, exact=True).count() == 1, (role, name)
    # tabs: one selected, each controls its panel
    tabs = page.get_by_role("tab")
    assert tabs.count() == 3
    assert page.get_by_role("tab", name="Operate").get_attribute("aria-selected") == "true"
    assert page.get_by_role("tab", name="Calibration").get_attribute("aria-selected") == "false"
    page.get_by_role("tab", name="Operate").focus()
    page.keyboard.press("ArrowRight")
    assert page.get_by_role("tab", name="Calibration").get_attribute("aria-selected") == "true"
    panel = page.get_by_role("tabpanel")
    assert panel.count() == 1 and panel.get_attribute("id") == "view-calibration"
    assert panel.get_attribute("aria-labelledby") == "tab-calibration"
    # the paired range inputs each have their own name
    for name in ("pan range from (°)", "pan range to (°)", "tilt range from (°)", "tilt range to (°)"):
        assert page.get_by_role("spinbutton", name=name, exact=True).count() == 1, name
    page.get_by_role("tab", name="Calibration").click()
    page.keyboard.press("ArrowLeft")
    assert page.get_by_role("tab", name="Operate").get_attribute("aria-selected") == "true"

    # the heads list by keyboard: Tab reaches the heads, Enter selects one
    page.focus("#head-ptu1")
    page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.id") == "head-pelco1"
    page.keyboard.press("Enter")
    page.wait_for_function("document.getElementById('head-title').textContent.startsWith('pelco1')")
    # which head is selected is in words and a mark, not only the accent colour
    assert page.get_attribute("#head-pelco1", "aria-pressed") == "true"
    assert page.get_attribute("#head-ptu1", "aria-pressed") == "false"
    assert "selected" in page.get_attribute("#head-pelco1", "aria-label")
    assert page.locator("#head-pelco1 .sel-mark").count() == 1 and page.locator("#head-ptu1 .sel-mark").count() == 0
    page.keyboard.press("Space")   # Space selects too (and does not scroll the page)
    page.focus("#head-ptu1")
    page.keyboard.press(" ")
    page.wait_for_function("document.getElementById('head-title').textContent.startsWith('ptu1')")
    with service.client("operator") as c:
        assert c.delete("/heads/ptu1/presets/door").status_code == 204
    assert pg.errors == []
