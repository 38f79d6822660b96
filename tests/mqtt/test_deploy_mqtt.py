"""deploy/ for MQTT as docs/fleet.md uses it: Mosquitto runs our config (TLS, accounts, ACLs), the units verify."""

from __future__ import annotations

import os
import pwd
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pantilt_service.mqtt.broker import free_port
from tests.conftest import ROOT

DEPLOY = ROOT / "deploy"
PASSWORDS = {"lab1": "lab1-pass-0123", "lab2": "lab2-pass-0123", "fleet": "fleet-pass-0123",
             "viewer": "viewer-pass-0123", "homeassistant": "ha-pass-0123"}


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_certs(d: Path) -> None:
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=pantilt test CA",
             "-keyout", "ca.key", "-out", "ca.crt", cwd=d)
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=127.0.0.1", "-keyout", "broker.key",
             "-out", "broker.csr", cwd=d)
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", "broker.csr", "-CA", "ca.crt", "-CAkey", "ca.key", "-CAcreateserial",
             "-days", "2", "-extfile", "san.ext", "-out", "broker.crt", cwd=d)


@pytest.fixture
def deployed_broker(tmp_path):
    make_certs(tmp_path)
    plain, tls = free_port(), free_port()
    conf = (DEPLOY / "mosquitto" / "pantilt.conf").read_text()
    conf = (conf.replace("/etc/mosquitto/pantilt.passwd", str(tmp_path / "passwd"))
                .replace("/etc/mosquitto/pantilt.acl", str(tmp_path / "acl"))
                .replace("/etc/mosquitto/certs/", f"{tmp_path}/")
                .replace("listener 1883 127.0.0.1", f"listener {plain} 127.0.0.1")
                .replace("listener 8883", f"listener {tls} 127.0.0.1"))
    # what Debian's /etc/mosquitto/mosquitto.conf adds, here in the test's folder
    conf += f"\npersistence true\npersistence_location {tmp_path}/\nuser {pwd.getpwuid(os.getuid()).pw_name}\n" \
            f"log_dest file {tmp_path}/mosquitto.log\n"
    (tmp_path / "mosquitto.conf").write_text(conf)
    shutil.copy(DEPLOY / "mosquitto" / "pantilt.acl", tmp_path / "acl")
    (tmp_path / "passwd").write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    subprocess.run(["mosquitto_passwd", "-U", str(tmp_path / "passwd")], check=True, timeout=30)
    from pantilt_service.mqtt.broker import mosquitto_path
    proc = subprocess.Popen([mosquitto_path(), "-c", str(tmp_path / "mosquitto.conf")], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    import socket
    end = time.monotonic() + 10
    while True:
        try:
            socket.create_connection(("127.0.0.1", tls), 0.2).close()
            break
        except OSError:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < end, "mosquitto did not listen"
            time.sleep(0.05)
    yield plain, tls, tmp_path
    proc.terminate()
    proc.wait(10)


def publish_rc(url, user, topic, ca=None):
    """The broker's PUBACK reason code for ``user`` publishing to ``topic``."""
    from pantilt_service.mqtt.client import MqttLink
    link = MqttLink(url, username=user, password=PASSWORDS[user], ca_file=ca)
    done, got = threading.Event(), []
    link.client.on_publish = lambda _c, _u, _mid, rc, _p: (got.append(rc.value), done.set())
    link.start()
    try:
        assert link.wait_connected(10), link.last_error
        link.publish(topic, "{}", qos=1)
        assert done.wait(5)
        return got[0]
    finally:
        link.stop()


def test_the_deploy_mosquitto_config_serves_tls_and_enforces_the_acls(deployed_broker):
    plain, tls, d = deployed_broker
    ca = str(d / "ca.crt")
    secure = f"mqtts://127.0.0.1:{tls}"
    cmd = "pantilt/lab1/ptu1/cmd/move"
    assert publish_rc(secure, "fleet", cmd, ca) in (0, 16)       # an operator: accepted (16: nobody listens yet)
    assert publish_rc(secure, "viewer", cmd, ca) == 135           # not authorized
    assert publish_rc(f"mqtt://127.0.0.1:{plain}", "lab2", cmd) == 135   # another site's service
    assert publish_rc(f"mqtt://127.0.0.1:{plain}", "lab1", "pantilt/lab1/ptu1/state") in (0, 16)
    assert publish_rc(f"mqtt://127.0.0.1:{plain}", "lab1", "pantilt/lab2/ptu1/state") == 135
    # the fleet front alone answers automations' several-heads commands: another operator can't forge its replies
    assert publish_rc(secure, "fleet", "pantilt/_fleet/targets/reply", ca) in (0, 16)
    assert publish_rc(secure, "fleet", "pantilt/_reply/_fleet/auto", ca) in (0, 16)
    assert publish_rc(f"mqtt://127.0.0.1:{plain}", "homeassistant", "pantilt/_fleet/targets/reply") == 135
    assert publish_rc(f"mqtt://127.0.0.1:{plain}", "lab1", "pantilt/_reply/_fleet/auto") == 135
    # a site's admin commands (a registration run) are the fleet front's alone: not another operator's, a viewer's
    # or another site's (a site writes its own only to clear a retained one)
    assert publish_rc(secure, "fleet", "pantilt/_admin/lab1/register", ca) in (0, 16)
    for user in ("homeassistant", "viewer", "lab2"):
        assert publish_rc(f"mqtt://127.0.0.1:{plain}", user, "pantilt/_admin/lab1/register") == 135, user
    # TLS without our CA is refused by the client: no silent plain-text fallback
    from pantilt_service.mqtt.client import MqttLink
    link = MqttLink(secure, username="fleet", password=PASSWORDS["fleet"]).start()
    try:
        assert not link.wait_connected(2)
    finally:
        link.stop()


def test_the_example_site_config_loads():
    from pantilt_service.config_file import load_config
    c = load_config(DEPLOY / "config" / "mqtt-site.toml")
    assert c.mqtt.site == "lab1" and c.mqtt.discovery_prefix == "homeassistant" and c.heads
    assert c.mqtt.world_frame == "hall"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_the_fleet_unit_and_the_mqtt_drop_in_pass_systemd_analyze_verify(tmp_path):
    pantilt = Path(sys.executable).with_name("pantilt")
    unit = tmp_path / "pantilt-fleet.service"
    unit.write_text((DEPLOY / "pantilt-fleet.service").read_text().replace("/opt/pantilt/bin/pantilt", str(pantilt)))
    main = tmp_path / "pantilt.service"
    main.write_text((DEPLOY / "pantilt.service").read_text().replace("/opt/pantilt/bin/pantilt", str(pantilt)))
    (tmp_path / "pantilt.service.d").mkdir()
    shutil.copy(DEPLOY / "pantilt.service.d" / "mqtt.conf", tmp_path / "pantilt.service.d" / "mqtt.conf")
    r = subprocess.run(["systemd-analyze", "verify", str(unit), str(main)], capture_output=True, text=True,
                       timeout=60)
    complaints = [line for line in r.stderr.splitlines() if "pantilt" in line and "mosquitto.service" not in line]
    assert r.returncode == 0 and not complaints, r.stderr
    text = (DEPLOY / "pantilt.service.d" / "mqtt.conf").read_text()
    assert "Wants=mosquitto.service" in text and "Requires=" not in text   # no broker never stops the heads
