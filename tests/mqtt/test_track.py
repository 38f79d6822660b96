"""The track verb over a real Mosquitto (spec section 12: every door takes the REST bodies), and a track
started over REST ended by another door's move (MQTT's), the head then where that move put it."""

from __future__ import annotations

import time

import numpy as np

from .conftest import wait_for


def test_track_over_mqtt_follows_external_detections_and_another_doors_move_ends_it(mqtt_serve, client):
    from tests.service.conftest import truth_result
    host = mqtt_serve("lab1", "flir-ptu")
    h, sim = host.head, host.sims[0]
    assert host.live.client.put(f"/heads/{h}/calibration", json=truth_result(sim, h)).status_code == 200
    c = client("op", "pantilt/lab1/+/reply")
    model = sim.rig.model()
    # a still point 8 degrees right of the view's centre, 3 m ahead
    T = np.linalg.inv(model.T_cam_world(0.0, 0.0))
    world = T[:3, 3] + 3.0 * (T[:3, 2] + np.tan(np.radians(8.0)) * T[:3, 0])

    r = c.command("lab1", h, "track", {"target": "external", "lost_after_s": 5})
    assert r["status"] == 202 and r["body"]["state"] == "acquiring", r
    # detections at 10 Hz until the target is held (or 10 s: a loaded machine delays each round trip,
    # not what the track converges to)
    start, end = time.monotonic(), time.monotonic() + 10.0
    while time.monotonic() < end:
        px = model.project_steps(world[None], *sim.sim.head.steps())[0]
        if time.monotonic() - start > 2.5 and np.linalg.norm(px - model.principal_point) < 20.0:
            break
        r = c.command("lab1", h, "track", {"action": "detection", "time": time.time(), "pixel": [float(v) for v in px]})
        assert r["status"] == 202 and r["body"]["state"] in ("acquiring", "tracking"), r
        time.sleep(0.1)
    assert r["body"]["state"] == "tracking" and r["body"]["model"] == "calibration"
    px = model.project_steps(world[None], *sim.sim.head.steps())[0]
    # it was 8 degrees (~150 px) out; held within the FLIR's base speed (31 steps/s: below half of it, an
    # axis rests, so a still target settles within ~8 steps, 15 px here)
    assert np.linalg.norm(px - model.principal_point) < 20.0, px

    r = c.command("lab1", h, "track", {"action": "stop"})
    assert r["status"] == 200 and r["body"]["state"] == "stopped" and r["body"]["reason"] == "stopped"
    r = c.command("lab1", h, "track", {"action": "sideways"})
    assert r["status"] == 422 and "action" in r["body"]["detail"]
    # a clicked region's body reaches the core as over REST: its fields checked, then the core's answer (this
    # head has no camera to take the region from)
    r = c.command("lab1", h, "track", {"target": {"pixel": [10, 10], "size_px": 0}})
    assert r["status"] == 422 and "size_px" in r["body"]["detail"], r
    r = c.command("lab1", h, "track", {"target": {"pixel": [10, 10], "size_px": 32}})
    assert r["status"] == 404 and "follow a clicked region" in r["body"]["detail"], r

    # a track started over REST, moving; an MQTT move ends it, and the head goes where that move said
    host.live.client.post(f"/heads/{h}/track", json={"target": "external"})
    for k in range(4):
        host.live.client.post(f"/heads/{h}/track/detections",
                              json={"time": time.time(), "pixel": [float(model.principal_point[0] + 300 - 20 * k),
                                                                    float(model.principal_point[1])]})
        time.sleep(0.1)
    wait_for(lambda: sim.sim.head.moving(), 3.0, what="the head following")
    r = c.command("lab1", h, "move", {"pan_steps": 100, "tilt_steps": 0})
    assert r["status"] == 202 and r["body"]["accepted"] and not r["body"].get("superseded"), r
    wait_for(lambda: host.live.client.get(f"/heads/{h}/track").json()["state"] == "stopped", 1.0,
             what="the track ending")
    s = host.live.client.get(f"/heads/{h}/track").json()
    assert s["reason"].startswith("superseded"), s
    host.live.wait_idle(h)
    assert np.allclose(sim.sim.head.steps(), (100, 0), atol=1)


def test_several_heads_follow_one_target_over_mqtt_on_the_sites_targets_topic(mqtt_serve, client):
    """``pantilt/<site>/_targets/cmd/track``: the body of ``POST /targets/track``, its detections and its stop."""
    import json
    import math

    from calibration import synthetic_heads as sh
    from calibration import triangulation as tr
    from calibration.result import result_from_model
    host = mqtt_serve("lab1", "flir-ptu", n=2)
    a, b = host.heads
    # b stands 40 degrees round the board from a (its calibration says so; its steps are its simulator's)
    models = {a: host.sims[0].rig.model()}
    models[b] = sh.moved_about(models[a], math.radians(-40), [0.7, 0.5, 0.0])
    for h, m in models.items():
        res = json.loads(json.dumps(result_from_model(m, head=h, rms_px=0.1, stations=20),
                                    default=lambda o: o.tolist() if hasattr(o, "tolist") else float(o)))
        assert host.live.client.put(f"/heads/{h}/calibration", json=res).status_code == 200
    c = client("op", "pantilt/lab1/_targets/reply")
    r = c.command("lab1", "_targets", "track", {"heads": [a, b], "target": "external"})
    assert r["status"] == 202 and r["body"]["state"] == "acquiring" and set(r["body"]["heads"]) == {a, b}, r
    X = [0.8, 0.45, -0.7]
    for _ in range(3):
        for h, sim in zip((a, b), host.sims):
            px = tr.pixels_at_steps(models[h], np.array([X]), np.array(sim.sim.head.steps(), float))[0]
            r = c.command("lab1", "_targets", "track", {"action": "detection", "head": h, "time": time.time(),
                                                        "pixel": [float(v) for v in px]})
            assert r["status"] == 202, r
    view = wait_for(lambda: (v := host.live.client.get("/targets/track").json())["fixes"] and v, 5,
                    what="a fix of the point")
    assert view["state"] == "tracking" and np.linalg.norm(np.subtract(view["last_fix"]["world"], X)) < 0.02, view
    r = c.command("lab1", "_targets", "track", {"action": "stop"})
    assert r["status"] == 200 and r["body"]["state"] == "stopped" and r["body"]["reason"] == "stopped", r
    r = c.command("lab1", "_targets", "track", {"heads": [a], "target": "external"})
    assert r["status"] == 422 and "heads" in r["body"]["detail"], r
    r = c.command("lab1", "_targets", "aim", {"heads": [a, b], "target": "external"})
    assert r["status"] == 404 and r["body"]["error"] == "unknown_verb", r
