"""The broker and the service come and go: the last will, a broker restart mid-stream, local control."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from .conftest import PASSWORDS, wait_for

ROOT = Path(__file__).resolve().parents[2]
# Debian 12's Mosquitto 2.0.11 checks for silent clients every few seconds: a frozen client's will came
# 6.3-8.4 s after it froze at keep-alive 2 s (1.5 x 2 = 3 s), in eight runs on a loaded machine
KEEPALIVE_SWEEP_S = 7.0


def write_config(path: Path, sim, broker, site="lab1", keepalive=2) -> Path:
    path.write_text(f"""
[server]
host = "127.0.0.1"
port = 0
database = "{path.parent / (site + '.db')}"

[[heads]]
id = "ptu1"
protocol = "{sim.protocol}"
port = "{sim.url}"
baudrate = {sim.rig.head.baudrate}
timeout = 0.5

[mqtt]
url = "{broker.url}"
site = "{site}"
username = "{site}"
password = "{PASSWORDS[site]}"
keepalive_s = {keepalive}
""")
    return path


def start_serve(config: Path) -> tuple[subprocess.Popen, str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "pantilt_service.cli", "serve", "--config", str(config)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=config.parent)
    end = time.monotonic() + 90   # a loaded CI machine imports OpenCV and FastAPI slowly
    while time.monotonic() < end:
        line = proc.stdout.readline()
        m = re.search(r"(http://127\.0\.0\.1:\d+)/ ", line)
        if m:
            import threading
            threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
            return proc, m.group(1)
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise RuntimeError("pantilt serve did not start")


def test_the_last_will_marks_a_killed_service_offline_within_its_keepalive(tmp_path, broker, client, sim_factory):
    keepalive = 2
    sim = sim_factory("flir-ptu", camera=False)
    proc, url = start_serve(write_config(tmp_path / "lab1.toml", sim, broker, keepalive=keepalive))
    watch = client("viewer", "pantilt/lab1/availability", "pantilt/lab1/ptu1/state")

    def offline_after(t0, n):
        """Seconds from t0 until the n-th 'offline' arrived."""
        def nth():
            got = [a for t, p, _r, a in watch.arrivals if t == "pantilt/lab1/availability" and p == b"offline"]
            return got[n - 1] if len(got) >= n else None
        return wait_for(nth, 20, what=f"offline #{n}") - t0

    try:
        watch.retained("pantilt/lab1/availability", 15, lambda p: p == b"online")
        state = json.loads(watch.retained("pantilt/lab1/ptu1/state", 15, lambda p: json.loads(p)["connected"]))
        assert state["id"] == "ptu1" and state["move_status"] == "IDLE"
        # frozen (a hung host, a cut cable: the socket stays open): the broker waits 1.5 x the keep-alive
        os.kill(proc.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        frozen = offline_after(t0, 1)
        os.kill(proc.pid, signal.SIGCONT)
        watch.retained("pantilt/lab1/availability", 10, lambda p: p == b"online")   # it reconnects by itself
        time.sleep(0.5)
        # killed: the kernel closes its socket and the broker says so at once
        os.kill(proc.pid, signal.SIGKILL)
        t0 = time.monotonic()
        killed = offline_after(t0, 2)
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        proc.kill()
        proc.wait(5)
    # Mosquitto 2.0 sweeps for silent clients every few seconds: 1.5 x the keep-alive, plus up to that sweep
    assert 1.5 * keepalive - 0.2 <= frozen <= 1.5 * keepalive + KEEPALIVE_SWEEP_S, \
        f"offline {frozen:.2f} s after the host froze"
    assert killed <= 1.5 * keepalive, f"offline {killed:.2f} s after the kill"
    late = client("viewer", "pantilt/lab1/availability")
    assert late.retained("pantilt/lab1/availability", 5) == b"offline"   # retained for whoever comes later


def test_a_clean_stop_says_offline_at_once(mqtt_serve, client):
    host = mqtt_serve("lab2")
    watch = client("viewer", "pantilt/lab2/availability")
    watch.retained("pantilt/lab2/availability", 5, lambda p: p == b"online")
    t0 = time.monotonic()
    host.adapter.stop()
    watch.retained("pantilt/lab2/availability", 2, lambda p: p == b"offline")
    assert time.monotonic() - t0 < 2


def test_broker_restart_mid_stream_loses_and_doubles_nothing_and_state_comes_back(mqtt_serve, client, broker):
    host = mqtt_serve("lab1")
    h = host.head
    # the commander keeps its session across the restart, as the fleet does (MQTT 5 session expiry)
    c = client("op", "pantilt/lab1/+/reply", client_id="commander")
    n, step = 30, 5
    rids = [f"r{i}" for i in range(n)]
    for i, rid in enumerate(rids):
        c.publish(f"pantilt/lab1/{h}/cmd/move", {"pan_steps": step, "relative": True, "request_id": rid})
        if i == 10:
            broker.stop()          # SIGTERM: Mosquitto writes its sessions and retained messages
            time.sleep(0.5)
            broker.start()
        time.sleep(0.05)
    for rid in rids:
        c.wait_reply(rid, 20)
    # a reply may come twice (QoS 1 is at least once, and so is a resent command): each says done or duplicate
    replies = {rid: [(r["status"], r["body"].get("error")) for r in c.replies_to(rid)] for rid in rids}
    odd = {rid: s for rid, s in replies.items() if (202, None) not in s or not set(s) <= {(202, None),
                                                                                          (409, "duplicate")}}
    assert not odd, odd
    host.live.wait_idle(h)
    assert host.worker().state().pan_steps == n * step, "a command was lost or done twice"
    done = [a["detail"].get("request_id") for a in host.live.service.store.audit_log(h, 1000)
            if a["action"] == "move" and a["detail"]]
    assert sorted(done) == sorted(rids), "each command executed exactly once"

    # local control goes on without the broker; the state is republished once it is back, even to a
    # broker that lost its retained messages
    broker.stop()
    r = host.live.client.post(f"/heads/{h}/move", json={"pan_steps": 400})
    assert r.status_code == 202
    host.live.wait_idle(h)
    (broker.dir / "mosquitto.db").unlink()
    broker.start()
    t0 = time.monotonic()
    fresh = client("viewer", f"pantilt/lab1/{h}/state")
    fresh.retained(f"pantilt/lab1/{h}/state", 5, lambda p: json.loads(p)["pan"]["steps"] == 400)
    assert time.monotonic() - t0 < 5
    avail = client("viewer", "pantilt/lab1/availability")
    assert avail.retained("pantilt/lab1/availability", 5) == b"online"

    # nothing changed while it was away, and it forgot everything: republished all the same
    broker.stop()
    (broker.dir / "mosquitto.db").unlink()
    broker.start()
    t0 = time.monotonic()
    again = client("viewer", f"pantilt/lab1/{h}/state", f"pantilt/lab1/{h}/presets", "pantilt/lab1/availability")
    again.retained(f"pantilt/lab1/{h}/state", 5, lambda p: json.loads(p)["pan"]["steps"] == 400)
    again.retained(f"pantilt/lab1/{h}/presets", 5)
    assert again.retained("pantilt/lab1/availability", 5) == b"online"
    assert time.monotonic() - t0 < 5


def test_a_head_no_longer_configured_is_cleared_from_the_broker(broker, client, mqtt_serve):
    """A retained state from before a head was renamed or removed would show a ghost at the fleet."""
    old = client("lab1")
    old.publish("pantilt/lab1/oldhead/state", json.dumps({"id": "oldhead", "connected": True}), retain=True)
    old.publish("pantilt/lab1/oldhead/presets", "[]", retain=True)
    time.sleep(0.3)
    mqtt_serve("lab1")
    watch = client("viewer", "pantilt/lab1/+/state")
    wait_for(lambda: not any(t == "pantilt/lab1/oldhead/state" for t, _p, _r, _pr in watch.seen)
             and any(t == "pantilt/lab1/ptu1/state" for t, _p, _r, _pr in watch.seen), 5,
             what="only the configured head retained")


def test_commands_queued_while_a_host_was_away_run_only_if_they_have_not_expired(mqtt_serve, client):
    host = mqtt_serve("lab1")
    c = client("op", "pantilt/lab1/+/reply", "pantilt/lab1/availability")
    link = host.adapter.link.client
    link.loop_stop()                  # the host's network goes: no DISCONNECT, the broker keeps its session
    link.socket().close()
    c.retained("pantilt/lab1/availability", 5, lambda p: p == b"offline")
    c.publish("pantilt/lab1/ptu1/cmd/move", {"pan_steps": 300, "request_id": "stale", "expires_at": time.time() + 0.5})
    c.publish("pantilt/lab1/ptu1/cmd/move", {"pan_steps": 120, "request_id": "fresh", "expires_at": time.time() + 30})
    time.sleep(1.0)
    link.reconnect()                  # back: the broker delivers what it queued
    link.loop_start()
    stale, fresh = c.wait_reply("stale"), c.wait_reply("fresh")
    assert stale["status"] == 409 and stale["body"]["error"] == "expired", stale
    assert fresh["status"] == 202, fresh
    host.live.wait_idle("ptu1")
    assert host.worker().state().pan_steps == 120
    assert not any("300" in m for m in host.moves_on_wire())
