"""WS-Discovery (2005/04, as ONVIF uses it): answer Probe and Resolve on UDP 3702.

Discovery tools and NVRs multicast a ``Probe`` (optionally naming the types
they want, ``dn:NetworkVideoTransmitter``) to 239.255.255.250:3702; a matching
device answers ``ProbeMatches`` unicast to the sender, with its endpoint
reference (a stable ``urn:uuid:``), types, scopes and the device service
address. ``Resolve`` asks for one endpoint reference and gets ``ResolveMatches``.
Probes that don't match are not answered, as WS-Discovery has it. Hello and Bye are
not sent: they are multicast announcements, optional for a device that answers probes.

Requests go through the same hardened parser as the SOAP service, with a small size limit.
Only sources on this host's own networks (or an allow-list) are answered, at a bounded rate
(``discovery_gate.py``): an answer is several times its probe's size, and UDP sources can be forged.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import socket
import struct
import threading
import uuid

from lxml import etree

from .discovery_gate import SourceGate
from .faults import SoapFault
from .soap import NS, SOAP12, parse_envelope

log = logging.getLogger("pantilt.onvif")

PORT = 3702
GROUP = "239.255.255.250"
MAX_DATAGRAM = 8192

WSD = "http://schemas.xmlsoap.org/ws/2005/04/discovery"
WSA04 = "http://schemas.xmlsoap.org/ws/2004/08/addressing"
DN = "http://www.onvif.org/ver10/network/wsdl"
ANONYMOUS = "http://schemas.xmlsoap.org/ws/2004/08/addressing/role/anonymous"
RFC3986 = "http://schemas.xmlsoap.org/ws/2005/04/discovery/rfc3986"
STRCMP0 = "http://schemas.xmlsoap.org/ws/2005/04/discovery/strcmp0"

TYPES = ((DN, "NetworkVideoTransmitter"), (NS["tds"], "Device"))


def device_uuid(seed: str) -> str:
    """A stable endpoint reference for this service (the same across restarts for the same seed)."""
    return "urn:uuid:" + str(uuid.uuid5(uuid.NAMESPACE_URL, "pantilt-onvif:" + seed))


def _e(ns: str, name: str, text: str | None = None, **attrs) -> etree._Element:
    e = etree.Element(f"{{{ns}}}{name}", {k: str(v) for k, v in attrs.items()})
    if text is not None:
        e.text = text
    return e


def _types_match(wanted: etree._Element | None) -> bool:
    """Every QName the probe lists is one of ours (an absent or empty Types matches)."""
    if wanted is None or not (wanted.text or "").strip():
        return True
    ours = set(TYPES)
    for token in wanted.text.split():
        prefix, _, local = token.rpartition(":")
        ns = wanted.nsmap.get(prefix or None)
        if (ns, local) not in ours:
            return False
    return True


def _scopes_match(wanted: etree._Element | None, scopes: list[str]) -> bool:
    if wanted is None or not (wanted.text or "").strip():
        return True
    rule = (wanted.get("MatchBy") or RFC3986).strip()
    for w in wanted.text.split():
        if rule == STRCMP0:
            hit = w in scopes
        elif rule == RFC3986:
            w = w.rstrip("/")
            hit = any(s == w or s.startswith(w + "/") for s in scopes)
        else:
            return False
        if not hit:
            return False
    return True


class Responder:
    """Builds replies to discovery datagrams for one device: pure, no sockets."""

    def __init__(self, endpoint: str, scopes: list[str], xaddrs):
        self.endpoint = endpoint
        self.scopes = scopes
        self.xaddrs = xaddrs        # callable(local_ip) -> "http://IP:PORT/onvif/device_service"
        self.instance = 1
        self.message_number = 0

    def reply(self, data: bytes, local_ip: str) -> bytes | None:
        """The answer to ``data``, None when it is not a probe or resolve for this device."""
        try:
            env = parse_envelope(data, limit=MAX_DATAGRAM)
        except SoapFault as f:
            log.debug("onvif discovery: ignored a malformed datagram: %s", f.reason)
            return None
        op = etree.QName(env.operation)
        if op.namespace != WSD:
            return None
        message_id = self._header_text(env, "MessageID")
        if message_id is None:   # required by WS-Addressing (the answer relates to it); a bare probe is the
            return None          # smallest datagram to amplify, and no client sends one
        if op.localname == "Probe":
            if not (_types_match(env.operation.find(f"{{{WSD}}}Types"))
                    and _scopes_match(env.operation.find(f"{{{WSD}}}Scopes"), self.scopes)):
                return None
            return self._answer("ProbeMatches", "ProbeMatch", message_id, local_ip)
        if op.localname == "Resolve":
            addr = env.operation.find(f"{{{WSA04}}}EndpointReference/{{{WSA04}}}Address")
            if addr is None or (addr.text or "").strip() != self.endpoint:
                return None
            return self._answer("ResolveMatches", "ResolveMatch", message_id, local_ip)
        return None

    @staticmethod
    def _header_text(env, name: str) -> str | None:
        for ns in (WSA04, NS["wsa"]):
            h = env.header_block(ns, name)
            if h is not None and (h.text or "").strip():
                return h.text.strip()[:256]
        return None

    def _answer(self, action: str, item: str, relates_to: str | None, local_ip: str) -> bytes:
        self.message_number += 1
        root = etree.Element(f"{{{SOAP12}}}Envelope",
                             nsmap={"s": SOAP12, "a": WSA04, "d": WSD, "dn": DN, "tds": NS["tds"]})
        header = etree.SubElement(root, f"{{{SOAP12}}}Header")
        header.append(_e(WSA04, "Action", f"{WSD}/{action}"))
        header.append(_e(WSA04, "MessageID", "urn:uuid:" + str(uuid.uuid4())))
        if relates_to:
            header.append(_e(WSA04, "RelatesTo", relates_to))
        header.append(_e(WSA04, "To", ANONYMOUS))
        header.append(_e(WSD, "AppSequence", InstanceId=self.instance, MessageNumber=self.message_number))
        body = etree.SubElement(root, f"{{{SOAP12}}}Body")
        matches = etree.SubElement(body, f"{{{WSD}}}{action}")
        m = etree.SubElement(matches, f"{{{WSD}}}{item}")
        epr = etree.SubElement(m, f"{{{WSA04}}}EndpointReference")
        epr.append(_e(WSA04, "Address", self.endpoint))
        m.append(_e(WSD, "Types", "dn:NetworkVideoTransmitter tds:Device"))
        m.append(_e(WSD, "Scopes", " ".join(self.scopes)))
        m.append(_e(WSD, "XAddrs", self.xaddrs(local_ip)))
        m.append(_e(WSD, "MetadataVersion", "1"))
        return etree.tostring(root, xml_declaration=True, encoding="UTF-8")


def local_ip_for(peer: str, default: str) -> str:
    """The address of ours a reply to ``peer`` leaves from (a connected UDP socket sends nothing)."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect((peer, 9))
            return s.getsockname()[0]
    except OSError:
        return default


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, responder: Responder, host: str, gate: SourceGate):
        self.responder, self.host, self.gate = responder, host, gate
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data: bytes, addr):
        if len(data) > MAX_DATAGRAM or not self.gate.local(addr[0]):
            return
        local = self.host if self.host not in ("", "0.0.0.0") else local_ip_for(addr[0], "127.0.0.1")
        answer = self.responder.reply(data, local)
        if answer is not None and self.transport is not None and self.gate.admit(addr[0]):
            self.transport.sendto(answer, addr)


class DiscoveryServer:
    """The UDP listener, on its own thread and event loop.

    ``host`` is the ONVIF service's listen address: a loopback one gets a loopback-only
    listener (unicast probes; nothing on the network can reach a loopback service anyway);
    otherwise the socket listens on all interfaces on ``port`` and joins the multicast group.
    ``gate`` says who is answered, how often (default: :class:`SourceGate`, this host's networks).
    """

    def __init__(self, responder: Responder, host: str = "127.0.0.1", port: int = PORT,
                 gate: SourceGate | None = None):
        self.responder, self.host, self.port = responder, host, port
        self.gate = gate if gate is not None else SourceGate()
        self.address: tuple[str, int] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._sock = self._bind()
        self.address = self._sock.getsockname()[:2]

    def _loopback(self) -> bool:
        try:
            return self.host == "localhost" or ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False

    def _bind(self) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        try:
            if self._loopback():
                sock.bind(("127.0.0.1" if self.host == "localhost" else self.host, self.port))
            else:
                sock.bind(("", self.port))
                iface = socket.inet_aton(self.host if self.host not in ("", "0.0.0.0") else "0.0.0.0")
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                                struct.pack("4s4s", socket.inet_aton(GROUP), iface))
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        return sock

    def start(self) -> None:
        ready = threading.Event()

        def run():
            self._loop = asyncio.new_event_loop()
            self._loop.run_until_complete(self._loop.create_datagram_endpoint(
                lambda: _Protocol(self.responder, self.host, self.gate), sock=self._sock))
            ready.set()
            self._loop.run_forever()
            self._loop.close()
        self._thread = threading.Thread(target=run, name="onvif-discovery", daemon=True)
        self._thread.start()
        ready.wait(5)

    def stop(self) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread is not None:
            self._thread.join(5)
        self._sock.close()
