"""A pixel's line of sight: its ray in the world with the head at given steps, and the point seen on it.

The other half of pointing at what the camera shows: :func:`center_target` turns a clicked pixel into
a world point (at a depth along its ray, or where the ray meets a plane), which
:func:`calibration.reposition.solve` then brings to the principal point.
"""

from __future__ import annotations

import math

import numpy as np

from .chain import Chain, outside_image_message
from .errors import PointingError
from .model import HeadModel


def check_pixel(model: HeadModel, pixel) -> np.ndarray:
    """``pixel`` as (2,) floats, refused (PointingError) outside the image or past the distortion's turning radius."""
    px = np.asarray(pixel, dtype=float)
    if px.shape != (2,) or not np.isfinite(px).all():
        raise PointingError(f"the pixel must be two finite numbers (u, v), not {pixel!r}")
    w, h = model.image_size
    u, v = float(px[0]), float(px[1])
    if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
        raise PointingError(outside_image_message(u, v, w, h))
    c = Chain(model)
    if c.norm_radius(u, v) >= c.valid_rd:
        raise PointingError(c.beyond_model_message(u, v))
    return px


def ray_world_at(model: HeadModel, pixel, pan_steps, tilt_steps) -> tuple[np.ndarray, np.ndarray]:
    """(origin_world (3,), unit direction_world (3,)) of the ray seen at ``pixel`` with the head at these steps."""
    px = check_pixel(model, pixel)
    pan, tilt = model.angles_from_steps(pan_steps, tilt_steps)
    origin, d = model.ray_world(px[None, :], float(pan), float(tilt))
    return origin, d[0]


def center_target(model: HeadModel, pixel, pan_steps, tilt_steps, *, depth=None, plane=None) -> np.ndarray:
    """The world point (3,) seen at ``pixel`` with the head at these steps.

    ``depth``: its distance in metres from the optical centre along the ray (``inf`` for a point
    so far away that only the direction matters). ``plane``: ``(normal_world (3,), d)`` for the
    plane ``normal . X = d``, or ``"board"`` for the board plane z = 0; the point is where the
    ray meets it. Exactly one of the two.
    """
    if (depth is None) == (plane is None):
        raise PointingError("give exactly one of depth (metres along the ray) or plane to say how far "
                            "away the thing seen at the pixel is")
    origin, d = ray_world_at(model, pixel, pan_steps, tilt_steps)
    if depth is not None:
        depth = float(depth)
        if math.isnan(depth) or depth <= 0:
            raise PointingError(f"depth must be a positive number of metres, not {depth!r}")
        if math.isinf(depth):
            # far enough that T8's few centimetres change the answer by well under a step
            depth = 1e6
        return origin + depth * d
    if isinstance(plane, str):
        if plane != "board":
            raise PointingError(f"plane must be 'board' or (normal_world, d), not {plane!r}")
        n, off = np.array([0.0, 0.0, 1.0]), 0.0
    else:
        try:
            n, off = plane
            n = np.asarray(n, dtype=float).reshape(3)
            off = float(off)
        except (TypeError, ValueError):
            raise PointingError(f"plane must be 'board' or (normal_world (3,), d), not {plane!r}") from None
        norm = np.linalg.norm(n)
        if not np.isfinite(norm) or norm == 0:
            raise PointingError("the plane's normal must be a non-zero vector")
        n, off = n / norm, off / norm
    denom = float(n @ d)
    if abs(denom) < 1e-12:
        raise PointingError("the ray through that pixel is parallel to the plane: it never meets it")
    s = (off - float(n @ origin)) / denom
    if s <= 0:
        raise PointingError("the plane is behind the camera along the ray through that pixel")
    return origin + s * d
