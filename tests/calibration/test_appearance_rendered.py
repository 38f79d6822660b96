"""calibration.appearance on the simulator's own rendered frames (motion blur, noise, the board behind): what
taking the head's motion out buys.

A marker crosses the view at 10 deg/s; the head stands 0.4 s (a tracker waiting for its first detections),
then slews at 60 deg/s (the tracker's top rate) until it is on the target, then turns with it. Frames come at
4 a second (what the service's marker tracks get on this machine), on a virtual clock. The clicked region (the
marker's pixel in the first frame) is followed twice over the same frames: with the homography K R K^-1 of
the head's turn between exposures, and without (the image motion searched for as a whole). The error is from
the marker's true centre, projected by the simulator's model.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.appearance import RegionFollower, homography_pix1_pix0, rotation_cam1_cam0
from drivers.sim.camera import Renderer
from drivers.sim.targets import SceneTargets, parse_targets
from tests.small_rigs import small_rig

RATE_DEG_S, FPS, SLEW_DEG_S, WAIT_S, DURATION_S = 10.0, 4.0, 60.0, 0.4, 3.0
DISTANCE, START_DEG, SIZE_PX = 1.5, 8.0, 48


class Pursuing:
    """The head's true angles over virtual time (the renderer's head): still, slewing, then on the target."""

    def __init__(self, bearing_deg):
        self.bearing_deg = bearing_deg

    def pan_deg(self, t: float) -> float:
        # pan steps grow to the left in this rig's image: the target, to the right, is at negative pan
        return -min(max(0.0, SLEW_DEG_S * (t - WAIT_S)), self.bearing_deg(t))

    def clock(self) -> float:
        return 0.0

    def angles(self, t: float):
        return math.radians(self.pan_deg(t)), 0.0

    def moving(self, t: float) -> bool:
        return True

    def idle_for(self, t: float) -> float:
        return 0.0


@pytest.fixture(scope="module")
def rendered():
    """(model, exposure times, frames, head steps at each, the marker's true pixel in each)."""
    rig = small_rig()
    model = rig.model()
    renderer = Renderer(rig, seed=0)
    centre = np.linalg.inv(model.T_cam_world(0.0, 0.0))[:3, 3]

    def ahead(deg):
        return [float(centre[0] + DISTANCE * math.tan(math.radians(deg))), float(centre[1]), float(centre[2] + DISTANCE)]
    targets = SceneTargets(parse_targets([{"id": 7, "path": [ahead(START_DEG), ahead(70.0)], "loop": False,
                                           "speed_m_s": DISTANCE * math.radians(RATE_DEG_S)}]), clock=lambda: 0.0)
    renderer.targets = targets

    def world(t):
        return np.asarray(targets.positions(t)[0]["world"], float)

    def bearing_deg(t):
        return math.degrees(math.atan2(world(t)[0] - centre[0], DISTANCE))
    head = Pursuing(bearing_deg)
    rng = np.random.default_rng(1)
    times = np.arange(0.0, DURATION_S, 1.0 / FPS)
    frames, steps, truth = [], [], []
    for t in times:
        frames.append(renderer.render_head(head, t, rng))
        s = model.steps_from_angles(*head.angles(t))
        steps.append(s)
        truth.append(model.project_steps(world(t)[None], *s)[0])
    return model, times, frames, steps, np.array(truth)


def follow(rendered, remove_head_motion: bool):
    """Per frame after the first: the error from the truth in pixels (NaN where lost)."""
    model, times, frames, steps, truth = rendered
    follower = RegionFollower(frames[0], truth[0], SIZE_PX, times[0])
    ref = steps[0]
    errors = []
    for k in range(1, len(frames)):
        H = homography_pix1_pix0(model.K, rotation_cam1_cam0(model, ref, steps[k])) if remove_head_motion else None
        found = follower.step(frames[k], H, times[k])
        if found.lost:
            errors.append(math.nan)
            continue
        ref = steps[k]
        errors.append(float(np.linalg.norm(found.centre - truth[k])))
    return np.array(errors)


def test_the_scene_is_what_the_measurement_says(rendered):
    _, _, _, _, truth = rendered
    jumps = np.linalg.norm(np.diff(truth, axis=0), axis=1)
    # during the slew the marker jumps ~65 px between frames in the image; once the head is on it, it stays put
    assert jumps.max() > 50 and np.linalg.norm(truth[-1] - truth[-2]) < 5, jumps.round(1)


def test_with_the_heads_motion_taken_out_the_clicked_region_is_followed_through_the_slew(rendered):
    errors = follow(rendered, remove_head_motion=True)
    assert not np.isnan(errors).any(), errors.round(2)
    # figures on this rig: RMS 0.4 px, max 0.6 px (the search's own error and the marker's slight perspective)
    assert math.sqrt(np.mean(errors ** 2)) < 1.0 and errors.max() < 2.0, errors.round(2)


def test_without_it_the_same_frames_lose_the_region_at_the_slew(rendered):
    errors = follow(rendered, remove_head_motion=False)
    lost = np.isnan(errors)
    # the first frame of the slew is beyond the search, and the target is never found again (10 of 11 lost)
    assert lost.sum() > len(errors) / 2, errors.round(2)
