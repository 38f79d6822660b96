"""A half-size version of the example FLIR rig for tests that render many images (640x480, f = 550 px).

The board, head and mounts are the example rig's (drivers/sim/rigs/ptu-d46.toml); only the camera is
halved, so a render costs a quarter and the geometry (fields of view, board in view at 0, 0) is the same.
"""

import copy
import tomllib

from drivers.sim.rig import rig_from_mapping
from tests.conftest import RIGS

BASE = tomllib.loads((RIGS / "ptu-d46.toml").read_text())


def small_rig_table(*, scene: dict | None = None, **camera) -> dict:
    data = copy.deepcopy(BASE)
    data["camera"].update(width=640, height=480, K=[[550.0, 0.0, 322.0], [0.0, 550.0, 239.0], [0.0, 0.0, 1.0]])
    data["camera"].update(camera)
    if scene is not None:
        data["scene"] = dict(scene)
    return data


def small_rig(*, scene: dict | None = None, **camera):
    """The half-size rig; ``scene`` is its ``[scene]`` table, ``camera`` overrides ``[camera]`` keys."""
    return rig_from_mapping(small_rig_table(scene=scene, **camera))
