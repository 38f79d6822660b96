"""WS-Discovery: a unicast Probe on loopback gets ProbeMatches naming the device service; others get silence."""

import socket
import uuid

import pytest
from lxml import etree

from pantilt_service.onvif.discovery import DN, WSA04, WSD, DiscoveryServer, Responder, device_uuid

S = "http://www.w3.org/2003/05/soap-envelope"
SCOPES = ["onvif://www.onvif.org/type/ptz", "onvif://www.onvif.org/name/pantilt",
          "onvif://www.onvif.org/Profile/Streaming"]


def probe(types="dn:NetworkVideoTransmitter", scopes=None, mid=None) -> bytes:
    mid = mid or f"uuid:{uuid.uuid4()}"
    t = f"<d:Types>{types}</d:Types>" if types is not None else ""
    sc = f"<d:Scopes>{scopes}</d:Scopes>" if scopes is not None else ""
    return (f'<s:Envelope xmlns:s="{S}" xmlns:a="{WSA04}" xmlns:d="{WSD}" xmlns:dn="{DN}"><s:Header>'
            f"<a:Action>{WSD}/Probe</a:Action><a:MessageID>{mid}</a:MessageID>"
            f"<a:To>urn:schemas-xmlsoap-org:ws:2005:04:discovery</a:To></s:Header>"
            f"<s:Body><d:Probe>{t}{sc}</d:Probe></s:Body></s:Envelope>").encode()


def resolve(address: str) -> bytes:
    return (f'<s:Envelope xmlns:s="{S}" xmlns:a="{WSA04}" xmlns:d="{WSD}"><s:Header>'
            f"<a:Action>{WSD}/Resolve</a:Action><a:MessageID>uuid:{uuid.uuid4()}</a:MessageID></s:Header>"
            f"<s:Body><d:Resolve><a:EndpointReference><a:Address>{address}</a:Address></a:EndpointReference>"
            f"</d:Resolve></s:Body></s:Envelope>").encode()


@pytest.fixture
def server():
    endpoint = device_uuid("test")
    srv = DiscoveryServer(Responder(endpoint, SCOPES, lambda ip: f"http://{ip}:8080/onvif/device_service"),
                          host="127.0.0.1", port=0)
    srv.start()
    yield srv, endpoint
    srv.stop()


def ask(addr, data: bytes, timeout=1.0) -> etree._Element | None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout)
        s.sendto(data, addr)          # addr is 127.0.0.1: nothing leaves this machine
        try:
            reply, _ = s.recvfrom(65536)
        except socket.timeout:
            return None
    return etree.fromstring(reply)


def test_a_probe_for_a_video_transmitter_is_answered_with_the_device_service(server):
    srv, endpoint = server
    assert srv.address[0] == "127.0.0.1"
    mid = f"uuid:{uuid.uuid4()}"
    r = ask(srv.address, probe(mid=mid))
    assert r is not None
    ns = {"s": S, "a": WSA04, "d": WSD}
    assert r.findtext("s:Header/a:Action", namespaces=ns) == f"{WSD}/ProbeMatches"
    assert r.findtext("s:Header/a:RelatesTo", namespaces=ns) == mid
    m = r.find("s:Body/d:ProbeMatches/d:ProbeMatch", ns)
    assert m.findtext("a:EndpointReference/a:Address", namespaces=ns) == endpoint
    assert m.findtext("d:XAddrs", namespaces=ns) == "http://127.0.0.1:8080/onvif/device_service"
    assert set(m.findtext("d:Scopes", namespaces=ns).split()) == set(SCOPES)
    assert "NetworkVideoTransmitter" in m.findtext("d:Types", namespaces=ns)
    # an untyped probe (ONVIF Device Manager sends some) and a matching scope are answered too
    assert ask(srv.address, probe(types=None)) is not None
    assert ask(srv.address, probe(scopes="onvif://www.onvif.org/name")) is not None


def test_probes_that_dont_match_and_garbage_get_no_answer_and_the_server_keeps_going(server):
    srv, endpoint = server
    assert ask(srv.address, probe(types="dn:Printer"), timeout=0.3) is None
    assert ask(srv.address, probe(scopes="onvif://www.onvif.org/name/other"), timeout=0.3) is None
    bomb = (b'<?xml version="1.0"?><!DOCTYPE l [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;&a;&a;">]>'
            b'<s:Envelope xmlns:s="http://www.w3.org/2003/05/soap-envelope"><s:Body>&b;</s:Body></s:Envelope>')
    for junk in (b"\x00\xff garbage", bomb, b"<a>" * 3000):
        assert ask(srv.address, junk, timeout=0.3) is None
    assert ask(srv.address, probe()) is not None


def test_resolve_answers_for_our_endpoint_only(server):
    srv, endpoint = server
    r = ask(srv.address, resolve(endpoint))
    assert r is not None and r.find(f"{{{S}}}Body/{{{WSD}}}ResolveMatches") is not None
    assert ask(srv.address, resolve(device_uuid("someone else")), timeout=0.3) is None


def test_listening_on_all_interfaces_answers_with_the_address_the_probe_came_to():
    # joined to the multicast group; the probe itself is sent unicast to loopback (nothing leaves the machine)
    srv = DiscoveryServer(Responder(device_uuid("any"), SCOPES, lambda ip: f"http://{ip}:8080/onvif/device_service"),
                          host="0.0.0.0", port=0)
    srv.start()
    try:
        r = ask(("127.0.0.1", srv.address[1]), probe())
        assert r is not None
        assert r.findtext(f".//{{{WSD}}}XAddrs") == "http://127.0.0.1:8080/onvif/device_service"
    finally:
        srv.stop()
