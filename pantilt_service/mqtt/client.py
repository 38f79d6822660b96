"""One MQTT 5 connection that keeps itself up (paho-mqtt 2.x), for the service and the fleet front.

- ``mqtt://`` or ``mqtts://`` (TLS; the system's CAs or ``ca_file``), credentials from the
  arguments or the URL's user part;
- the session outlives reconnects and broker restarts (a session expiry interval, and never a
  clean start: Mosquitto persists only sessions that did not start clean), so what the broker
  queued for us at QoS 1 while the link was down arrives after it; a process starting first ends
  its previous life's session (a throwaway clean connection), so it does not get that life's
  commands;
- reconnects within ``max_backoff_s`` of the broker's return, subscriptions renewed each time,
  and ``on_connect`` hooks run in paho's network thread, where the caller republishes its state.
"""

from __future__ import annotations

import logging
import socket
import ssl
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Callable
from urllib.parse import unquote, urlsplit

import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion, MQTTProtocolVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from paho.mqtt.subscribeoptions import SubscribeOptions

from calibration.errors import ConfigError

log = logging.getLogger("pantilt.mqtt")

SESSION_EXPIRY_S = 120   # the broker keeps our subscriptions and queued commands this long after a drop


@dataclass(frozen=True)
class BrokerAddress:
    host: str
    port: int
    tls: bool
    username: str | None
    password: str | None

    @classmethod
    def parse(cls, url: str, username: str | None = None, password: str | None = None) -> "BrokerAddress":
        try:
            u = urlsplit(url)
            port = u.port
        except ValueError as e:
            raise ConfigError(f"MQTT URL {url!r}: {e}", "mqtt.url") from None
        if u.scheme not in ("mqtt", "mqtts") or not u.hostname:
            raise ConfigError(f"the MQTT URL must be mqtt://HOST[:PORT] or mqtts://HOST[:PORT], not {url!r}",
                              "mqtt.url")
        tls = u.scheme == "mqtts"
        return cls(u.hostname, port or (8883 if tls else 1883), tls,
                   username or (unquote(u.username) if u.username else None),
                   password if password is not None else (unquote(u.password) if u.password else None))

    def __str__(self) -> str:   # no password
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.username + '@' if self.username else ''}" \
               f"{self.host}:{self.port}"


def props(kind: int, **values) -> Properties:
    """MQTT 5 properties of a packet type, e.g. ``props(PacketTypes.PUBLISH, MessageExpiryInterval=5)``."""
    p = Properties(kind)
    for k, v in values.items():
        if v is not None:
            setattr(p, k, v)
    return p


def _no_delay(_client, _userdata, sock) -> None:
    """Small messages out at once: Nagle's algorithm and delayed ACKs held a state or a reply ~40 ms."""
    try:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    except (OSError, AttributeError):
        pass


class MqttLink:
    """A paho client on its own network thread; ``start()`` returns at once and keeps trying."""

    def __init__(self, url: str, *, client_id: str | None = None, username: str | None = None,
                 password: str | None = None, keepalive: int = 30, will: tuple[str, str] | None = None,
                 ca_file: str | None = None, min_backoff_s: float = 0.2, max_backoff_s: float = 2.0,
                 session_expiry_s: int = SESSION_EXPIRY_S, max_packet_size: int | None = None):
        self.address = BrokerAddress.parse(url, username, password)
        self.client_id = client_id or f"pantilt-{uuid.uuid4().hex[:12]}"
        self.keepalive = keepalive
        self.session_expiry_s = session_expiry_s
        # MQTT 5: the broker does not send us a packet over this (it never reaches our network thread)
        self.max_packet_size = max_packet_size
        c = self.client = paho.Client(CallbackAPIVersion.VERSION2, client_id=self.client_id,
                                      protocol=MQTTProtocolVersion.MQTTv5)
        if self.address.username:
            c.username_pw_set(self.address.username, self.address.password)
        self._tls = ssl.create_default_context(cafile=ca_file) if self.address.tls else None
        if self._tls is not None:
            c.tls_set_context(self._tls)
        if will is not None:
            c.will_set(will[0], will[1], qos=1, retain=True)
        c.reconnect_delay_set(min_backoff_s, max_backoff_s)
        c.max_queued_messages_set(10_000)
        c.on_socket_open = _no_delay
        c.on_connect = self._on_connect
        c.on_disconnect = self._on_disconnect
        self._subs: dict[str, SubscribeOptions] = {}
        self._connect_hooks: list[Callable[[bool], None]] = []
        self._disconnect_hooks: list[Callable[[], None]] = []
        self._connected = threading.Event()
        self._lock = threading.Lock()
        self.connects = 0
        self.last_error: str | None = None
        self._stopping = False

    # -- set-up ----------------------------------------------------------------------------
    def on_connect(self, fn: Callable[[bool], None]) -> None:
        """``fn(session_present)`` after every (re)connect, in the network thread."""
        self._connect_hooks.append(fn)

    def on_disconnect(self, fn: Callable[[], None]) -> None:
        self._disconnect_hooks.append(fn)

    def subscribe(self, topic: str, handler: Callable[[paho.MQTTMessage], None], qos: int = 1,
                  no_local: bool = False, retain_as_published: bool = False) -> None:
        """Route messages matching ``topic`` to ``handler`` (network thread); renewed on reconnect.

        ``no_local``: not our own publications (MQTT 5), only others' and the retained ones.
        ``retain_as_published``: a message published with the retain flag keeps it when it is forwarded
        live too (MQTT 5), not only when the broker hands it out as stored.
        """
        self.client.message_callback_add(topic, lambda _c, _u, msg: self._guard(handler, msg))
        options = SubscribeOptions(qos=qos, noLocal=no_local, retainAsPublished=retain_as_published)
        with self._lock:
            self._subs[topic] = options
        if self.connected:
            self.client.subscribe(topic, options=options)

    def _guard(self, handler, msg) -> None:
        try:
            handler(msg)
        except Exception:   # a bug in one handler must not take down the network thread
            log.exception("MQTT handler for %s failed", msg.topic)

    def start(self) -> "MqttLink":
        """Connect in the background (ending a previous life's session first) and keep connected."""
        def run():
            self._end_old_session()
            if self._stopping:
                return
            self.client.connect_async(self.address.host, self.address.port, self.keepalive, clean_start=False,
                                      properties=props(PacketTypes.CONNECT,
                                                       SessionExpiryInterval=self.session_expiry_s,
                                                       MaximumPacketSize=self.max_packet_size))
            self.client.loop_start()
        self._starter = threading.Thread(target=run, name=f"mqtt-start-{self.client_id}", daemon=True)
        self._starter.start()
        return self

    def _end_old_session(self, timeout: float = 3.0) -> None:
        """A clean connection with our id and session expiry 0: the broker drops what it kept for us.

        Best effort: a broker out of reach now gets our ordinary connection later, and a session it
        still holds then is treated as a reconnect's (its queued commands carry their own expiry).
        """
        c = paho.Client(CallbackAPIVersion.VERSION2, client_id=self.client_id, protocol=MQTTProtocolVersion.MQTTv5)
        if self.address.username:
            c.username_pw_set(self.address.username, self.address.password)
        if self.address.tls:
            c.tls_set_context(self._tls)
        done = threading.Event()
        c.on_connect = lambda *a: done.set()
        try:
            c.connect(self.address.host, self.address.port, 10, clean_start=True,
                      properties=props(PacketTypes.CONNECT, SessionExpiryInterval=0))
            end = time.monotonic() + timeout
            while not done.is_set() and time.monotonic() < end:
                c.loop(0.1)
            if done.is_set():
                c.disconnect()
                c.loop(0.1)
        except (OSError, ValueError) as e:
            log.info("MQTT %s: could not end the previous session first (%s)", self.address, e)
        finally:
            try:
                c.socket() and c.socket().close()
            except OSError:
                pass
    def stop(self, last: list[tuple[str, str, bool]] = (), timeout: float = 2.0) -> None:
        """Publish ``last`` ((topic, payload, retain), QoS 1), wait for them briefly, disconnect.

        A clean disconnect ends the session (expiry 0): nothing is queued for a stopped process.
        """
        self._stopping = True
        starter = getattr(self, "_starter", None)
        if starter is not None:
            starter.join(5)
        if self.connected:
            infos = [self.client.publish(t, p, qos=1, retain=r) for t, p, r in last]
            for info in infos:
                try:
                    info.wait_for_publish(timeout)
                except (RuntimeError, ValueError):
                    pass
            self.client.disconnect(properties=props(PacketTypes.DISCONNECT, SessionExpiryInterval=0))
        self.client.loop_stop()

    # -- state -----------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout: float) -> bool:
        return self._connected.wait(timeout)

    def publish(self, topic: str, payload: str | bytes, *, qos: int = 1, retain: bool = False,
                properties: Properties | None = None):
        return self.client.publish(topic, payload, qos=qos, retain=retain, properties=properties)

    # -- paho callbacks (network thread) -----------------------------------------------------
    def _on_connect(self, client, userdata, flags, reason_code, properties) -> None:
        if reason_code.is_failure:
            self.last_error = f"the broker refused the connection: {reason_code}"
            log.warning("MQTT %s: %s", self.address, self.last_error)
            return
        self.connects += 1
        self.last_error = None
        with self._lock:
            subs = list(self._subs.items())
        if subs:
            client.subscribe(subs)
        self._connected.set()
        log.info("MQTT connected to %s as %s (session %s)", self.address, self.client_id,
                 "kept" if flags.session_present else "new")
        for fn in self._connect_hooks:
            try:
                fn(bool(flags.session_present))
            except Exception:
                log.exception("MQTT on-connect hook failed")

    def _on_disconnect(self, client, userdata, flags, reason_code, properties) -> None:
        was = self.connected
        self._connected.clear()
        if was and not self._stopping:
            self.last_error = f"disconnected: {reason_code}"
            log.warning("MQTT %s: %s; reconnecting", self.address, self.last_error)
        for fn in self._disconnect_hooks:
            try:
                fn()
            except Exception:
                log.exception("MQTT on-disconnect hook failed")
