"""ONVIF test fixtures: the simulator, the real REST app and the ONVIF device on loopback, and the
third-party client NVRs use (onvif-zeep-async's ``ONVIFCamera`` with the WSDLs it ships).

- ``onvif_factory(protocol="flir-ptu", users=USERS, **onvif) -> Device``: ``.sim``, ``.live`` (the REST
  service, see tests/harness.py), ``.onvif`` (the OnvifServer), ``.port``, ``.head``,
  ``.control``, ``.camera(user, password)`` (an ONVIFCamera, to be used inside ``arun``).
- ``arun(coro_fn, *args)``: run an async test body on a fresh event loop.
Everything started is stopped at teardown.
"""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import dataclass

import pytest

from tests.harness import Live, harness, truth_result

USER, PASSWORD = "nvr", "nvr-operator-pw"
VIEWER, VIEWER_PASSWORD = "watcher", "watcher-viewer-pw"
USERS = ((USER, PASSWORD, "operator"), (VIEWER, VIEWER_PASSWORD, "viewer"))


NS = {"s": "http://www.w3.org/2003/05/soap-envelope", "tt": "http://www.onvif.org/ver10/schema",
      "tptz": "http://www.onvif.org/ver20/ptz/wsdl", "ter": "http://www.onvif.org/ver10/error",
      "pt": "urn:pantilt:onvif"}


def envelope(body: str, user: str | None = USER, password: str | None = PASSWORD, *, nonce: bytes | None = None,
             created: str | None = None, extra_header: str = "") -> str:
    """A SOAP 1.2 envelope around ``body`` (prefixes tptz, tt, trt, tds bound), signed with a digest."""
    import base64
    import os
    from datetime import datetime, timezone

    from pantilt_service.onvif.wsse import password_digest
    header = ""
    if user is not None:
        nonce = os.urandom(16) if nonce is None else nonce
        created = created or datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
        header = ('<s:Header><wsse:Security xmlns:wsse="http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-'
                  'wssecurity-secext-1.0.xsd" xmlns:wsu="http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-'
                  f'wssecurity-utility-1.0.xsd"><wsse:UsernameToken><wsse:Username>{user}</wsse:Username>'
                  '<wsse:Password Type="http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-username-token-'
                  f'profile-1.0#PasswordDigest">{password_digest(nonce, created, password)}</wsse:Password>'
                  f'<wsse:Nonce>{base64.b64encode(nonce).decode()}</wsse:Nonce><wsu:Created>{created}</wsu:Created>'
                  '</wsse:UsernameToken></wsse:Security></s:Header>')
    if extra_header:
        header = (header[:-len("</s:Header>")] if header else "<s:Header>") + extra_header + "</s:Header>"
    return ('<?xml version="1.0" encoding="UTF-8"?><s:Envelope xmlns:s="http://www.w3.org/2003/05/soap-envelope" '
            'xmlns:tt="http://www.onvif.org/ver10/schema" xmlns:tptz="http://www.onvif.org/ver20/ptz/wsdl" '
            'xmlns:trt="http://www.onvif.org/ver10/media/wsdl" xmlns:tds="http://www.onvif.org/ver10/device/wsdl">'
            f'{header}<s:Body>{body}</s:Body></s:Envelope>')


def fault_codes(root) -> list[str]:
    """[code, subcode, subsubcode...] of a fault envelope, local names ("Sender", "InvalidArgVal", ...)."""
    out, node = [], root.find("s:Body/s:Fault/s:Code", NS)
    while node is not None:
        out.append(node.findtext("s:Value", namespaces=NS).split(":")[-1])
        node = node.find("s:Subcode", NS)
    return out


def arun(fn, *args, timeout: float = 60.0):
    return asyncio.run(asyncio.wait_for(fn(*args), timeout))


@dataclass
class Device:
    sim: object
    live: Live
    onvif: object
    head: str

    @property
    def port(self) -> int:
        return self.onvif.port

    @property
    def control(self):
        return self.live.app.state.control

    def camera(self, user: str | None = USER, password: str | None = PASSWORD, **kw):
        from onvif import ONVIFCamera
        return ONVIFCamera("127.0.0.1", self.port, user, password, **kw)

    def true_steps(self):
        return self.sim.true_steps()

    def soap(self, body: str, user: str | None = USER, password: str | None = PASSWORD, *, nonce: bytes | None = None,
             created: str | None = None, path: str = "ptz_service", raw: bytes | None = None, extra_header: str = ""):
        """POST a SOAP 1.2 request (``body``: the operation element) with a UsernameToken digest:
        (HTTP status, the parsed response envelope)."""
        import httpx
        from lxml import etree
        data = raw if raw is not None else envelope(body, user, password, nonce=nonce, created=created,
                                                    extra_header=extra_header).encode()
        r = httpx.post(f"http://127.0.0.1:{self.port}/onvif/{path}", content=data, timeout=30,
                       headers={"Content-Type": "application/soap+xml; charset=utf-8"})
        return r.status_code, etree.fromstring(r.content)

    def upload_truth(self) -> str:
        """The simulator rig's true model as the head's active calibration (as tests/service/test_api.py does)."""
        result = truth_result(self.sim, self.head)
        r = self.live.client.put(f"/heads/{self.head}/calibration", json=result)
        assert r.status_code == 200, r.text
        return r.json()["id"]


@contextlib.contextmanager
def serving(tmp_dir):
    """A factory ``start(protocol=..., users=..., fov_deg=..., **onvif) -> Device``; all stopped on exit."""
    with harness(tmp_dir) as h:
        def start(protocol: str = "flir-ptu", users=USERS, fov_deg=None, camera=True, **onvif) -> Device:
            def configure(config):
                if fov_deg is not None:
                    config.heads[0].fov_deg = fov_deg
            stack = h.stack((protocol,), camera=camera, onvif={"users": users, **onvif}, configure=configure)
            return Device(stack.sim, stack.live, stack.onvif, stack.head)
        yield start


@pytest.fixture
def onvif_factory(tmp_path):
    with serving(tmp_path) as start:
        yield start


@pytest.fixture(scope="module")
def device(tmp_path_factory):
    """One simulated FLIR head with REST and ONVIF, shared by a module's tests (they leave it idle)."""
    with serving(tmp_path_factory.mktemp("onvif")) as start:
        yield start()
