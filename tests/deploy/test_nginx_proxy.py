"""The shipped nginx site in front of the real service: URL credentials stay out of its access log.

Debian's nginx (``make test`` installs it) runs the site from ``deploy/`` on loopback ports with a
throw-away certificate, proxying to the service (tokens on) on the real simulator.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import time

import httpx
import pytest

from tests.conftest import ROOT

VIEWER, ADMIN = "nginx-viewer-tok-6d2e1a", "nginx-admin-tok-b7c309"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(90)
@pytest.mark.skipif(shutil.which("nginx") is None, reason="nginx is not installed (make test installs it)")
def test_the_nginx_site_logs_no_query_strings(tmp_path):
    from tests.harness import Live, SimPool, make_config
    from pantilt_service.app import create_app
    sims = SimPool()
    sim = sims("flir-ptu", camera=True)
    live = Live(create_app(make_config([sim], tokens={VIEWER: "viewer", ADMIN: "admin"}), store_path=tmp_path / "p.db"))
    nginx = None
    try:
        subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=pantilt",
                        "-keyout", str(tmp_path / "k.key"), "-out", str(tmp_path / "c.pem")],
                       check=True, capture_output=True, timeout=60)
        tls, plain = _free_port(), _free_port()
        log = tmp_path / "access.log"
        site = (ROOT / "deploy" / "nginx-pantilt.conf").read_text()
        for old, new in (("/etc/ssl/certs/pantilt.example.org.pem", str(tmp_path / "c.pem")),
                         ("/etc/ssl/private/pantilt.example.org.key", str(tmp_path / "k.key")),
                         ("listen 443 ssl http2;", f"listen 127.0.0.1:{tls} ssl http2;"),
                         ("listen 80;", f"listen 127.0.0.1:{plain};"),
                         ("http://127.0.0.1:8000", f"http://127.0.0.1:{live.port}"),
                         ("/var/log/nginx/pantilt.access.log", str(log))):
            assert old in site, old
            site = site.replace(old, new)
        (tmp_path / "site.conf").write_text(site)
        temp = "".join(f"{k}_temp_path {tmp_path}/{k};\n" for k in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"))
        (tmp_path / "nginx.conf").write_text(
            f"pid {tmp_path}/nginx.pid;\nerror_log {tmp_path}/error.log;\nevents {{}}\n"
            f"http {{\n{temp}access_log {tmp_path}/combined.log combined;\ninclude {tmp_path}/site.conf;\n}}\n")
        nginx = subprocess.Popen(["nginx", "-c", str(tmp_path / "nginx.conf"), "-p", str(tmp_path), "-g", "daemon off;"],
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        base = f"https://127.0.0.1:{tls}"
        end = time.monotonic() + 15
        while True:
            try:
                if httpx.get(base + "/healthz", verify=False, timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert nginx.poll() is None, nginx.stdout.read().decode()
            assert time.monotonic() < end, "nginx did not come up"
            time.sleep(0.1)
        live.wait_connected("ptu1")
        with httpx.Client(base_url=base + "/api/v1", verify=False, timeout=15) as c:
            r = c.post("/tickets", headers={"Authorization": f"Bearer {VIEWER}"})
            assert r.status_code == 201, r.text
            ticket = r.json()["ticket"]
            with c.stream("GET", "/events", params={"ticket": ticket}) as resp:
                assert resp.status_code == 200
                assert next(resp.iter_lines()).startswith(": connected")
            assert c.get("/heads/ptu1/snapshot", params={"token": VIEWER}).status_code == 200
            assert c.get("/heads/ptu1", params={"token": ADMIN}).status_code == 401
        httpx.get(f"http://127.0.0.1:{plain}/api/v1/events?token={ADMIN}", timeout=5)   # the redirect server
        time.sleep(0.3)
        text = log.read_text()
        assert "/api/v1/events" in text and "/api/v1/heads/ptu1/snapshot" in text, text
        for secret in (ticket, VIEWER, ADMIN):
            assert secret not in text, text
        assert "?" not in text, text
        assert not (tmp_path / "combined.log").exists() or not (tmp_path / "combined.log").read_text(), \
            "the site left requests to the inherited combined log"
    finally:
        if nginx is not None:
            nginx.terminate()
            nginx.wait(10)
        live.stop()
        sims.close()
