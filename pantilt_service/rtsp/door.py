"""The RTSP door: ``rtsp://HOST:PORT/<head id>``, H.264 over RTP (UDP or TCP interleaved), in process.

NVRs (and Home Assistant's ONVIF integration, Frigate, VLC, ffmpeg) record a head's camera from here:
OPTIONS, DESCRIBE (an SDP with the parameter sets), SETUP, PLAY, PAUSE, TEARDOWN and GET_PARAMETER /
OPTIONS as keep-alives. One encoder per head (``encoder.py``) feeds every session of that head, fed by
the head's one camera reader, so a fourth client costs packets, not another encode.

Who may watch: with ``[[onvif.users]]`` or ``[[tokens]]`` configured, HTTP Digest (``edge/digest.py``)
with an ONVIF account or a plain token as the password; without either, only clients on this machine
(as the REST API and the ONVIF device do). OPTIONS is answered to anyone (it tells nothing).

It runs on its own thread and event loop, like the other doors: a flood of RTSP clients can't slow
REST. Connections are bounded (``max_clients``), a request must arrive whole within
``header_timeout_s``, a session that sends nothing (no request, no RTCP) for ``SESSION_TIMEOUT_S``
ends, and a TCP client that can't keep up loses frames, then its connection (``session.py``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import socket
import time

from ..edge.digest import DigestAuth, accounts_from_config
from ..edge.hosts import is_loopback_peer
from ..edge.http import cant_listen
from ..edge.loop_door import LoopDoor
from . import protocol as P
from .encoder import HeadEncoder
from .session import Session

log = logging.getLogger("pantilt.rtsp")

MAX_CLIENTS = 32
MAX_SESSIONS_PER_CLIENT = 4
HEADER_TIMEOUT_S = 10.0
SESSION_TIMEOUT_S = 60
TRACK = "trackID=0"
PUBLIC = "OPTIONS, DESCRIBE, SETUP, PLAY, PAUSE, TEARDOWN, GET_PARAMETER"


class Refusal(Exception):
    def __init__(self, status: int, reason: str, headers: dict | None = None):
        super().__init__(reason)
        self.status, self.headers = status, headers or {}


def _bind(host: str, port: int) -> list[socket.socket]:
    """The RTSP listening socket, and the UDP sockets RTP and RTCP leave from (any free ports)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    made = []
    try:
        tcp = socket.socket(family, socket.SOCK_STREAM)
        made.append(tcp)
        tcp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        tcp.bind((host, port))
        tcp.listen(128)
        for _ in range(2):
            udp = socket.socket(family, socket.SOCK_DGRAM)
            made.append(udp)
            udp.bind((host, 0))
    except OSError as e:
        for sock in made:
            sock.close()
        raise cant_listen(host, port, e, "rtsp.port") from None
    return made


class _Rtcp(asyncio.DatagramProtocol):
    """The server's RTP/RTCP sockets: what clients send (receiver reports) keeps their sessions alive."""

    def __init__(self, door: "RtspDoor"):
        self.door = door

    def datagram_received(self, data: bytes, addr) -> None:
        for s in self.door.sessions.values():
            if not s.transport.tcp and s.peer_ip == addr[0] and addr[1] in s.transport.client_ports:
                s.touch()


def _too_many(writer: asyncio.StreamWriter) -> None:
    writer.write(P.response(503, None, {"Retry-After": "5"}, b"too many RTSP clients\n"))


class RtspDoor(LoopDoor):
    """``RtspDoor(control, feeds, config)``: ``start()``, ``port``, ``url(head)``, ``health()``, ``stop()``."""

    name = "rtsp"

    def __init__(self, control, feeds, config, *, host: str | None = None, port: int | None = None,
                 max_clients: int = MAX_CLIENTS, header_timeout_s: float = HEADER_TIMEOUT_S,
                 session_timeout_s: float = SESSION_TIMEOUT_S):
        super().__init__(max_clients=max_clients)
        r = config.rtsp
        self.control, self.feeds, self.config = control, feeds, config
        self.host = host if host is not None else r.host
        self.port = r.port if port is None else port
        self.bitrate_kbps, self.keyframe_s = r.bitrate_kbps, r.keyframe_s
        self.header_timeout_s = header_timeout_s
        self.session_timeout_s = session_timeout_s
        self.auth = DigestAuth(accounts_from_config(config))
        self.auth_required = bool(config.tokens) or bool(config.onvif is not None and config.onvif.users)
        self.encoders: dict[str, HeadEncoder] = {}
        self.sessions: dict[str, Session] = {}
        self._executor = concurrent.futures.ThreadPoolExecutor(max(1, len(config.heads)),
                                                               thread_name_prefix="rtsp-encode")
        self._udp: list = []
        self._server = None
        self._reaper = None
        # bound now, so the port (0: any) is known before start: ONVIF's GetStreamUri hands it out
        self._sockets = _bind(self.host, self.port)
        self.port = self._sockets[0].getsockname()[1]

    def banner(self) -> str:
        who = "HTTP Digest: [[onvif.users]] and plain [[tokens]]" if self.auth_required else \
            "no accounts: only clients on this machine are served"
        return f"RTSP (H.264) {self.url('<head id>')}  ({who})"

    # -- the door protocol (start: LoopDoor's) ---------------------------------------------------
    def stop(self) -> None:
        super().stop()
        self._executor.shutdown(wait=False, cancel_futures=True)
        if not self.started:   # never started: its sockets were bound all the same
            for sock in self._sockets:
                sock.close()

    def health(self) -> dict:
        serving = self.running
        return {"door": self.name, "serving": serving, "port": self.port, "clients": self.clients,
                "sessions": len(self.sessions), "encoders": {h: e.health() for h, e in self.encoders.items()}}

    def url(self, head: str, host: str | None = None) -> str:
        h = host or (self.host if self.host not in ("0.0.0.0", "", "::") else "127.0.0.1")
        h = f"[{h}]" if ":" in h and not h.startswith("[") else h
        return f"rtsp://{h}:{self.port}/{head}"

    async def open(self, loop) -> None:
        tcp, rtp_sock, rtcp_sock = self._sockets
        self._server = await asyncio.start_server(self.admitting(self._client, refuse=_too_many), sock=tcp, limit=P.MAX_HEADER_BYTES)
        for sock in (rtp_sock, rtcp_sock):   # RTP and RTCP out; clients' RTCP in
            t, _p = await loop.create_datagram_endpoint(lambda: _Rtcp(self), sock=sock)
            self._udp.append(t)
        self._reaper = loop.create_task(self._reap())

    async def close(self) -> None:
        self._reaper.cancel()
        for s in list(self.sessions.values()):
            s.close()
        for e in self.encoders.values():
            await e.close()
        for t in self._udp:
            t.close()
        self._server.close()
        await self._server.wait_closed()
        for sock in self._sockets:
            sock.close()

    def cant_listen(self, e: OSError) -> BaseException:
        return cant_listen(self.host, self.port, e, "rtsp.port")

    async def _reap(self) -> None:
        while True:
            await asyncio.sleep(min(5.0, self.session_timeout_s / 2))
            now = time.monotonic()
            for sid, s in list(self.sessions.items()):
                if s.closed or now - s.last_seen > self.session_timeout_s:
                    log.info("rtsp: session %s of head %s timed out", sid, s.head)
                    self._end(sid)

    def _end(self, sid: str) -> None:
        s = self.sessions.pop(sid, None)
        if s is not None:
            s.close()

    # -- one connection -------------------------------------------------------------------------------
    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        ip = peer[0] if peer else None
        mine: list[str] = []
        try:
            while True:
                # a quiet connection is fine while one of its sessions plays; a half-sent request is not
                idle = self.session_timeout_s * 2 if mine else self.header_timeout_s * 6
                try:
                    msg = await asyncio.wait_for(P.read_message(reader), idle)
                except asyncio.TimeoutError:
                    break
                except P.Malformed as e:
                    writer.write(P.response(e.status, None, body=f"{e}\n".encode()))
                    break
                if msg is None:
                    break
                if isinstance(msg, P.Interleaved):   # a receiver report over TCP: the client is alive
                    for sid in mine:
                        if sid in self.sessions:
                            self.sessions[sid].touch()
                    continue
                try:
                    status, headers, body = await self._answer(msg, ip, writer, mine)
                except Refusal as r:
                    status, headers, body = r.status, r.headers, f"{r}\n".encode()
                except Exception:
                    log.exception("rtsp: a bug answering %s %s", msg.method, msg.url[:80])
                    status, headers, body = 500, {}, b"internal error\n"
                writer.write(P.response(status, msg.cseq, headers, body))
                await writer.drain()
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            for sid in mine:
                self._end(sid)

    # -- requests -------------------------------------------------------------------------------------
    def _who(self, req: P.Request, ip: str | None):
        if not self.auth_required:
            if not is_loopback_peer(ip):
                raise Refusal(403, "no [[onvif.users]] or [[tokens]] are configured, so this RTSP server "
                                   "serves only clients on its own machine")
            return None
        header = req.headers.get("authorization")
        if not self.auth.enabled:
            raise Refusal(401, "RTSP needs an [[onvif.users]] account or a plain [[tokens]] token (a "
                               "token_sha256 entry can't answer HTTP Digest)",
                          {"WWW-Authenticate": self.auth.challenge()})
        if not header:
            raise Refusal(401, "this stream needs HTTP Digest credentials (an ONVIF account, or a token as "
                               "the password)", {"WWW-Authenticate": self.auth.challenge()})
        from ..core.errors import Unauthorized
        try:
            return self.auth.verify(req.method, header, req.url)
        except Unauthorized as e:
            raise Refusal(401, str(e), {"WWW-Authenticate": self.auth.challenge(
                stale=getattr(e, "stale", False))}) from None

    def _head(self, req: P.Request) -> str:
        head = req.path.split("/", 1)[0]
        ids = self.control.head_ids()
        if head not in ids:
            raise Refusal(404, f"no head {head[:64]!r} here (rtsp://HOST:{self.port}/<head id>; heads: "
                               f"{', '.join(ids) or 'none'})")
        if self.config.head(head).camera is None:
            raise Refusal(404, f"head {head} has no camera configured (heads.camera)")
        return head

    def _encoder(self, head: str) -> HeadEncoder:
        enc = self.encoders.get(head)
        if enc is None:
            enc = self.encoders[head] = HeadEncoder(self.feeds.get(head), bitrate_kbps=self.bitrate_kbps,
                                                    keyframe_s=self.keyframe_s, executor=self._executor)
        return enc

    def _session(self, req: P.Request, mine: list[str]) -> Session:
        sid = req.session
        if sid is None or sid not in self.sessions:
            raise Refusal(454, "no such session (SETUP gives one)")
        s = self.sessions[sid]
        s.touch()
        return s

    async def _answer(self, req: P.Request, ip, writer, mine: list[str]):
        if req.version != "RTSP/1.0":
            raise Refusal(505, f"this server speaks RTSP/1.0, not {req.version[:16]}")
        if req.cseq is None:
            raise Refusal(400, "the request has no CSeq header")
        if req.method == "OPTIONS":
            if req.session in self.sessions:
                self.sessions[req.session].touch()
            return 200, {"Public": PUBLIC}, b""
        if req.method not in P.METHODS:
            raise Refusal(405, f"{req.method[:32]} is not an RTSP method this server has", {"Allow": PUBLIC})
        self._who(req, ip)
        return await getattr(self, "_" + req.method.lower())(req, ip, writer, mine)

    async def _describe(self, req, ip, writer, mine):
        head = self._head(req)
        from drivers.errors import UnavailableError
        try:
            info = await self._encoder(head).stream_info()
        except UnavailableError as e:
            raise Refusal(503, str(e)) from None
        host = ip if ip and ":" not in ip else "0.0.0.0"
        sdp = "\r\n".join([
            "v=0", f"o=- {int(time.time())} 1 IN IP4 {host}", f"s=pantilt {head}", "c=IN IP4 0.0.0.0", "t=0 0",
            "a=control:*", "a=range:npt=now-", "m=video 0 RTP/AVP 96", "a=rtpmap:96 H264/90000",
            f"a=fmtp:96 packetization-mode=1;profile-level-id={info.profile_level_id};"
            f"sprop-parameter-sets={info.sprop_parameter_sets}",
            f"a=x-dimensions:{info.width},{info.height}", f"a=control:{TRACK}", ""]).encode()
        base = req.url.split("?", 1)[0].rstrip("/") + "/"
        return 200, {"Content-Type": "application/sdp", "Content-Base": base}, sdp

    async def _setup(self, req, ip, writer, mine):
        head = self._head(req)
        rest = req.path.split("/", 1)[1] if "/" in req.path else ""
        if rest not in ("", TRACK):
            raise Refusal(404, f"no track {rest[:32]!r}; the stream's one track is {TRACK}")
        if req.session is not None:
            raise Refusal(459, "this stream has one track: SETUP it without a Session header")
        if len(mine) >= MAX_SESSIONS_PER_CLIENT:
            raise Refusal(453, f"a connection holds at most {MAX_SESSIONS_PER_CLIENT} sessions")
        try:
            transport = P.parse_transport(req.headers.get("transport"))
        except P.Malformed as e:
            raise Refusal(e.status, str(e)) from None
        s = Session(head, self._encoder(head), transport=transport, writer=writer, udp=self._udp, peer_ip=ip)
        self.sessions[s.id] = s
        mine.append(s.id)
        if transport.tcp:
            a, b = transport.interleaved
            reply = f"RTP/AVP/TCP;unicast;interleaved={a}-{b};ssrc={s.ssrc:08X}"
        else:
            a, b = transport.client_ports
            sa, sb = (t.get_extra_info("sockname")[1] for t in self._udp)
            reply = f"RTP/AVP;unicast;client_port={a}-{b};server_port={sa}-{sb};ssrc={s.ssrc:08X}"
        return 200, {"Transport": reply, "Session": f"{s.id};timeout={int(self.session_timeout_s)}"}, b""

    async def _play(self, req, ip, writer, mine):
        s = self._session(req, mine)
        s.play()
        base = req.url.split("?", 1)[0].rstrip("/")
        track = base if base.endswith(TRACK) else f"{base}/{TRACK}"
        return 200, {"Session": f"{s.id};timeout={int(self.session_timeout_s)}", "Range": "npt=now-",
                     "RTP-Info": f"url={track};seq={s.seq}"}, b""

    async def _pause(self, req, ip, writer, mine):
        s = self._session(req, mine)
        s.pause()
        return 200, {"Session": s.id}, b""

    async def _teardown(self, req, ip, writer, mine):
        s = self._session(req, mine)
        self._end(s.id)
        if s.id in mine:
            mine.remove(s.id)
        return 200, {"Session": s.id}, b""

    async def _get_parameter(self, req, ip, writer, mine):
        if req.session is not None:
            self._session(req, mine)
        return 200, {}, b""   # a keep-alive; this server reports no parameters

    async def _set_parameter(self, req, ip, writer, mine):
        raise Refusal(501, "SET_PARAMETER: this server has no parameters to set")
