"""The nominal head: what the core assumes about a head it has no calibration for (pure functions).

An uncalibrated ``CenterFov`` turns the head by the angles a nominal lens puts the image point at.
Every assumption that takes is stated here, once:

- **The lens** is a pinhole (no distortion) of field of view ``heads.fov_deg`` (horizontal,
  vertical), else :data:`DEFAULT_HFOV_DEG` across with the image's aspect (the camera's last
  image, else :data:`DEFAULT_ASPECT`).
- **The mounting** is MODEL.md's reference head (and the example rigs'): the pan axis points up,
  the camera looks along the tilt frame's y axis with image right along the tilt axis (x) and image
  up along z, on axes that meet (parallax ignored), tilt 0 level. Angles follow the right-hand rule,
  so a positive pan step turns the view LEFT and a positive tilt step turns it UP.
- **The unit's steps** count that way, whatever the protocol: :func:`view_sense` is the one place
  a head whose positive steps turn the other way would be told apart. A unit's direction options
  (pelco-d's ``pan_direction`` / ``tilt_direction`` in ``[heads.options]``) are applied by its driver,
  which hands the core steps in the driver's own sense; they say nothing about the view. Pelco-D's
  sense is its wire's ("right" and "up" are positive): on an upright dome whose "right" turns the
  picture right, positive pan turns the view right, against the reference head (the example
  simulator rigs share the reference geometry). A head like that, or one mounted otherwise (hung
  upside down, a camera turned in its bracket), gets uncalibrated FOV moves the wrong way round
  until :func:`view_sense` is told or the head is calibrated; a calibration measures all of it.
"""

from __future__ import annotations

import math

DEFAULT_HFOV_DEG = 60.0       # a nominal lens when neither a calibration nor heads.fov_deg says better
DEFAULT_ASPECT = (4, 3)       # ... and the image's aspect when no image has been read yet

NOTE = ("no active calibration: the move assumed a nominal field of view and MODEL.md's reference mounting; "
        "calibrate the head for exact FOV moves")


def fov_pixel(x: float, y: float, width: int, height: int) -> tuple[float, float]:
    """The pixel (u, v) the FOV point (x, y) in -1..1 (x right, y up) names in a ``width`` x ``height`` image."""
    return (x + 1.0) / 2.0 * width, (1.0 - y) / 2.0 * height


def nominal_fov_deg(image_size: tuple[int, int] | None, fov_deg: tuple[float, float] | None) -> tuple[float, float]:
    """(horizontal, vertical) field of view: configured, else ``DEFAULT_HFOV_DEG`` with the image's aspect."""
    if fov_deg is not None:
        return float(fov_deg[0]), float(fov_deg[1])
    w, h = image_size if image_size else DEFAULT_ASPECT
    t = math.tan(math.radians(DEFAULT_HFOV_DEG) / 2.0)
    return DEFAULT_HFOV_DEG, math.degrees(2.0 * math.atan(t * h / w))


def view_sense(head_config) -> tuple[int, int]:
    """(pan, tilt): +1 where a positive step turns the view as the reference head's (pan left, tilt up), -1 not.

    Every head is the reference head here (see the module docstring); this is the hook for a
    configuration key that says otherwise, should one be added.
    """
    return 1, 1


def fov_turn(x: float, y: float, tilt_deg: float, fov_deg: tuple[float, float]) -> tuple[float, float]:
    """(dpan, dtilt) degrees of the reference head that bring the FOV point (x, y) to the image centre.

    ``tilt_deg``: the current tilt in the reference head's angles. A pinhole camera of field of
    view ``fov_deg`` on the reference mounting (module docstring): a point right of the centre needs
    negative pan.
    """
    tx = x * math.tan(math.radians(fov_deg[0]) / 2.0)
    ty = y * math.tan(math.radians(fov_deg[1]) / 2.0)
    b = math.radians(tilt_deg)
    # the target's direction in the pan frame: tilt frame (tx, 1, ty) turned by the current tilt about x
    px, py, pz = tx, math.cos(b) - ty * math.sin(b), math.sin(b) + ty * math.cos(b)
    # the optical axis at pan a', tilt b' is Rz(a') (0, cos b', sin b'); here relative to the current pan
    dpan = math.degrees(math.atan2(-px, py))
    new_tilt = math.degrees(math.atan2(pz, math.hypot(px, py)))
    return round(dpan, 6), round(new_tilt - tilt_deg, 6)


def nominal_model(image_size: tuple[int, int], fov_deg: tuple[float, float], resolution_rad: tuple[float, float]):
    """A ``HeadModel`` of the nominal head: the pinhole lens of ``fov_deg`` centred in the image, the
    reference mounting on axes that meet (camera looking along the tilt frame's y, image right along x,
    image down along -z), tilt 0 level, the world the base's frame; ``resolution_rad`` (pan, tilt) per step.
    """
    import numpy as np

    from calibration.model import HeadModel
    w, h = int(image_size[0]), int(image_size[1])
    fx = (w / 2.0) / math.tan(math.radians(fov_deg[0]) / 2.0)
    fy = (h / 2.0) / math.tan(math.radians(fov_deg[1]) / 2.0)
    K = np.array([[fx, 0.0, (w - 1) / 2.0], [0.0, fy, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    return HeadModel(K=K, dist=np.zeros(5), image_size=(w, h), pan_scale=float(resolution_rad[0]),
                     tilt_scale=float(resolution_rad[1]), T_tilt_cam=reference_mounting(), T_base_world=np.eye(4))


def reference_mounting():
    """T_tilt_cam (4, 4) of MODEL.md's reference head: the camera looks along the tilt frame's y axis,
    image right along x, image down along -z (``rotvec = [-pi/2, 0, 0]``), on axes that meet."""
    import numpy as np
    T = np.eye(4)
    T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]
    return T
