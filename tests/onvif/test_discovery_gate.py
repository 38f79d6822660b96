"""WS-Discovery is no reflector (issue 20): only this host's networks are answered, at a bounded rate.

The probes are real datagrams to a real listener; one comes from this machine's own non-loopback
address, which the gate of a host without that network must not answer.
"""

import socket

from lxml import etree

from pantilt_service.onvif.discovery import DiscoveryServer, Responder, device_uuid, local_ip_for
from pantilt_service.onvif.discovery_gate import PER_SOURCE_BURST, SourceGate, parse_routes
from tests.onvif.test_discovery import SCOPES, probe


def listener(gate=None, host="127.0.0.1") -> DiscoveryServer:
    srv = DiscoveryServer(Responder(device_uuid("gate"), SCOPES, lambda ip: f"http://{ip}:8080/onvif/device_service"),
                          host=host, port=0, **({} if gate is None else {"gate": gate}))
    srv.start()
    return srv


def answers(addr, data: bytes, n: int = 1, source: str = "127.0.0.1", timeout: float = 0.4) -> list[bytes]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((source, 0))
        s.settimeout(timeout)
        for _ in range(n):
            s.sendto(data, addr)
        out = []
        try:
            while True:
                out.append(s.recvfrom(65536)[0])
        except socket.timeout:
            return out


def this_hosts_address() -> str:
    ip = local_ip_for("192.0.2.1", "127.0.0.1")   # the address a packet to the network would leave from
    assert not ip.startswith("127."), "this test needs a non-loopback IPv4 address on the machine"
    return ip


def test_a_probe_from_a_source_off_this_hosts_networks_gets_nothing():
    ip = this_hosts_address()
    # the same datagram from the same address: answered by a host on that network, not by one without it
    on = listener(host="0.0.0.0")
    off = listener(SourceGate(networks=lambda: []), host="0.0.0.0")
    try:
        got = answers((ip, on.address[1]), probe(), source=ip)
        assert len(got) == 1 and etree.fromstring(got[0]) is not None
        assert answers((ip, off.address[1]), probe(), source=ip) == []
        assert off.gate.refused_sources == 1
        # loopback stays answered by both (the kernel drops 127/8 arriving from outside)
        assert len(answers(("127.0.0.1", off.address[1]), probe())) == 1
    finally:
        on.stop()
        off.stop()


def test_an_allow_list_admits_a_network_beyond_this_hosts():
    ip = this_hosts_address()
    srv = listener(SourceGate(networks=lambda: [], allow=[f"{ip}/32"]), host="0.0.0.0")
    try:
        assert len(answers((ip, srv.address[1]), probe(), source=ip)) == 1
    finally:
        srv.stop()


def test_answers_to_one_source_are_rate_limited_and_their_size_is_bounded():
    srv = listener()
    try:
        data = probe()
        got = answers(srv.address, data, n=20)
        assert 1 <= len(got) <= PER_SOURCE_BURST + 1, len(got)     # 20 probes in a burst: a few answers
        ratio = len(got[0]) / len(data)
        assert ratio < 4.0, f"an answer is {len(got[0])} bytes for a {len(data)}-byte probe ({ratio:.1f}x)"
    finally:
        srv.stop()


def test_the_hosts_networks_are_its_on_link_routes_not_the_default_route():
    lines = ["eth0\t00000000\t010200C0\t0003\t0\t0\t0\t00000000\t0\t0\t0",      # default via 192.0.2.1
             "eth0\t000200C0\t00000000\t0001\t0\t0\t0\t00FFFFFF\t0\t0\t0",      # 192.0.2.0/24 on-link
             "eth0\t0010A8C0\t00000000\t0001\t0\t0\t0\t00F0FFFF\t0\t0\t0",      # 192.168.16.0/20 (a secondary)
             "tun0\t00000000\t00000000\t0001\t0\t0\t0\t00000000\t0\t0\t0",      # default on a tunnel: not local
             "eth1\t00000A0A\t00000000\t0000\t0\t0\t0\t0000FFFF\t0\t0\t0",      # down
             "garbage"]
    assert [str(n) for n in parse_routes(lines)] == ["192.0.2.0/24", "192.168.16.0/20"]
    gate = SourceGate(networks=lambda: parse_routes(lines))
    assert gate.local("192.0.2.77") and gate.local("192.168.31.2") and gate.local("169.254.10.1")
    assert not gate.local("192.168.32.1") and not gate.local("8.8.8.8") and not gate.local("not an ip")


def test_a_probe_without_a_message_id_is_not_answered_and_the_smallest_answered_one_gains_under_5x():
    from pantilt_service.onvif.device import SCOPES as DEVICE_SCOPES
    from pantilt_service.onvif.discovery import WSA04, WSD
    r = Responder(device_uuid("size"), DEVICE_SCOPES, lambda ip: f"http://{ip}:8080/onvif/device_service")
    bare = (f'<s:Envelope xmlns:s="http://www.w3.org/2003/05/soap-envelope" xmlns:d="{WSD}"><s:Body><d:Probe/>'
            '</s:Body></s:Envelope>').encode()
    assert r.reply(bare, "192.0.2.10") is None
    smallest = bare.replace(b"<s:Body>", f'<s:Header><a:MessageID xmlns:a="{WSA04}">x</a:MessageID></s:Header>'
                                         "<s:Body>".encode())
    answer = r.reply(smallest, "192.0.2.10")
    assert answer is not None and len(answer) < 5 * len(smallest), (len(smallest), len(answer))
