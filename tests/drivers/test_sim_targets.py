"""Moving targets in the simulated scene (spec section 12): parsed, moved, rendered at the true pose, told.

The marker is found in the rendered image by OpenCV's own ArUco detector (not the service's code),
where the rig's true model projects the target's true world position at the frame's time.
"""

import json
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest

from calibration.errors import ConfigError
from drivers.sim.rig import rig_from_mapping
from drivers.sim.simulator import Simulator
from drivers.sim.targets import parse_targets
from tests.small_rigs import small_rig, small_rig_table

# 1.5 m in front of the camera (it sits at about (0.81, 0.32, -2.0) looking along +z at pan 0, tilt 0)
CROSSING = {"id": 7, "path": [[0.5, 0.3, -0.5], [1.1, 0.3, -0.5]], "speed_m_s": 0.3}
DETECTOR = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                                   cv2.aruco.DetectorParameters())


def marker_centre(img, marker_id):
    corners, ids, _ = DETECTOR.detectMarkers(img)
    if ids is None:
        return None
    for c, i in zip(corners, ids.ravel()):
        if int(i) == marker_id:
            return c.reshape(4, 2).mean(axis=0)
    return None


@pytest.fixture(scope="module")
def sim():
    s = Simulator(small_rig())
    host, port = s.start_camera()
    s.camera_base = f"http://{host}:{port}"     # the test's note of where its camera listens
    yield s
    s.close()


def test_targets_in_the_rig_file_are_validated_by_key():
    table = small_rig_table(scene={"targets": [dict(CROSSING)]})
    rig = rig_from_mapping(table)
    assert rig.scene.targets[0].id == 7 and rig.scene.targets[0].loop
    for bad, key in (({"speed_m_s": -1}, "scene.targets[0].speed_m_s"),
                     ({"id": 99}, "scene.targets[0].id"),
                     ({"dictionary": "DICT_NOPE"}, "scene.targets[0].dictionary"),
                     ({"path": [[0, 0]]}, "scene.targets[0].path"),
                     ({"colour": "red"}, "scene.targets[0].colour"),
                     ({"kind": "ball"}, "scene.targets[0].kind")):
        with pytest.raises(ConfigError) as e:
            rig_from_mapping(small_rig_table(scene={"targets": [{**CROSSING, **bad}]}))
        assert e.value.key == key, (bad, e.value.key)


def test_a_target_ping_pongs_or_stops_along_its_path():
    loop, stop = parse_targets([{**CROSSING, "start_s": 1.0}, {**CROSSING, "id": 8, "loop": False}])
    assert np.allclose(loop.position(0.5), [0.5, 0.3, -0.5])          # waiting for its start
    assert np.allclose(loop.position(2.0), [0.8, 0.3, -0.5])          # 1 s at 0.3 m/s
    assert np.allclose(loop.position(1.0 + 3.0), [0.8, 0.3, -0.5])    # out to 1.1 (2 s) and 1 s back
    assert np.allclose(stop.position(10.0), [1.1, 0.3, -0.5]) and not stop.moving(10.0)
    assert loop.moving(10.0)


def test_the_marker_is_rendered_where_the_true_pose_sees_it_at_the_exposure(sim):
    sim.set_targets([CROSSING])
    model = sim.rig.model()
    seen = []
    for _ in range(2):
        t = time.monotonic()
        img = sim.renderer.render_head(sim.head, t)
        world = np.array(sim.targets.positions(t)[0]["world"])
        expected = model.project_steps(world[None], *sim.head.steps(t))[0]
        found = marker_centre(img, 7)
        assert found is not None
        assert np.linalg.norm(found - expected) < 1.0, (found, expected)
        seen.append(found)
        time.sleep(0.3)
    assert seen[1][0] - seen[0][0] > 20      # it moved (0.3 m/s at 1.5 m: ~ 60 px in 0.3 s)


def test_the_marker_follows_the_head_while_it_turns(sim):
    """Rendered at the head's true pose while it moves: the marker shifts by the head's turn."""
    sim.set_targets([{**CROSSING, "speed_m_s": 0.0}])
    model = sim.rig.model()
    sim.head.pan.set_velocity(300.0)          # ~15 deg/s
    try:
        time.sleep(0.3)
        t = time.monotonic()
        img = sim.renderer.render_head(sim.head, t)
        expected = model.project_steps(np.array([[0.5, 0.3, -0.5]]), *sim.head.steps(t))[0]
    finally:
        sim.head.pan.set_velocity(0.0)
    found = marker_centre(img, 7)
    assert found is not None and np.linalg.norm(found - expected) < 2.0, (found, expected)
    assert abs(expected[0] - model.project_steps(np.array([[0.5, 0.3, -0.5]]), 0, 0)[0][0]) > 20


def _http(url, body=None):
    req = urllib.request.Request(url, data=None if body is None else json.dumps(body).encode(),
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_truth_tells_each_target_and_the_time_over_http(sim):
    base = sim.camera_base
    code, truth = _http(base + "/sim/targets", [CROSSING])
    assert code == 200 and truth["targets"][0]["id"] == 7
    time.sleep(0.2)
    code, truth = _http(base + "/sim/truth")
    assert code == 200 and abs(truth["time"] - time.time()) < 1.0
    world = truth["targets"][0]["world"]
    assert 0.5 < world[0] < 0.7 and world[1:] == [0.3, -0.5]
    code, err = _http(base + "/sim/targets", [{**CROSSING, "speed_m_s": "fast"}])
    assert code == 400 and err["key"] == "targets[0].speed_m_s"
