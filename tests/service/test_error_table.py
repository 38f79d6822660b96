"""The one error table: every kind the core can raise is mapped for every door (REST, ONVIF, MQTT,
rotctld), and a database failure is the service's fault on each (REST 503, a SOAP Receiver fault with
503, an MQTT reply 503).

The real paths: one simulated FLIR head served by the real app under uvicorn with its database on a
4 MiB tmpfs, the ONVIF door beside it and the MQTT adapter on a real Mosquitto; the disk is filled
to its last byte and a preset is saved through each door.
"""

from __future__ import annotations

import errno
import os
import subprocess
import uuid

import httpx
import pytest

from tests.mqtt.conftest import Client, accounts, mqtt_config
from tests.onvif.conftest import NS, USERS, envelope, fault_codes
from tests.service.conftest import Live, SimPool, make_config

SITE = "lab1"


# -- the table, as each door renders it ---------------------------------------------------------------

def _instances():
    """One exception per kind in core/errors.py KINDS, and a bug."""
    from pantilt_service.core.errors import KINDS
    out = []
    for cls, kind in KINDS:
        out.append((cls("something went wrong"), kind))
    out.append((RuntimeError("a bug"), "internal"))
    return out


@pytest.mark.parametrize("error,kind", _instances(), ids=lambda v: v if isinstance(v, str) else type(v).__name__)
def test_every_kind_is_mapped_for_every_door(error, kind):
    from pantilt_service.edge.error_table import TABLE
    from pantilt_service.edge.http_errors import status_for
    from pantilt_service.mqtt.wire import error_body
    from pantilt_service.onvif.faults import fault_for
    assert kind in TABLE, f"{kind} is not in the error table"
    row = TABLE[kind]
    assert status_for(error) == (row.http, kind)
    fault = fault_for(error)
    assert (fault.code, fault.subcodes, fault.http_status, fault.kind) == \
        (row.soap_code, row.soap_subcodes, row.soap_http, kind)
    status, body = error_body(error)
    assert status == row.mqtt and body["error"] == kind
    from pantilt_service.rotctld.protocol import RPRT
    assert RPRT[row.rotctld] < 0                               # hamlib's errors are negative; 0 is ok
    # a refusal the caller caused is never a 5xx; one the service can't help (the unit, the disk, a bug) never 4xx
    assert (row.http >= 500) == (kind in ("timeout", "unavailable", "protocol", "storage", "internal"))
    # a well-formed request the device can't do now is the Receiver's (busy, a full preset list, ...)
    now_impossible = ("busy", "no_calibration", "superseded", "too_many", "unsupported", "calibration",
                      "unit_refused", "refused")
    assert row.soap_code == ("Sender" if row.http < 500 and kind not in now_impossible else "Receiver")


def test_the_doors_own_kinds_are_mapped_too():
    from pantilt_service.edge.error_table import TABLE, wire
    for kind in ("validation", "invalid_json", "too_large", "misdirected", "unknown_verb"):
        assert kind in TABLE, kind
    assert wire("no such kind") == TABLE["internal"]


def _table_kinds():
    from pantilt_service.edge.error_table import TABLE
    return sorted(TABLE)


@pytest.mark.parametrize("kind", _table_kinds())
def test_every_kind_in_the_table_renders_as_its_row_on_every_door(kind):
    """Every row, the doors' own kinds too (a rebound Host, a body too large, a GET to a SOAP endpoint), is
    what each door's renderer sends: REST's and the fleet's JSON, ONVIF's SOAP fault (the HTTP edge in front
    of ONVIF renders through it), an MQTT reply and rotctld's RPRT. ONVIF once kept a small table of its
    own for the edge's refusals, whose subcodes and statuses were not the table's."""
    import json

    from lxml import etree

    from pantilt_service.edge.error_table import TABLE
    from pantilt_service.edge.refusal import json_refusal
    from pantilt_service.mqtt.wire import refusal as mqtt_refusal
    from pantilt_service.onvif.app import edge_refusal
    from pantilt_service.onvif.faults import fault_of_kind
    from pantilt_service.rotctld import protocol as rotctld
    row = TABLE[kind]
    status, content_type, body = json_refusal(kind, "why")
    assert (status, content_type, json.loads(body)) == (row.http, "application/json", {"detail": "why", "error": kind})
    status, content_type, body = edge_refusal(kind, "why")
    root = etree.fromstring(body)
    assert content_type.startswith("application/soap+xml")
    assert status == row.http                 # the HTTP edge refuses before any SOAP is read
    assert fault_of_kind(kind, "why").http_status == row.soap_http   # what ONVIF refuses reading the envelope
    assert fault_codes(root) == [row.soap_code] + [s.split(":")[-1] for s in row.soap_subcodes]
    assert root.findtext("s:Body/s:Fault/s:Detail/pt:Error", namespaces=NS) == kind
    assert root.findtext("s:Body/s:Fault/s:Reason/s:Text", namespaces=NS) == "why"
    assert mqtt_refusal(kind, "why") == (row.mqtt, {"detail": "why", "error": kind})
    assert rotctld.reply(None, code=rotctld.RPRT[row.rotctld]) == f"RPRT {rotctld.RPRT[row.rotctld]}\n".encode()
    assert rotctld.RPRT[row.rotctld] < 0


# -- a full disk under a real request on each door ----------------------------------------------------

class FullDisk:
    """A 4 MiB tmpfs; ``fill()`` writes a file until ENOSPC."""

    def __init__(self, where):
        self.dir = where
        self.dir.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(self.dir)],
                           capture_output=True, text=True)
        assert r.returncode == 0, f"can't mount a tmpfs (this test needs root): {r.stderr.strip()}"
        self.db = self.dir / "pantilt.db"
        self.filler = self.dir / "filler"

    def fill(self) -> None:
        with open(self.filler, "wb", buffering=0) as f:
            for size in (1 << 16, 4096, 1):
                while True:
                    try:
                        f.write(b"\0" * size)
                    except OSError as e:
                        assert e.errno == errno.ENOSPC, e
                        break
        assert os.statvfs(self.dir).f_bavail == 0

    def close(self) -> None:
        subprocess.run(["umount", "-l", str(self.dir)], capture_output=True)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """One head on REST, ONVIF and MQTT, its database on a tmpfs that the tests fill."""
    from pantilt_service.app import create_app
    from pantilt_service.config import OnvifConfig, OnvifUserConfig
    from pantilt_service.mqtt.adapter import attach
    from pantilt_service.mqtt.broker import Mosquitto
    from pantilt_service.onvif.server import OnvifServer
    tmp = tmp_path_factory.mktemp("error_table")
    disk = FullDisk(tmp / "disk")
    broker = Mosquitto(tmp / "broker", accounts()).start()
    pool = SimPool()
    live = onvif = op = None
    try:
        sim = pool("flir-ptu", camera=False)
        config = make_config([sim])
        config.onvif = OnvifConfig(port=0, discovery=False, users=[OnvifUserConfig(u, p, r) for u, p, r in USERS])
        config.mqtt = mqtt_config(broker, SITE)
        app = create_app(config, store_path=disk.db)
        adapter = attach(app, config.mqtt, client_id=f"pantilt-{SITE}-{uuid.uuid4().hex[:6]}")
        live = Live(app)
        head = config.heads[0].id
        live.wait_connected(head)
        assert adapter.link.wait_connected(10), adapter.link.last_error
        onvif = OnvifServer(app.state.control, config, rest_port=live.port, host="127.0.0.1", port=0).start()
        op = Client(broker, "op").start(f"pantilt/{SITE}/+/reply")
        disk.fill()
        yield {"live": live, "onvif": onvif, "mqtt": op, "head": head}
    finally:
        for s in (op, onvif, live):
            if s is not None:
                (s.close if s is op else s.stop)()
        pool.close()
        broker.stop()
        disk.close()


def test_a_full_database_is_a_receiver_fault_with_503_on_onvif(site):
    from lxml import etree
    body = f"<tptz:SetPreset><tptz:ProfileToken>{site['head']}</tptz:ProfileToken>" \
           "<tptz:PresetName>door</tptz:PresetName></tptz:SetPreset>"
    r = httpx.post(f"http://127.0.0.1:{site['onvif'].port}/onvif/ptz_service", content=envelope(body).encode(),
                   headers={"Content-Type": "application/soap+xml; charset=utf-8"}, timeout=30)
    root = etree.fromstring(r.content)
    assert r.status_code == 503, r.text
    assert fault_codes(root)[0] == "Receiver", r.text
    assert root.findtext("s:Body/s:Fault/s:Detail/pt:Error", namespaces=NS) == "storage"
    assert "database" in root.findtext("s:Body/s:Fault/s:Reason/s:Text", namespaces=NS)


def test_a_full_database_is_a_503_reply_on_mqtt(site):
    reply = site["mqtt"].command(SITE, site["head"], "preset", {"action": "save", "name": "gate", "pan_steps": 10,
                                                                 "tilt_steps": 0})
    assert reply["status"] == 503, reply
    assert reply["body"]["error"] == "storage" and "database" in reply["body"]["detail"], reply


def test_a_full_database_is_a_503_on_rest(site):
    r = site["live"].client.post(f"/heads/{site['head']}/presets", json={"name": "yard", "pan_steps": 1,
                                                                        "tilt_steps": 0})
    assert r.status_code == 503 and r.json()["error"] == "storage", r.text
