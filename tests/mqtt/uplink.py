"""A site's uplink as a TCP relay the test can cut and heal (a cable pulled, a router down).

``Uplink(to_port)`` listens on a free loopback port and relays every connection to ``to_port``.
``cut()`` closes the connections going (both ends see the link drop) and refuses new ones until
``heal()``.
"""

from __future__ import annotations

import socket
import threading


class Uplink:
    def __init__(self, to_port: int, host: str = "127.0.0.1"):
        self.to = (host, to_port)
        self.listener = socket.create_server((host, 0))
        self.port = self.listener.getsockname()[1]
        self.up = threading.Event()
        self.up.set()
        self.connections = 0          # relayed so far (each bridge (re)connection is one)
        self._socks: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._closed = False
        threading.Thread(target=self._accept, name=f"uplink-{self.port}", daemon=True).start()

    def _accept(self) -> None:
        while not self._closed:
            try:
                a, _ = self.listener.accept()
            except OSError:
                return
            if not self.up.is_set():
                a.close()
                continue
            try:
                b = socket.create_connection(self.to, timeout=2)
            except OSError:
                a.close()
                continue
            b.settimeout(None)   # a quiet link is no dead link: the MQTT keepalive says when one is
            for s in (a, b):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._socks |= {a, b}
                self.connections += 1
            threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()
            threading.Thread(target=self._pipe, args=(b, a), daemon=True).start()

    def _pipe(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                dst.sendall(data)
        except OSError:
            pass
        finally:
            self._drop(src)
            self._drop(dst)

    def _drop(self, s: socket.socket) -> None:
        with self._lock:
            self._socks.discard(s)
        try:
            s.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        s.close()

    def cut(self) -> None:
        self.up.clear()
        with self._lock:
            socks = list(self._socks)
        for s in socks:
            self._drop(s)

    def heal(self) -> None:
        self.up.set()

    def close(self) -> None:
        self._closed = True
        self.cut()
        self.listener.close()
