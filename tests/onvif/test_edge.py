"""The ONVIF door on the one HTTP edge: ``pantilt demo``'s device (no users) against a web page on the
same machine and against a flood of one-byte connections, and a device with users reached by name.

The demo runs as an operator starts it, in a subprocess whose descriptors are limited
(RLIMIT_NOFILE), so that exhausting them takes a few hundred connections instead of a thousand.
"""

from __future__ import annotations

import re
import resource
import subprocess
import sys
import threading
import time

import httpx
import pytest
from lxml import etree

from tests.onvif.conftest import NS, envelope, fault_codes
from tests.service.test_slow_clients import _count_closed, _open_idle

NOFILE = 256        # the demo's descriptors: about 40 are its own (simulator, camera, database, listeners)
FLOOD = 400         # one-byte connections to the ONVIF port: more than the demo has descriptors
HEAD = "ptu1"

MOVE = envelope(f'<tptz:ContinuousMove><tptz:ProfileToken>{HEAD}</tptz:ProfileToken><tptz:Velocity>'
                '<tt:PanTilt x="0.5" y="0"/></tptz:Velocity></tptz:ContinuousMove>', None)


def _few_descriptors():
    resource.setrlimit(resource.RLIMIT_NOFILE, (NOFILE, NOFILE))


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from tests.conftest import ROOT
    db = tmp_path_factory.mktemp("edge-demo") / "demo.db"
    p = subprocess.Popen([sys.executable, "-m", "pantilt_service.cli", "demo", "--port", "0", "--onvif-port", "0",
                          "--no-mqtt", "--database", str(db)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, cwd=ROOT, preexec_fn=_few_descriptors)
    try:
        rest = onvif = None
        end = time.monotonic() + 40
        for line in p.stdout:
            if m := re.search(r"demo: http://127\.0\.0\.1:(\d+)/ ", line):
                rest = f"http://127.0.0.1:{m.group(1)}"
            if m := re.search(r"ONVIF device http://127\.0\.0\.1:(\d+)/", line):
                onvif = int(m.group(1))
            if rest and onvif:
                break
            assert time.monotonic() < end, "the demo did not start"
        assert rest and onvif, "the demo printed no addresses"
        threading.Thread(target=lambda: [None for _ in p.stdout], daemon=True).start()   # keep its pipe drained
        end = time.monotonic() + 20
        while True:
            try:
                if httpx.get(f"{rest}/api/v1/heads/{HEAD}", timeout=5).json().get("connected"):
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < end, "the demo's head did not connect"
            time.sleep(0.2)
        yield rest, onvif
    finally:
        p.terminate()
        p.wait(15)


def _position(rest: str) -> tuple[int, int]:
    s = httpx.get(f"{rest}/api/v1/heads/{HEAD}", timeout=5).json()
    return s["pan"]["steps"], s["tilt"]["steps"]


@pytest.mark.timeout(60)
def test_a_web_page_on_this_machine_cannot_move_the_demo_head_through_onvif(demo):
    """Issue 20: a text/plain POST (no CORS preflight) of a ContinuousMove envelope to the demo's device
    with ``Host: evil.example`` (a rebound name) was a 200, and the head ran 767 steps. REST answered 421."""
    rest, port = demo
    before = _position(rest)
    for headers, status in (({"Host": "evil.example", "Origin": "https://evil.example"}, 421),
                            ({"Host": f"127.0.0.1:{port}", "Origin": "https://evil.example"}, 403)):
        r = httpx.post(f"http://127.0.0.1:{port}/onvif/ptz_service", content=MOVE, timeout=10,
                       headers={"Content-Type": "text/plain", **headers})
        assert r.status_code == status, (headers, r.status_code, r.text[:300])
        root = etree.fromstring(r.content)   # a SOAP fault, as every refusal of this door
        assert fault_codes(root)[:2] == ["Sender", "NotAuthorized"]
    time.sleep(0.5)   # a move that got through would be well under way
    status = httpx.get(f"{rest}/api/v1/heads/{HEAD}", timeout=5).json()
    assert not status["moving"] and _position(rest) == before, "a web page moved the head through ONVIF"
    # an ONVIF client on this machine (no Origin, a loopback Host) is still served without users
    r = httpx.post(f"http://127.0.0.1:{port}/onvif/ptz_service", timeout=10,
                   content=envelope(f"<tptz:Stop><tptz:ProfileToken>{HEAD}</tptz:ProfileToken></tptz:Stop>", None),
                   headers={"Content-Type": "application/soap+xml"})
    assert r.status_code == 200 and etree.fromstring(r.content).find("s:Body/tptz:StopResponse", NS) is not None


@pytest.mark.timeout(90)
def test_a_flood_of_one_byte_connections_to_onvif_leaves_descriptors_for_a_rest_halt(demo):
    """Issue 20: the ONVIF listener had no slow-client guards, so one-byte connections that never finish
    their request held a descriptor each until the process had none, and a REST halt could not connect."""
    from pantilt_service.edge import connections
    rest, port = demo
    flood = _open_idle(port, FLOOD, start=b"P")
    try:
        time.sleep(0.5)
        # beyond the ones that may wait, each new connection closed the oldest waiting one
        assert _count_closed(flood) >= FLOOD - connections.MAX_IDLE - 5
        t0 = time.monotonic()
        r = httpx.post(f"{rest}/api/v1/heads/{HEAD}/halt", timeout=5)
        assert r.status_code == 200 and r.json() == {"halted": True}
        assert time.monotonic() - t0 < 1.0
    finally:
        for s in flood:
            s.close()


def test_with_users_a_device_reached_by_its_name_is_served():
    """The Host and Origin rules are for a device without credentials: with [[onvif.users]] an NVR may
    reach it under any name (and from a page of its own)."""
    import asyncio

    from pantilt_service.onvif.app import Device, create_onvif_app
    from pantilt_service.onvif.wsse import User
    device = Device(port=8080, rest_port=8000, host="0.0.0.0", endpoint="urn:uuid:5f1d0c3e-0000-4000-8000-000000000001")
    body = envelope("<tds:GetSystemDateAndTime/>", None)   # answered before authentication, as ONVIF has it

    async def ask(users):
        app = create_onvif_app(None, device, users)
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app, client=("127.0.0.1", 40000)),
                                     base_url="http://camera-7.site.example") as c:
            r = await c.post("/onvif/device_service", content=body,
                             headers={"Content-Type": "application/soap+xml", "Origin": "https://nvr.example"})
            return r.status_code, etree.fromstring(r.content)
    status, root = asyncio.run(ask([User("nvr", "nvr-operator-pw", "operator")]))
    assert status == 200 and root.find("s:Body/tds:GetSystemDateAndTimeResponse",
                                       {**NS, "tds": "http://www.onvif.org/ver10/device/wsdl"}) is not None
    status, root = asyncio.run(ask([]))   # the same device without users: a name not its own is refused
    assert status == 421 and fault_codes(root)[:2] == ["Sender", "NotAuthorized"]
