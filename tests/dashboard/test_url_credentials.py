"""The dashboard never puts a token in a URL: event streams open with one-use tickets, the jog
socket carries its token inside; both still work, and the stream comes back after a drop.

Headless Chromium against the real service (tokens on) on the real simulator.
"""

from __future__ import annotations

import time

import pytest

pytestmark = pytest.mark.timeout(120)


def _wait(pred, timeout, what):
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_no_token_in_any_url_the_dashboard_opens(page_factory, service):
    token = service.tokens["operator"]
    pg = page_factory("operator")
    urls: list[str] = []
    pg.page.on("request", lambda r: urls.append(r.url))
    pg.page.on("websocket", lambda ws: urls.append(ws.url))
    page = pg.open()
    page.wait_for_selector("#service-state.ok", timeout=10000)
    # jog over the socket: the token goes in its messages
    p0 = service.true_steps()[0]
    right = page.locator('#jog-pad [data-jog="1,0"]').bounding_box()
    page.mouse.move(right["x"] + right["width"] / 2, right["y"] + right["height"] / 2)
    page.mouse.down()
    page.wait_for_timeout(700)
    page.mouse.up()
    _wait(lambda: not service.sim.head.moving(), 3, "the head to stop")
    assert abs(service.true_steps()[0] - p0) > 10, "the jog did not move the head"   # (its sign: view_signs)
    assert "WebSocket" in page.inner_text("#jog-channel")
    streams = [u for u in urls if "/api/v1/events" in u]
    assert streams and all("ticket=" in u for u in streams), streams
    assert any(u.startswith("ws://") and "/jog" in u for u in urls), urls
    leaked = [u for u in urls if token in u or "token=" in u]
    assert not leaked, leaked
    assert pg.errors == []


def test_the_event_stream_reopens_with_a_new_ticket_after_a_drop(page_factory, service):
    pg = page_factory("viewer")
    streams: list[str] = []
    pg.page.on("request", lambda r: streams.append(r.url) if "/api/v1/events" in r.url else None)
    page = pg.open()
    page.wait_for_selector("#service-state.ok", timeout=10000)
    assert len(streams) == 1
    # the service's side of the event stream's connection goes (a proxy's timeout, a restart): the spent
    # ticket can't reconnect, so the page asks a new one and resumes after the last event it saw
    dropped = 0
    for proto in list(service.server.server_state.connections):
        scope = getattr(proto, "scope", None) or {}
        if scope.get("path") == "/api/v1/events":
            proto.loop.call_soon_threadsafe(proto.transport.close)
            dropped += 1
    assert dropped >= 1   # (a stream of an earlier test's page may be among them)
    end = time.monotonic() + 15
    while len(streams) < 2:   # (Playwright delivers the page's events while it is called: wait_for_timeout)
        assert time.monotonic() < end, "the event stream did not reopen"
        page.wait_for_timeout(100)
    again = streams[-1]
    page.wait_for_selector("#service-state.ok", timeout=10000)
    first = streams[0]
    assert "since=" in again, again
    assert "ticket=" in again and again.split("ticket=")[1] != first.split("ticket=")[1]
