"""Rules that live in the core once, and so hold alike on REST, ONVIF and MQTT: preset names and the
preset cap, the dead-man's range. One simulated FLIR head with REST (uvicorn) and ONVIF, shared.
"""

from __future__ import annotations

import pytest

from tests.onvif.conftest import NS, device, fault_codes  # noqa: F401  (device: the shared fixture)

OLD_NAME = "gate;east"     # a name ONVIF's old check (re.match: a valid start was enough) let through


def _set_preset(device, name):
    return device.soap(f"<tptz:SetPreset><tptz:ProfileToken>{device.head}</tptz:ProfileToken>"
                       f"<tptz:PresetName>{name}</tptz:PresetName></tptz:SetPreset>")


def _names(device):
    r = device.live.client.get(f"/heads/{device.head}/presets")
    assert r.status_code == 200, r.text
    return {p["name"] for p in r.json()}


@pytest.fixture
def presets(device):
    """The head's stored presets, emptied after the test."""
    store = device.live.service.store
    yield store
    for name in _names(device):
        store.delete_preset(device.head, name)


def test_onvif_refuses_a_preset_name_rest_could_not_reach(device, presets):
    status, root = _set_preset(device, OLD_NAME)
    assert status == 400 and fault_codes(root) == ["Sender", "InvalidArgVal", "InvalidPresetName"], status
    assert "letters, digits" in root.findtext("s:Body/s:Fault/s:Reason/s:Text", namespaces=NS)
    assert OLD_NAME not in _names(device)
    r = device.live.client.post(f"/heads/{device.head}/presets", json={"name": OLD_NAME, "pan_steps": 0,
                                                                      "tilt_steps": 0})
    assert r.status_code == 422 and "letters, digits" in r.json()["detail"], r.text


def test_a_preset_stored_under_a_name_now_refused_can_be_gone_to_and_deleted(device, presets):
    from pantilt_service.mqtt.wire import parse
    presets.save_preset(device.head, OLD_NAME, 40, 0)     # as an older version stored it
    c = device.live.client
    r = c.post(f"/heads/{device.head}/presets/{OLD_NAME}/goto")
    assert r.status_code == 202 and r.json()["target"]["pan"]["steps"] == 40, r.text
    r = c.delete(f"/heads/{device.head}/presets/{OLD_NAME}")
    assert r.status_code == 204, r.text
    assert OLD_NAME not in _names(device)
    # and ONVIF's RemovePreset and MQTT's delete take it too
    presets.save_preset(device.head, OLD_NAME, 40, 0)
    status, root = device.soap(f"<tptz:RemovePreset><tptz:ProfileToken>{device.head}</tptz:ProfileToken>"
                               f"<tptz:PresetToken>{OLD_NAME}</tptz:PresetToken></tptz:RemovePreset>")
    assert status == 200, fault_codes(root)
    assert OLD_NAME not in _names(device)
    assert parse("preset", f'{{"action": "delete", "name": "{OLD_NAME}"}}'.encode()).command.name == OLD_NAME


def test_a_blank_or_long_preset_name_is_told_not_cut(device, presets):
    c = device.live.client
    for name, words in (("   ", "blank"), ("x" * 65, "at most 64 characters")):
        r = c.post(f"/heads/{device.head}/presets", json={"name": name, "pan_steps": 0, "tilt_steps": 0})
        assert r.status_code == 422 and words in r.json()["detail"], r.text
        assert not r.json()["detail"].startswith("Value error"), r.text


def test_a_head_keeps_at_most_max_presets_on_every_door(device, presets):
    from pantilt_service.core.commands import MAX_PRESETS
    for i in range(MAX_PRESETS):
        presets.save_preset(device.head, f"p{i:03d}", i, 0)
    c = device.live.client
    r = c.post(f"/heads/{device.head}/presets", json={"name": "one-more", "pan_steps": 0, "tilt_steps": 0})
    assert r.status_code == 409 and r.json()["error"] == "too_many", r.text
    assert "delete one first" in r.json()["detail"]
    status, root = _set_preset(device, "one-more")
    assert status == 409 and fault_codes(root) == ["Receiver", "Action", "TooManyPresets"], fault_codes(root)
    # replacing one that is there is no new preset
    r = c.post(f"/heads/{device.head}/presets", json={"name": "p007", "pan_steps": 70, "tilt_steps": 0})
    assert r.status_code == 201, r.text
    assert len(_names(device)) == MAX_PRESETS


@pytest.mark.parametrize("timeout_s", [0.05, 10.5])
def test_the_dead_man_range_is_the_cores_on_every_door(device, timeout_s):
    from pantilt_service.core.commands import DEADMAN_RANGE_S
    from pantilt_service.mqtt.wire import Refused, parse
    lo, hi = DEADMAN_RANGE_S
    r = device.live.client.post(f"/heads/{device.head}/velocity", json={"pan_deg_s": 1.0, "timeout_s": timeout_s})
    assert r.status_code == 422, r.text
    status, root = device.soap(f"<tptz:ContinuousMove><tptz:ProfileToken>{device.head}</tptz:ProfileToken>"
                               '<tptz:Velocity><tt:PanTilt x="0.01" y="0"/></tptz:Velocity>'
                               f"<tptz:Timeout>PT{timeout_s}S</tptz:Timeout></tptz:ContinuousMove>")
    assert status == 400 and fault_codes(root)[-1] == "TimeoutNotSupported", fault_codes(root)
    with pytest.raises(Refused) as e:
        parse("velocity", f'{{"pan_deg_s": 1.0, "timeout_s": {timeout_s}}}'.encode())
    assert e.value.body["error"] == "validation"
    # and the bounds themselves are taken
    for ok in (lo, hi):
        r = device.live.client.post(f"/heads/{device.head}/velocity", json={"pan_deg_s": 0.0, "timeout_s": ok})
        assert r.status_code == 202, r.text
    device.live.client.post(f"/heads/{device.head}/halt")


def test_roles_are_ranked_and_preset_names_ruled_in_one_place():
    """viewer < operator < admin is ranked once (core/roles.py) and the preset-name pattern is written once
    (core/commands.py): a door with its own copy drifts from the others, as ONVIF's re.match did."""
    import re
    from pathlib import Path
    pkg = Path(__file__).resolve().parents[2] / "pantilt_service"
    rank_tables, name_rules = [], []
    for f in sorted(pkg.rglob("*.py")):
        text = f.read_text()
        where = f.relative_to(pkg).as_posix()
        if re.search(r"^\s*RANK\s*[:=]", text, re.M) or re.search(r"""["']viewer["']\s*:\s*0""", text):
            rank_tables.append(where)
        if "[A-Za-z0-9 _." in text:
            name_rules.append(where)
    assert rank_tables == ["core/roles.py"]
    assert name_rules == ["core/commands.py"]
