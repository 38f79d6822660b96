"""Refusals in the operator's words: a go-to beyond the limits answered in degrees when it was asked in
degrees (steps beside them), no validator prefixes ("Value error, "), no parser paths
("schedules[1].every"). The structured ``errors`` of a 422 keep their ``loc`` for programs.
Real app under uvicorn, a simulated FLIR PTU over TCP (tilt limits -907..604 steps: -46.6..31.1 deg).
"""

from __future__ import annotations

import pytest


HEAD = "ptu1"


@pytest.fixture(scope="module")
def live(module_harness):
    return module_harness.stack("flir-ptu", camera=False)


def test_a_goto_beyond_the_limits_in_degrees_is_refused_in_degrees(live):
    r = live.client.post(f"/heads/{HEAD}/move", json={"tilt_deg": -80})
    assert r.status_code == 422 and r.json()["error"] == "limit", r.text
    detail = r.json()["detail"]
    assert detail.startswith("tilt -80 deg is below the tilt limit -46.6 deg"), detail
    assert "-907 to 604 steps" in detail, detail            # steps beside them
    assert r.json()["axis"] == "tilt" and r.json()["limits"] == [-907, 604]
    r = live.client.post(f"/heads/{HEAD}/move", json={"pan_deg": 200, "tilt_deg": 0})
    assert r.status_code == 422 and "pan 200 deg is above the pan limit" in r.json()["detail"], r.text
    # asked in steps, answered in steps
    r = live.client.post(f"/heads/{HEAD}/move", json={"tilt_steps": -2000})
    assert r.status_code == 422 and "-2000 steps" in r.json()["detail"], r.text
    # a preset saved in degrees beyond them, too
    r = live.client.post(f"/heads/{HEAD}/presets", json={"name": "sky", "pan_deg": 0, "tilt_deg": 60})
    assert r.status_code == 422 and "tilt 60 deg is above the tilt limit 31.1 deg" in r.json()["detail"], r.text
    assert live.sim.true_steps() == (0, 0)


@pytest.mark.parametrize("path,body", [
    ("/heads/ptu1/move", {"pan_deg": 1, "pan_steps": 2}),
    ("/heads/ptu1/presets", {"name": "a", "tilt_deg": 1, "tilt_steps": 2}),
])
def test_validation_refusals_have_no_validator_prefix(live, path, body):
    r = live.client.post(path, json=body)
    assert r.status_code == 422, r.text
    assert "Value error" not in r.json()["detail"] and "not both" in r.json()["detail"], r.text
    assert all("Value error" not in e["msg"] for e in r.json()["errors"])
    assert r.json()["errors"][0]["loc"][0] == "body"          # programs keep where it was


def test_a_schedule_refusal_counts_schedules_as_people_do(live):
    r = live.client.put(f"/heads/{HEAD}/schedules", json=[{"kind": "verify", "every": "1h"},
                                                          {"kind": "verify", "every": "0s"}])
    assert r.status_code == 422, r.text
    assert r.json()["detail"].startswith("schedule 2: every "), r.text
    assert "schedules[" not in r.json()["detail"]
    assert r.json()["key"] == "schedules[1].every"           # the key stays exact, for programs


def test_mqtt_validation_replies_have_no_validator_prefix():
    from pantilt_service.mqtt.wire import Refused, parse
    with pytest.raises(Refused) as e:
        parse("move", b'{"pan_deg": 1, "pan_steps": 2}')
    assert e.value.body["error"] == "validation"
    assert "Value error" not in e.value.body["detail"] and "not both" in e.value.body["detail"]
