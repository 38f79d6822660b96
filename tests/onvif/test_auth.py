"""Who may do what: WS-UsernameToken digests against [[onvif.users]], roles, loopback-only without users.

Every refused command is also checked not to have moved the head (the simulator's own counters).
"""

from __future__ import annotations

import asyncio
import os
import time
from datetime import datetime, timedelta, timezone

import httpx
import pytest
from zeep.exceptions import Fault

from tests.onvif.conftest import NS, PASSWORD, USER, VIEWER, VIEWER_PASSWORD, arun, envelope, fault_codes

MOVE = '<tptz:RelativeMove><tptz:ProfileToken>{h}</tptz:ProfileToken><tptz:Translation>' \
       '<tt:PanTilt x="0.01" y="0"/></tptz:Translation></tptz:RelativeMove>'


@pytest.fixture(scope="module")
def dev(tmp_path_factory):
    from tests.onvif.conftest import serving
    with serving(tmp_path_factory.mktemp("auth")) as start:
        yield start(camera=False)


def still(dev, before, wait=0.3):
    time.sleep(wait)
    assert dev.true_steps() == before, "a refused request moved the head"


def test_no_token_wrong_password_and_unknown_user_are_refused(dev):
    before = dev.true_steps()
    for user, pw in ((None, None), (USER, "wrong-password"), ("mallory", PASSWORD)):
        status, root = dev.soap(MOVE.format(h=dev.head), user, pw)
        # nothing presented: HTTP Digest's 401 challenge (a UsernameToken that fails stays a 400 fault)
        assert status == (401 if user is None else 400), (user, status)
        assert fault_codes(root) == ["Sender", "NotAuthorized"], (user, fault_codes(root))
        reason = root.findtext("s:Body/s:Fault/s:Reason/s:Text", namespaces=NS)
        assert ("needs a WS-UsernameToken" in reason) if user is None else ("not valid" in reason)
    still(dev, before)

    async def wrong_client():
        cam = dev.camera(USER, "wrong-password")
        try:
            dm = await cam.create_devicemgmt_service()
            with pytest.raises(Fault) as e:
                await dm.GetDeviceInformation()
            assert [q.localname for q in e.value.subcodes] == ["NotAuthorized"]
            # what a client may ask before it can authenticate: the clock, to fix its skew
            t = await dm.GetSystemDateAndTime()
            assert t.UTCDateTime.Date.Year == datetime.now(timezone.utc).year
        finally:
            await cam.close()
    arun(wrong_client)


def test_a_replayed_request_is_refused_and_moves_nothing(dev):
    h = dev.head
    nonce, created = os.urandom(16), datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    before = dev.true_steps()
    status, _ = dev.soap(MOVE.format(h=h), nonce=nonce, created=created)
    assert status == 200
    dev.live.wait_idle(h)
    once = dev.true_steps()
    assert once[0] != before[0]
    status, root = dev.soap(MOVE.format(h=h), nonce=nonce, created=created)
    assert status == 400 and fault_codes(root) == ["Sender", "NotAuthorized"]
    assert "already used" in root.findtext("s:Body/s:Fault/s:Reason/s:Text", namespaces=NS)
    still(dev, once)


def test_a_retried_ws_addressing_message_is_done_once(dev):
    """A client resending the same wsa:MessageID (with a fresh token) gets the core's Duplicate, not a second move."""
    h = dev.head
    mid = '<wsa:MessageID xmlns:wsa="http://www.w3.org/2005/08/addressing">urn:uuid:3b2f0c1e-retry</wsa:MessageID>'
    status, _ = dev.soap(MOVE.format(h=h), extra_header=mid)
    assert status == 200
    dev.live.wait_idle(h)
    once = dev.true_steps()
    status, root = dev.soap(MOVE.format(h=h), extra_header=mid)
    assert status == 400 and fault_codes(root) == ["Sender", "InvalidArgVal", "Duplicate"]
    still(dev, once)


def test_a_token_from_outside_the_clock_window_is_refused(dev):
    before = dev.true_steps()
    stale = (datetime.now(timezone.utc) - timedelta(minutes=10)).strftime("%Y-%m-%dT%H:%M:%SZ")
    status, root = dev.soap(MOVE.format(h=dev.head), created=stale)
    assert status == 400 and "clock" in root.findtext("s:Body/s:Fault/s:Reason/s:Text", namespaces=NS)
    still(dev, before)


def test_a_viewer_reads_but_neither_moves_nor_stops(dev):
    h = dev.head
    status, root = dev.soap(f"<tptz:GetStatus><tptz:ProfileToken>{h}</tptz:ProfileToken></tptz:GetStatus>",
                            VIEWER, VIEWER_PASSWORD)
    assert status == 200 and root.find("s:Body/tptz:GetStatusResponse/tptz:PTZStatus", NS) is not None
    before = dev.true_steps()
    for body in (MOVE.format(h=h), f"<tptz:Stop><tptz:ProfileToken>{h}</tptz:ProfileToken></tptz:Stop>",
                 f"<tptz:SetPreset><tptz:ProfileToken>{h}</tptz:ProfileToken></tptz:SetPreset>"):
        status, root = dev.soap(body, VIEWER, VIEWER_PASSWORD)
        assert status == 400 and fault_codes(root) == ["Sender", "NotAuthorized"]
        assert "operator role" in root.findtext("s:Body/s:Fault/s:Reason/s:Text", namespaces=NS)
    still(dev, before)
    assert dev.control.presets(h) == []


def test_without_users_only_loopback_clients_are_served(dev):
    """The same app with no [[onvif.users]]: a client on this machine needs no token, any other is refused."""
    from pantilt_service.onvif.app import create_onvif_app
    app = create_onvif_app(dev.control, dev.onvif.device, users=[])
    body = envelope(f"<tptz:GetStatus><tptz:ProfileToken>{dev.head}</tptz:ProfileToken></tptz:GetStatus>", None)
    from lxml import etree

    async def ask(client):
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app, client=client),
                                     base_url="http://127.0.0.1") as c:   # (a loopback Host: see tests/onvif/test_edge.py)
            r = await c.post("/onvif/ptz_service", content=body)
            return r.status_code, etree.fromstring(r.content)
    status, root = asyncio.run(ask(("127.0.0.1", 40000)))
    assert status == 200 and root.find("s:Body/tptz:GetStatusResponse", NS) is not None
    status, root = asyncio.run(ask(("192.0.2.7", 40000)))
    assert status == 400 and fault_codes(root) == ["Sender", "NotAuthorized"]
    assert "only clients on its own machine" in root.findtext("s:Body/s:Fault/s:Reason/s:Text", namespaces=NS)
