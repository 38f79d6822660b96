"""Which way is right and up: the step directions that turn a head's view the way its operator sees (pure).

Every door's "right" and "up" (the dashboard's arrows and click-to-go, ONVIF's generic spaces, where
positive x turns the view right and positive y up) mean what the image shows, whatever the unit's
own step directions. The rule, once:

- **pan**: the sign of a pan-step change that turns the view right, i.e. makes the scene in the
  image move left: a small positive pan is applied, and what was on the principal ray is
  projected again; if its image x grows the view turned left, so right is negative steps.
- **tilt**: likewise, the sign of a tilt-step change that turns the view up (the point on the
  principal ray moves down in the image, its y grows).

Both are taken at the head's current position (at step (0, 0) while it is unknown, or where the
answer is degenerate, e.g. looking straight along the pan axis), through:

- the **active calibration**'s model (``calibration.model.HeadModel``): it has measured the unit's
  step directions, the mounting (a camera upside down, turned in its bracket) and the lens;
- without one, the **nominal head** (``core/nominal.py``: MODEL.md's reference mounting, where a
  positive pan step turns the view left and a positive tilt step up, times ``nominal.view_sense``
  of the head's configuration). A unit's direction options (pelco-d's ``pan_direction`` /
  ``tilt_direction``) change only what its wire carries: the driver hands the core steps in the
  sense of its speed commands whatever they say, so they change nothing here.

``view_signs(model, pan_steps, tilt_steps) -> (pan, tilt)``, each +1 or -1.
"""

from __future__ import annotations

import math

from . import nominal

PROBE_RAD = math.radians(0.05)
MIN_SHIFT = 1e-9           # less than this (normalised): degenerate, try step (0, 0), then the reference head's
REFERENCE = (-1, 1)        # the reference head's: a positive pan step turns the view left, a positive tilt step up


def nominal_model(pan_scale: float | None, tilt_scale: float | None, sense: tuple[int, int] = (1, 1),
                  image_size: tuple[int, int] = (640, 480)):
    """``nominal.nominal_model`` for the signs: a 60 deg lens, the resolution signed by ``sense``.

    Parameters
    ----------
    pan_scale, tilt_scale : float or None
        The unit's resolution, radians per step (magnitudes; None while unknown: 1 mrad is assumed,
        which only moves where the current position is taken to be).
    sense : (int, int)
        ``nominal.view_sense`` of the head: +1 where a positive step turns the view as the reference head's.
    image_size : (int, int)
        (width, height) pixels; the signs don't depend on it.
    """
    w, h = image_size
    fov_v = math.degrees(2.0 * math.atan(h / w * math.tan(math.radians(30.0))))   # square pixels
    ps = abs(pan_scale) if pan_scale else 1e-3
    ts = abs(tilt_scale) if tilt_scale else 1e-3
    return nominal.nominal_model((w, h), (60.0, fov_v), (sense[0] * ps, sense[1] * ts))


def image_shift(model, pan_steps: float, tilt_steps: float, axis: str) -> float:
    """How far the scene on the principal ray moves in the image after a small positive step change.

    The principal ray's point is taken at infinity (a direction: no parallax from the camera's
    offset from the axes), so only the model's rotations matter, and the lens's distortion,
    which keeps directions at the principal point, does not.

    Parameters
    ----------
    model : HeadModel
    pan_steps, tilt_steps : float
        Where the head is.
    axis : {"pan", "tilt"}
        Which axis takes the small positive change (about 0.05 deg).

    Returns
    -------
    float
        The change of the point's normalised image x (``axis="pan"``) or y (``axis="tilt"``),
        OpenCV's sense (x right, y down; pixels over the focal length); NaN when it goes behind the camera.
    """
    scale = model.pan_scale if axis == "pan" else model.tilt_scale
    dsteps = max(1.0, PROBE_RAD / abs(scale)) if scale else 1.0
    moved = (pan_steps + dsteps, tilt_steps) if axis == "pan" else (pan_steps, tilt_steps + dsteps)
    R0 = model.T_base_cam(*model.angles_from_steps(pan_steps, tilt_steps))[:3, :3]
    R1 = model.T_base_cam(*model.angles_from_steps(*moved))[:3, :3]
    seen = R1.T @ R0[:, 2]          # the old optical axis, in the moved camera's frame
    if seen[2] <= 0:
        return float("nan")
    return float(seen[0 if axis == "pan" else 1] / seen[2])


def view_signs(model, pan_steps: float | None = None, tilt_steps: float | None = None) -> tuple[int, int]:
    """(pan, tilt): the sign of the step change that turns the view right, and the one that turns it up.

    Parameters
    ----------
    model : HeadModel
        The active calibration's, else :func:`nominal_model`'s.
    pan_steps, tilt_steps : float or None
        The head's position; None (unknown) is step (0, 0).

    Returns
    -------
    (int, int)
        Each +1 or -1.
    """
    here = (0.0 if pan_steps is None else float(pan_steps), 0.0 if tilt_steps is None else float(tilt_steps))
    out = []
    for i, axis in enumerate(("pan", "tilt")):
        sign = None
        for at in (here, (0.0, 0.0)):
            shift = image_shift(model, at[0], at[1], axis)
            if math.isfinite(shift) and abs(shift) > MIN_SHIFT:
                # pan: the scene moving right (x grows) is the view turning left; tilt: moving down is turning up
                sign = (-1 if shift > 0 else 1) if axis == "pan" else (1 if shift > 0 else -1)
                break
        out.append(REFERENCE[i] if sign is None else sign)
    return out[0], out[1]


def head_view_signs(model, nominal_scales: tuple[float | None, float | None], sense: tuple[int, int],
                    pan_steps: int | None, tilt_steps: int | None) -> dict:
    """``{"pan": +1|-1, "tilt": +1|-1}`` for the head state: through ``model`` (the active calibration's),
    else the nominal head of the unit's resolution ``nominal_scales`` (radians per step) and ``sense``."""
    if model is None:
        model = nominal_model(*nominal_scales, sense=sense)
    pan, tilt = view_signs(model, pan_steps, tilt_steps)
    return {"pan": pan, "tilt": tilt}
