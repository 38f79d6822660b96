"""core/view.py: which step directions turn a head's view right and up, from a model (pure functions)."""

import copy
import tomllib

import numpy as np

from drivers.sim.rig import rig_from_mapping
from pantilt_service.core.view import head_view_signs, image_shift, nominal_model, view_signs
from tests.service.conftest import RIG_FILES


def rig_model(**changes):
    table = copy.deepcopy(tomllib.loads(RIG_FILES["flir-ptu"].read_text()))
    for k, v in changes.items():
        table["T_tilt_cam"][k] = v
    return rig_from_mapping(table).model()


def test_the_reference_mounting_turns_left_with_positive_pan_and_up_with_positive_tilt():
    m = rig_model()
    assert view_signs(m, 0, 0) == (-1, 1)
    assert view_signs(m, 2500, -800) == (-1, 1) == view_signs(m)
    # the scene on the principal ray moves right in the image after a positive pan, down after a positive tilt
    assert image_shift(m, 0, 0, "pan") > 0 and image_shift(m, 0, 0, "tilt") > 0


def test_a_camera_upside_down_or_steps_counted_the_other_way_flip_the_signs():
    assert view_signs(rig_model(rotvec=[0.0, 2.221441, 2.221441])) == (1, -1)
    m = rig_model()
    assert view_signs(m.copy(pan_scale=-m.pan_scale)) == (1, 1)
    assert view_signs(m.copy(tilt_scale=-m.tilt_scale)) == (-1, -1)


def test_the_nominal_head_is_the_reference_one_times_its_view_sense():
    assert head_view_signs(None, (8.976e-4, 8.976e-4), (1, 1), 100, -50) == {"pan": -1, "tilt": 1}
    assert head_view_signs(None, (None, None), (-1, 1), None, None) == {"pan": 1, "tilt": 1}
    assert view_signs(nominal_model(1.7e-4, 1.7e-4, sense=(1, -1))) == (-1, -1)


def test_looking_along_the_pan_axis_falls_back_to_home_where_it_is_degenerate():
    m = nominal_model(1e-3, np.pi / 2 / 1000)
    assert abs(image_shift(m, 0, 1000, "pan")) < 1e-9   # tilted straight up: a pan turns the image about its centre
    assert view_signs(m, 0, 1000) == view_signs(m, 0, 0) == (-1, 1)
    # past the zenith the camera looks back upside down: right is the other way round, and up stays up
    assert view_signs(m, 0, 1100) == (1, 1)
