"""The fleet front's dashboard in headless Chromium (issue 24): the hand-off for heads ``site:head`` on different
hosts, through the front's ``/targets/*`` routes, on real Mosquitto.

The stack is tests/mqtt/test_world.py's (one broker, three hosts: lab1 FLIR and lab2 Pelco-D in world "hall",
lab3 in a world of its own; each rig's truth its active calibration). Camera images stay on the hosts, so
on the front the hand-off takes numbers: a world point to look at, the pixels to triangulate.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from tests.dashboard.conftest import CHROMIUM_ARGS, MAX_SCREENSHOT_BYTES, SCREENSHOTS, chromium_path
from tests.mqtt.test_world import X, _floor_px, _idle, world  # noqa: F401  (world: the module's stack)

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def front_page(world):
    from playwright.sync_api import sync_playwright
    front, _ = world
    path = chromium_path()
    assert path, "Debian's chromium is missing (make test installs it)"
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1440, "height": 900})
        page.errors = []
        page.on("console", lambda m: page.errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: page.errors.append(str(e)))
        page.goto(front.url + "/#operate")
        page.wait_for_selector('#typed-heads .typed-head[data-head="lab3:ptu1"]')
        yield page
        browser.close()


def row(fid):
    return f'#typed-heads .typed-head[data-head="{fid}"]'


def test_the_fleet_pages_hand_off_looks_and_triangulates_with_heads_on_two_hosts(world, front_page):
    front, sites = world
    page = front_page
    a, b, lone = sites["lab1"], sites["lab2"], sites["lab3"]
    # no images here: no tiles, and nothing asked of the hosts' cameras
    assert page.locator(".handoff-tile").count() == 0 and not page.is_visible("#handoff-tiles")
    lone_before = lone.steps().tolist()
    page.uncheck(f"{row(lone.fid)} .typed-use")
    for k, x in zip("xyz", X):
        page.fill(f"#typed-world-{k}", str(x))
    page.click("#typed-look")
    page.wait_for_selector(f"{row(b.fid)} .typed-outcome >> text=turning to")
    for s in (a, b):
        _idle(front, s)
        miss = np.linalg.norm(np.array(s.pixel(X)) - s.rig.camera.K[:2, 2])
        assert miss <= _floor_px(s.rig) + 1e-6, (s.fid, miss)   # each centres X, the Pelco-D on its own host too
    assert lone.steps().tolist() == lone_before

    # the pixels where both see X (as their hosts' dashboards would show them): the front triangulates X
    for s in (a, b):
        u, v = s.pixel(X)
        page.fill(f"{row(s.fid)} .typed-u", f"{u:.3f}")
        page.fill(f"{row(s.fid)} .typed-v", f"{v:.3f}")
    for k in "xyz":
        page.fill(f"#typed-world-{k}", "")
    page.click("#typed-triangulate")
    page.wait_for_selector("#handoff-world")
    got = [float(page.input_value(f"#typed-world-{k}")) for k in "xyz"]
    assert np.allclose(got, X, atol=2e-3), got
    assert f"from {a.fid}, {b.fid}" in page.inner_text("#handoff-result")
    assert page.locator("#handoff-plan #plan-point").count() == 1
    assert page.locator("#handoff-plan .plan-cam").count() == 2
    shot = SCREENSHOTS / "fleet-handoff.png"
    page.locator("#handoff-card").screenshot(path=str(shot))
    if shot.stat().st_size > MAX_SCREENSHOT_BYTES:
        from PIL import Image
        with Image.open(shot) as im:
            im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(shot, optimize=True)

    assert page.errors == [], page.errors

    # a head of another world among them: the front refuses them all, says why, and nothing moves
    before = (a.steps().tolist(), b.steps().tolist(), lone.steps().tolist())
    page.check(f"{row(lone.fid)} .typed-use")
    page.click("#typed-look")
    page.wait_for_selector(".toast.error >> text=different world frames")
    time.sleep(0.3)   # a move would have started by now (the hosts poll at 8 Hz)
    assert (a.steps().tolist(), b.steps().tolist(), lone.steps().tolist()) == before
    assert [e for e in page.errors if "status of 422" not in e] == [], page.errors   # the refusal itself
