"""The dashboard's hand-off in headless Chromium, end to end, on two simulated heads in one world.

ptu1 (ptu-d46.toml) and side (pelco-d-side.toml) share the board's world; their truths are their active
calibrations. Click a world point in ptu1's live image: side turns to look along the ray and its image
shows the ray's curve through its distortion; a click on the point along that curve triangulates it,
every head turns to it (each centres it to within the click's precision), and the plan view draws the
point, its uncertainty ellipse and the rays.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from calibration import triangulation as tr
from calibration.result import result_from_model
from tests.dashboard.conftest import RIG, ROOT, Page, Running

SIDE = ROOT / "drivers" / "sim" / "rigs" / "pelco-d-side.toml"
X = np.array([0.55, 0.42, -0.35])       # in front of the board, seen by both heads


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    running = Running(tmp_path_factory.mktemp("handoff"), rigs={"ptu1": RIG, "side": SIDE})
    with running.client("admin") as c:
        for hid, sim in running.sims.items():
            res = result_from_model(sim.rig.model(), head=hid, rms_px=0.2, stations=20)
            r = c.put(f"/heads/{hid}/calibration", content=json.dumps(res, default=lambda a: a.tolist()),
                      headers={"Content-Type": "application/json"})
            assert r.status_code == 200, r.text
    yield running
    running.close()


def true_steps(two, hid):
    return np.array(two.sims[hid].head.steps(), float)


def truth_pixel(two, hid, world):
    return tr.pixels_at_steps(two.sims[hid].rig.model(), np.asarray(world, float)[None], true_steps(two, hid))[0]


def wait_still(two, hid, timeout=20.0):
    end = time.monotonic() + timeout
    last = None
    while time.monotonic() < end:
        s = true_steps(two, hid)
        if last is not None and (s == last).all():
            return s
        last = s
        time.sleep(0.4)
    raise AssertionError(f"{hid} kept moving")


def click_image(page, hid, pixel):
    box = page.evaluate("""(id) => { const img = document.querySelector(`#handoff-tile-${id} img`);
        const r = img.getBoundingClientRect();
        return {x: r.left, y: r.top, w: r.width, h: r.height, W: img.naturalWidth, H: img.naturalHeight}; }""", hid)
    page.mouse.click(box["x"] + pixel[0] / box["W"] * box["w"], box["y"] + pixel[1] / box["H"] * box["h"])


def tile_still_at(page, hid, steps):
    page.wait_for_function("([id, s]) => document.getElementById(`handoff-tile-${id}`).dataset.steps === s",
                           arg=[hid, f"{int(steps[0])},{int(steps[1])}"], timeout=15000)


def polyline_distance(points, p):
    a, b = points[:-1], points[1:]
    t = np.clip(np.einsum("ni,ni->n", p - a, b - a) / np.maximum(np.einsum("ni,ni->n", b - a, b - a), 1e-12), 0, 1)
    return float(np.min(np.linalg.norm(a + t[:, None] * (b - a) - p, axis=1)))


def test_hand_off_from_one_head_to_the_other_and_back(browser, two):
    p = Page(browser, two, "operator", width=1600, height=1500)
    try:
        page = p.open()
        page.wait_for_selector("#handoff-tile-side img")
        page.locator("#handoff-card").scroll_into_view_if_needed()
        for hid in ("ptu1", "side"):
            tile_still_at(page, hid, wait_still(two, hid))
        side_before = true_steps(two, "side")
        pa = truth_pixel(two, "ptu1", X)
        assert np.isfinite(pa).all() and 0 < pa[0] < 1280 and 0 < pa[1] < 960
        click_image(page, "ptu1", pa)

        # side turns to look along the ray, then draws it where it stands
        end = time.monotonic() + 15
        while (true_steps(two, "side") == side_before).all() and time.monotonic() < end:
            time.sleep(0.1)
        side_now = wait_still(two, "side")
        assert not (side_now == side_before).all(), "side did not turn to the ray"
        tile_still_at(page, "side", side_now)
        page.wait_for_selector("#handoff-tile-side polyline.epipolar", timeout=15000)
        pts = page.evaluate("""() => [...document.querySelectorAll('#handoff-tile-side polyline.epipolar')]
            .map((l) => l.getAttribute('points'))""")
        curve = np.array([[float(v) for v in q.split(",")] for line in pts for q in line.split()])
        pb = truth_pixel(two, "side", X)
        assert np.isfinite(pb).all() and 0 < pb[0] < 1280 and 0 < pb[1] < 960, pb
        # the point lies on the curve, to the click's rounding in ptu1's image
        assert polyline_distance(curve, pb) < 3.0
        assert page.locator("#handoff-plan .plan-ray.first").count() == 1

        # the click on the curve triangulates, and every head turns to the point
        click_image(page, "side", pb)
        page.wait_for_selector("#handoff-world", timeout=15000)
        text = page.inner_text("#handoff-world")
        world = np.array([float(v) for v in text.split("(")[1].split(")")[0].split(",")])
        assert np.linalg.norm(world - X) < 0.015, (world, X)
        assert page.locator("#plan-point").count() == 1 and page.locator("#plan-ellipse").count() == 1
        assert page.locator("#handoff-plan .plan-ray.obs").count() == 2
        time.sleep(0.5)
        for hid in ("ptu1", "side"):
            wait_still(two, hid)
            K = two.sims[hid].rig.camera.K
            miss = np.linalg.norm(truth_pixel(two, hid, X) - K[:2, 2])
            assert miss < 10.0, (hid, miss)
        for hid in ("ptu1", "side"):
            tile_still_at(page, hid, true_steps(two, hid))
        # each head marks where the point now is: its principal point
        for hid in ("ptu1", "side"):
            page.wait_for_selector(f"#handoff-tile-{hid} circle.handoff-target", timeout=10000)
            c = page.locator(f"#handoff-tile-{hid} circle.handoff-target")
            K = two.sims[hid].rig.camera.K
            drawn = [float(c.get_attribute("cx")), float(c.get_attribute("cy"))]
            assert np.abs(np.array(drawn) - K[:2, 2]).max() < 1.0, (hid, drawn)
        page.wait_for_timeout(300)
        # the clip of a full-page shot is in the page's coordinates, a bounding box in the (scrolled) viewport's
        box, (sx, sy) = page.locator("#handoff-card").bounding_box(), page.evaluate("[scrollX, scrollY]")
        p.screenshot("handoff", clip=dict(box, x=box["x"] + sx, y=box["y"] + sy), full_page=True)
        assert not p.errors, p.errors
    finally:
        p.close()
