"""One head's pixel seen from another (the hand-off, docs/triangulation.md): the pixel's ray in head A,
the epipolar curve it draws in head B through B's distortion, and the point on the ray B should centre
to see a whole working range at once.

Radians and metres; pixels (u, v) as OpenCV's.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import ConfigError, PointingError
from .model import HeadModel
from .triangulation import pixel_valid


def ray_world(model: HeadModel, pixel, steps) -> tuple[np.ndarray, np.ndarray]:
    """(origin_world (3,), unit direction_world (3,)) of the ray through ``pixel`` with the head at ``steps``."""
    px = np.asarray(pixel, dtype=float).reshape(2)
    if not pixel_valid(model, px[None])[0]:
        w, h = model.image_size
        raise PointingError(f"pixel ({px[0]:.1f}, {px[1]:.1f}) is outside the {w}x{h} image or where the lens "
                            "model is not valid")
    pan, tilt = model.angles_from_steps(float(steps[0]), float(steps[1]))
    origin, d = model.ray_world(px[None], float(pan), float(tilt))
    return origin, d[0]


def depths_between(near: float, far: float, samples: int) -> np.ndarray:
    """(samples,) depths from ``near`` to ``far`` (may be inf) evenly spaced in inverse depth.

    Even in 1/depth is roughly even along the epipolar curve in the other image.
    """
    if not (near > 0 and far > near and samples >= 2):
        raise ConfigError(f"the working range must be 0 < near < far and samples >= 2, not near={near!r}, "
                          f"far={far!r}, samples={samples!r}", "near")
    inv = np.linspace(1.0 / near, 0.0 if math.isinf(far) else 1.0 / far, samples)
    with np.errstate(divide="ignore"):
        return np.where(inv > 0, 1.0 / np.maximum(inv, 1e-300), np.inf)


def epipolar_curve(model_a: HeadModel, pixel_a, steps_a, model_b: HeadModel, steps_b, *, near: float, far: float,
                   samples: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where head B sees the ray of head A's ``pixel_a``, from depth ``near`` to ``far`` along it.

    Returns
    -------
    pixels_b : (samples, 2) through B's distortion; NaN where the ray is behind B or beyond where B's
        lens model is valid (not clipped to the image: the caller draws what falls inside)
    depths : (samples,) metres from A's optical centre along the ray (the last may be inf)
    points_world : (samples, 3); a point at infinite depth is given 1e6 m out (B sees its direction)
    """
    origin, d = ray_world(model_a, pixel_a, steps_a)
    depths = depths_between(near, far, samples)
    pts = origin + np.minimum(depths, 1e6)[:, None] * d
    pan, tilt = model_b.angles_from_steps(float(steps_b[0]), float(steps_b[1]))
    return model_b.project(pts, float(pan), float(tilt)), depths, pts


def aim_along_ray(model_a: HeadModel, pixel_a, steps_a, model_b: HeadModel, steps_b, *, near: float,
                  far: float) -> np.ndarray:
    """The point (3,) on A's ray through ``pixel_a`` that head B should centre to see the ray from ``near`` to
    ``far`` (metres from A) in the middle of its view.

    From B's camera centre the segment's ends lie in two directions; the point is where the bisector of
    those directions passes nearest A's ray (a far end at infinity is A's ray direction itself).
    """
    origin, d = ray_world(model_a, pixel_a, steps_a)
    if not (near > 0 and far > near):
        raise ConfigError(f"the working range must be 0 < near < far, not near={near!r}, far={far!r}", "near")
    pan, tilt = model_b.angles_from_steps(float(steps_b[0]), float(steps_b[1]))
    c = np.linalg.inv(model_b.T_cam_world(pan, tilt))[:3, 3]
    u_near = origin + near * d - c
    u_near /= np.linalg.norm(u_near)
    if math.isinf(far):
        u_far = d
    else:
        u_far = origin + far * d - c
        u_far /= np.linalg.norm(u_far)
    b = u_near + u_far
    nb = np.linalg.norm(b)
    if nb < 1e-9:
        raise PointingError("head B lies on the ray between near and far: it can't see the range at once")
    b /= nb
    # nearest points of the lines origin + s d and c + t b: least squares in (s, t)
    (s, _), *_ = np.linalg.lstsq(np.stack([d, -b], axis=1), c - origin, rcond=None)
    s = float(np.clip(s, near, 1e6 if math.isinf(far) else far))
    return origin + s * d
