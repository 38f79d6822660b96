"""The ONVIF door's event loop never waits for the disk (issue 20).

Another connection holds the service's SQLite file locked for a while (a slow or busy disk, as far as a
writer can tell): a preset write, a Stop's audit record and a nonce claim then wait for it, but on other
threads. Meanwhile GetSystemDateAndTime (which touches no store) must still be answered at once, and a
Stop must be answered (and the head halted) before the lock goes.
"""

import contextlib
import sqlite3
import threading
import time

import pytest

from tests.onvif.conftest import NS, serving

HOLD_S = 3.0     # how long the disk is held in the claim test: longer than PROMPT_S, so a wait behind it shows
PROMPT_S = 2.0   # "at once" on a loaded 2-core machine; what used to wait, waited the store's 10 s busy timeout


@contextlib.contextmanager
def disk_held(dev):
    con = sqlite3.connect(dev.control.service.store.path, isolation_level=None)
    con.execute("BEGIN IMMEDIATE")   # every other writer waits (the store's busy timeout is 10 s)
    try:
        yield
    finally:
        con.execute("ROLLBACK")
        con.close()


def in_thread(fn, *args):
    out = {}

    def run():
        out["t0"] = time.monotonic()
        out["result"] = fn(*args)
        out["t1"] = time.monotonic()
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, out


def timed(fn, *args):
    t0 = time.monotonic()
    r = fn(*args)
    return r, time.monotonic() - t0


def clock_call(dev):
    return dev.soap("<tds:GetSystemDateAndTime/>", path="device_service", user=None)


@pytest.fixture(scope="module")
def local_device(tmp_path_factory):
    """No users: nothing to claim, so the writes that wait for the disk are the commands' own."""
    with serving(tmp_path_factory.mktemp("onvif-loop")) as start:
        yield start(users=())


def test_a_preset_write_waits_for_the_disk_off_the_loop(local_device):
    dev, head = local_device, local_device.head
    with disk_held(dev):
        saving, saved = in_thread(dev.soap, f"<tptz:SetPreset><tptz:ProfileToken>{head}</tptz:ProfileToken>"
                                            "<tptz:PresetName>door</tptz:PresetName></tptz:SetPreset>")
        time.sleep(0.2)   # the SetPreset is waiting for the disk now
        (status, _), took = timed(clock_call, dev)
        assert status == 200 and took < PROMPT_S, f"GetSystemDateAndTime waited {took:.2f} s behind a preset write"
        assert "result" not in saved, "the preset was written while the disk was held?"
    saving.join(10)
    status, root = saved["result"]
    assert status == 200 and root.find(".//{http://www.onvif.org/ver20/ptz/wsdl}PresetToken").text == "door"
    status, _ = dev.soap(f"<tptz:RemovePreset><tptz:ProfileToken>{head}</tptz:ProfileToken>"
                         "<tptz:PresetToken>door</tptz:PresetToken></tptz:RemovePreset>")
    assert status == 200


def test_a_stop_is_answered_and_the_head_halted_before_its_record_reaches_the_disk(local_device):
    dev, head = local_device, local_device.head
    r = dev.live.client.post(f"/heads/{head}/velocity", json={"pan_deg_s": 10.0, "timeout_s": 5.0})
    assert r.status_code == 202, r.text
    with disk_held(dev):
        (status, _), took = timed(dev.soap, f"<tptz:Stop><tptz:ProfileToken>{head}</tptz:ProfileToken></tptz:Stop>")
        assert status == 200 and took < PROMPT_S, f"Stop was answered after {took:.2f} s, waiting for its record"
        a = dev.true_steps()[0]
        time.sleep(0.5)
        assert abs(dev.true_steps()[0] - a) < 60, "the head kept turning after Stop was answered"
    records = dev.live.client.get("/audit", params={"head": head}).json()
    assert any(r["action"] == "halt" and r["detail"]["origin"] == "onvif" for r in records), "its record followed"


def test_nonce_claims_wait_for_the_disk_off_the_loop(device):
    dev = device   # with users: every authenticated request claims its nonce
    body = f"<tptz:GetStatus><tptz:ProfileToken>{dev.head}</tptz:ProfileToken></tptz:GetStatus>"
    with disk_held(dev):
        asking, asked = in_thread(dev.soap, body)
        time.sleep(0.2)
        (status, _), took = timed(clock_call, dev)
        assert status == 200 and took < PROMPT_S, f"GetSystemDateAndTime waited {took:.2f} s behind a nonce claim"
        time.sleep(HOLD_S - 0.2 - took)
        assert "result" not in asked, "a token was accepted before its nonce was claimed"
    asking.join(10)
    status, root = asked["result"]
    assert status == 200 and root.find(".//tt:MoveStatus", NS) is not None
