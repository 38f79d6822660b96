"""Who a WS-Discovery answer may go to, and how often: the device must not be a reflector.

A ProbeMatches is several times the size of the Probe that asked for it, and UDP's source address
is whatever the sender wrote, so a device that answers anyone amplifies floods at whoever a spoofer
names. The gate answers only:

- **sources on one of this host's own networks**: the on-link routes of its interfaces (Linux's
  ``/proc/net/route``: every address's subnet, secondaries included, without the default route),
  the loopback network (lo's; the kernel drops 127/8 arriving from outside) and the IPv4
  link-local 169.254/16, where WS-Discovery's multicast lives anyway (it is sent with TTL 1);
- or the networks of an explicit allow-list (a discovery proxy, an NVR behind a router);

and then at most ``PER_SOURCE`` answers per second to one source (a burst of ``PER_SOURCE_BURST``)
and ``TOTAL`` per second to all of them together, so a spoofer on the local network can't use it
either. Refused datagrams are dropped without a word, as unmatched probes are.
"""

from __future__ import annotations

import collections
import ipaddress
import sys
import threading
import time

PER_SOURCE, PER_SOURCE_BURST = 1.0, 4      # answers per second to one address, and its burst
TOTAL, TOTAL_BURST = 20.0, 40              # ... to every address together
SOURCES_KEPT = 1024                        # buckets remembered (oldest forgotten: it was full anyway)
ROUTES_TTL_S = 10.0                        # how long the host's networks are trusted before re-reading
LINK_LOCAL = ipaddress.ip_network("169.254.0.0/16")
LOOPBACK = ipaddress.ip_network("127.0.0.0/8")
RTF_UP = 0x0001


def onlink_networks(route_table: str = "/proc/net/route") -> list[ipaddress.IPv4Network]:
    """This host's directly connected IPv4 networks (no gateway, not the default route); [] when unknown."""
    try:
        with open(route_table) as f:
            lines = f.read().splitlines()[1:]
    except OSError:
        return []
    return parse_routes(lines)


def parse_routes(lines) -> list[ipaddress.IPv4Network]:
    """The on-link networks in ``/proc/net/route`` lines (Iface Destination Gateway Flags ... Mask ...)."""
    out = []
    for line in lines:
        f = line.split()
        if len(f) < 8:
            continue
        try:
            dest, gateway, flags, mask = (int(f[1], 16), int(f[2], 16), int(f[3], 16), int(f[7], 16))
        except ValueError:
            continue
        if gateway or not flags & RTF_UP or not mask:   # routed elsewhere, down, or the default route
            continue
        # the kernel writes the addresses as numbers in host byte order
        d = ipaddress.IPv4Address(int.from_bytes(dest.to_bytes(4, sys.byteorder), "big"))
        m = ipaddress.IPv4Address(int.from_bytes(mask.to_bytes(4, sys.byteorder), "big"))
        try:
            out.append(ipaddress.ip_network(f"{d}/{m}", strict=False))
        except ValueError:
            continue
    return out


class _Bucket:
    __slots__ = ("tokens", "t")

    def __init__(self, tokens: float, t: float):
        self.tokens, self.t = tokens, t

    def take(self, rate: float, burst: float, now: float) -> bool:
        self.tokens = min(burst, self.tokens + (now - self.t) * rate)
        self.t = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class SourceGate:
    """``gate.local(source_ip)``: whether a datagram from there is worth reading at all;
    ``gate.admit(source_ip)``: whether an answer to it may go now (takes from the rate limits).

    ``networks``: a callable giving this host's networks (default: :func:`onlink_networks`, re-read
    every ``ROUTES_TTL_S``); loopback and link-local are always added. ``allow``: more networks
    (CIDR strings or networks).
    """

    def __init__(self, *, networks=onlink_networks, allow=(), per_source=(PER_SOURCE, PER_SOURCE_BURST),
                 total=(TOTAL, TOTAL_BURST), clock=time.monotonic):
        self._networks_fn = networks
        self.allow = tuple(ipaddress.ip_network(a, strict=False) for a in allow)
        self.per_source, self.total = per_source, total
        self.clock = clock
        self._nets: tuple = ()
        self._read_at = float("-inf")
        self._buckets: collections.OrderedDict[str, _Bucket] = collections.OrderedDict()
        self._all = _Bucket(float(total[1]), clock())
        self._lock = threading.Lock()
        self.refused_sources = 0
        self.refused_rate = 0

    def networks(self) -> tuple:
        now = self.clock()
        if now - self._read_at > ROUTES_TTL_S:
            self._nets = (LOOPBACK, LINK_LOCAL, *self._networks_fn())
            self._read_at = now
        return self._nets + self.allow

    def _local(self, source_ip: str) -> bool:
        """Whether ``source_ip`` is on one of this host's networks or the allow-list."""
        try:
            ip = ipaddress.ip_address(source_ip)
        except ValueError:
            return False
        if ip.version == 6:   # this listener is IPv4; a mapped address is judged as the IPv4 one
            ip = ip.ipv4_mapped or ip
            if ip.version == 6:
                return ip.is_loopback or ip.is_link_local
        return any(ip in n for n in self.networks())

    def local(self, source_ip: str) -> bool:
        with self._lock:
            ok = self._local(source_ip)
            self.refused_sources += not ok
            return ok

    def admit(self, source_ip: str) -> bool:
        """Take an answer from ``source_ip``'s bucket and the shared one; False when either is empty."""
        with self._lock:
            now = self.clock()
            b = self._buckets.get(source_ip)
            if b is None:
                b = self._buckets[source_ip] = _Bucket(float(self.per_source[1]), now)
                while len(self._buckets) > SOURCES_KEPT:
                    self._buckets.popitem(last=False)
            else:
                self._buckets.move_to_end(source_ip)
            if not (b.take(*self.per_source, now) and self._all.take(*self.total, now)):
                self.refused_rate += 1
                return False
            return True
