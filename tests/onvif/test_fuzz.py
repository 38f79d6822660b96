"""Hostile and broken SOAP: every answer is a SOAP fault below 500, memory stays bounded, and a Stop
(and a REST halt) sent while the endpoint is flooded with such requests is still served at once.
"""

from __future__ import annotations

import resource
import time

import httpx
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from lxml import etree

from tests.onvif.conftest import NS, envelope, fault_codes

S12 = 'xmlns:s="http://www.w3.org/2003/05/soap-envelope"'


def billion_laughs(levels=10) -> bytes:
    ents = '<!ENTITY lol0 "lol">' + "".join(f'<!ENTITY lol{i} "{("&lol%d;" % (i - 1)) * 10}">' for i in range(1, levels))
    return (f'<?xml version="1.0"?><!DOCTYPE s:Envelope [{ents}]><s:Envelope {S12}><s:Body>'
            f'<GetStatus xmlns="http://www.onvif.org/ver20/ptz/wsdl"><ProfileToken>&lol{levels - 1};</ProfileToken>'
            '</GetStatus></s:Body></s:Envelope>').encode()


def hostile(head: str) -> dict[str, bytes]:
    ok = envelope(f"<tptz:GetStatus><tptz:ProfileToken>{head}</tptz:ProfileToken></tptz:GetStatus>")
    return {
        "empty": b"",
        "not xml": b"hello, camera",
        "binary": bytes(range(256)) * 4,
        "truncated": ok.encode()[: len(ok) // 2],
        "unclosed": f"<s:Envelope {S12}><s:Body><a>".encode(),
        "billion laughs": billion_laughs(),
        "quadratic blowup": (f'<?xml version="1.0"?><!DOCTYPE x [<!ENTITY a "{"A" * 20000}">]>'
                             f'<s:Envelope {S12}><s:Body><x>{"&a;" * 2000}</x></s:Body></s:Envelope>').encode(),
        "external entity": (f'<?xml version="1.0"?><!DOCTYPE x [<!ENTITY e SYSTEM "file:///etc/passwd">]>'
                            f'<s:Envelope {S12}><s:Body><x>&e;</x></s:Body></s:Envelope>').encode(),
        "external entity over http": (f'<?xml version="1.0"?><!DOCTYPE x SYSTEM "http://192.0.2.1/evil.dtd">'
                                      f'<s:Envelope {S12}><s:Body/></s:Envelope>').encode(),
        "parameter entity": (f'<?xml version="1.0"?><!DOCTYPE x [<!ENTITY % p SYSTEM "file:///etc/passwd"> %p;]>'
                             f'<s:Envelope {S12}><s:Body/></s:Envelope>').encode(),
        "entity in utf-16": (f'<?xml version="1.0" encoding="UTF-16"?><!DOCTYPE x [<!ENTITY e SYSTEM '
                             f'"file:///etc/passwd">]><s:Envelope {S12}><s:Body><x>&e;</x></s:Body></s:Envelope>'
                             ).encode("utf-16"),
        "xinclude": (f'<s:Envelope {S12}><s:Body><x xmlns:xi="http://www.w3.org/2001/XInclude">'
                     '<xi:include href="file:///etc/passwd" parse="text"/></x></s:Body></s:Envelope>').encode(),
        "deep nesting": (f"<s:Envelope {S12}><s:Body>" + "<a>" * 5000 + "</a>" * 5000 + "</s:Body></s:Envelope>"
                         ).encode(),
        "many attributes": (f"<s:Envelope {S12}><s:Body><a " + " ".join(f'a{i}="{i}"' for i in range(3000)) +
                            "/></s:Body></s:Envelope>").encode(),
        "bad utf-8": f"<s:Envelope {S12}><s:Body><a>".encode() + b"\xff\xfe\xc3" + b"</a></s:Body></s:Envelope>",
        "soap 1.1": b'<e:Envelope xmlns:e="http://schemas.xmlsoap.org/soap/envelope/"><e:Body/></e:Envelope>',
        "not an envelope": b'<html><body>hi</body></html>',
        "two bodies": f"<s:Envelope {S12}><s:Body><a/></s:Body><s:Body><b/></s:Body></s:Envelope>".encode(),
        "empty body": f"<s:Envelope {S12}><s:Body/></s:Envelope>".encode(),
        "must understand": (f'<s:Envelope {S12}><s:Header><x:Y xmlns:x="urn:x" s:mustUnderstand="true"/></s:Header>'
                            '<s:Body><a/></s:Body></s:Envelope>').encode(),
        "unknown operation": envelope("<tptz:Teleport/>").encode(),
        "foreign operation": envelope('<x:Launch xmlns:x="urn:missiles"/>').encode(),
        "nan velocity": envelope(f'<tptz:ContinuousMove><tptz:ProfileToken>{head}</tptz:ProfileToken><tptz:Velocity>'
                                 '<tt:PanTilt x="NaN" y="0"/></tptz:Velocity></tptz:ContinuousMove>').encode(),
        "huge number": envelope(f'<tptz:AbsoluteMove><tptz:ProfileToken>{head}</tptz:ProfileToken><tptz:Position>'
                                f'<tt:PanTilt x="1e999" y="{"9" * 400}"/></tptz:Position></tptz:AbsoluteMove>').encode(),
        "no profile": envelope("<tptz:Stop/>").encode(),
        "bad duration": envelope(f'<tptz:ContinuousMove><tptz:ProfileToken>{head}</tptz:ProfileToken><tptz:Velocity>'
                                 '<tt:PanTilt x="0.1" y="0"/></tptz:Velocity><tptz:Timeout>PT99999999999999999999H'
                                 '</tptz:Timeout></tptz:ContinuousMove>').encode(),
        "bad space": envelope(f'<tptz:AbsoluteMove><tptz:ProfileToken>{head}</tptz:ProfileToken><tptz:Position>'
                              '<tt:PanTilt x="0" y="0" space="http://evil/"/></tptz:Position></tptz:AbsoluteMove>'
                              ).encode(),
        "huge body": b"<s:Envelope " + S12.encode() + b"><s:Body><a>" + b"A" * (2 << 20) + b"</a></s:Body></s:Envelope>",
    }


@pytest.fixture(scope="module")
def dev(tmp_path_factory):
    from tests.onvif.conftest import serving
    with serving(tmp_path_factory.mktemp("fuzz")) as start:
        yield start(camera=False)


_client = httpx.Client(timeout=10)


def post(dev, data: bytes, path="ptz_service", **kw):
    return _client.post(f"http://127.0.0.1:{dev.port}/onvif/{path}", content=data,
                        headers={"Content-Type": "application/soap+xml"}, **kw)


def assert_fault(r: httpx.Response, name: str = ""):
    assert r.status_code < 500, (name, r.status_code, r.text[:300])
    root = etree.fromstring(r.content)
    codes = fault_codes(root)
    assert codes and codes[0] in ("Sender", "Receiver", "VersionMismatch", "MustUnderstand"), (name, codes)
    assert b"root:" not in r.content, "the contents of /etc/passwd came back"
    return codes, root.findtext("s:Body/s:Fault/s:Reason/s:Text", namespaces=NS)


def test_every_hostile_body_gets_a_soap_fault_below_500(dev):
    before = dev.true_steps()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    seen = {}
    for name, data in hostile(dev.head).items():
        t0 = time.perf_counter()
        r = post(dev, data)
        seen[name] = assert_fault(r, name)
        assert time.perf_counter() - t0 < 2.0, f"{name} took {time.perf_counter() - t0:.2f} s"
    assert seen["billion laughs"][1].startswith("a SOAP message must not contain a document type declaration")
    assert seen["entity in utf-16"][0][:2] == ["Sender", "WellFormed"]
    assert seen["huge body"][0] == ["Sender", "InvalidArgs"]
    assert seen["soap 1.1"][0] == ["VersionMismatch"]
    assert seen["must understand"][0] == ["MustUnderstand"]
    assert seen["unknown operation"][1] == "optional action not implemented: Teleport"
    assert seen["nan velocity"][0] == ["Sender", "InvalidArgVal"]
    # a body that never ends, chunked with no Content-Length, is cut off at the limit too
    r = post(dev, (b"<s:Envelope>" + b"A" * 65536 for _ in range(64)))
    assert r.status_code == 413 and fault_codes(etree.fromstring(r.content)) == ["Sender", "InvalidArgs"]
    # GET and friends: a fault, not a framework error page
    r = httpx.get(f"http://127.0.0.1:{dev.port}/onvif/device_service", timeout=10)
    assert r.status_code == 405 and fault_codes(etree.fromstring(r.content))[0] == "Sender"
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    assert grown_mb < 64, f"peak memory grew {grown_mb:.0f} MB"
    time.sleep(0.2)
    assert dev.true_steps() == before


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.one_of(
    st.binary(max_size=600),
    st.text(alphabet="<>/=\"' &;:!?[]-sSabxmlnsEvelopBdyHaer", max_size=400).map(str.encode),
    st.builds(lambda op, x: envelope(f'<tptz:{op}><tptz:ProfileToken>ptu1</tptz:ProfileToken>'
                                     f'<tptz:Translation><tt:PanTilt x="{x}" y="{x}"/></tptz:Translation>'
                                     f'</tptz:{op}>').encode(),
              st.sampled_from(["RelativeMove", "AbsoluteMove", "GetStatus", "GotoPreset", "Stop"]),
              st.text(max_size=12).filter(lambda t: '"' not in t and "<" not in t and "&" not in t))))
def test_random_bodies_never_get_a_5xx(dev, data):
    assert_fault_or_answer(post(dev, data))


def assert_fault_or_answer(r):
    assert r.status_code < 500, r.text[:300]
    root = etree.fromstring(r.content)
    assert root.tag == "{http://www.w3.org/2003/05/soap-envelope}Envelope"


FLOOD = r"""
import sys, httpx
url, n = sys.argv[1], 0
bodies = [open(p, "rb").read() for p in sys.argv[2:]]
with httpx.Client(timeout=10) as c:
    while True:
        r = c.post(url, content=bodies[n % len(bodies)])
        n += 1
        if r.status_code >= 500:
            print("5xx", r.status_code, flush=True)
        elif n % 20 == 0:
            print("ok", n, flush=True)
"""


def test_stop_and_rest_halt_are_served_while_the_endpoint_is_flooded(dev, tmp_path):
    """Two other processes (as hostile clients are) flood the SOAP endpoint with bombs, huge and deep bodies."""
    import subprocess
    import sys
    h = dev.head
    files = []
    for i, body in enumerate((billion_laughs(), hostile(h)["huge body"], hostile(h)["deep nesting"],
                              b"garbage" * 1000)):
        files.append(tmp_path / f"b{i}")
        files[-1].write_bytes(body)
    flood = [subprocess.Popen([sys.executable, "-c", FLOOD, f"http://127.0.0.1:{dev.port}/onvif/ptz_service",
                               *map(str, files)], stdout=subprocess.PIPE, text=True) for _ in range(2)]
    try:
        for p in flood:       # both are hammering before the clock starts
            assert p.stdout.readline().startswith("ok"), "the flood did not start"
        results = []
        for how in ("onvif", "rest"):
            status, _ = dev.soap(f'<tptz:ContinuousMove><tptz:ProfileToken>{h}</tptz:ProfileToken><tptz:Velocity>'
                                 '<tt:PanTilt x="0.3" y="0"/></tptz:Velocity><tptz:Timeout>PT5S</tptz:Timeout>'
                                 '</tptz:ContinuousMove>')
            assert status == 200
            time.sleep(0.3)
            t0 = time.perf_counter()
            if how == "onvif":
                status, _ = dev.soap(f"<tptz:Stop><tptz:ProfileToken>{h}</tptz:ProfileToken></tptz:Stop>")
            else:
                status = dev.live.client.post(f"/heads/{h}/halt").status_code
            results.append((how, status, round(time.perf_counter() - t0, 3)))
            p = dev.true_steps()[0]
            time.sleep(0.3)
            assert abs(dev.true_steps()[0] - p) < 60, f"{how}: the head kept moving after the halt"
        # answered within a second (0.15 to 0.51 s seen with four test workers on the two cores beside the flood)
        for how, status, dt in results:
            assert status == 200 and dt < 1.0, results
    finally:
        for p in flood:
            p.kill()
    outputs = [p.communicate()[0] for p in flood]
    assert not any("5xx" in o for o in outputs), outputs
