"""A track's third source (spec section 12, issue 21): what is at a pixel of the current frame, followed
by its look.

``{"target": {"pixel": [u, v], "size_px": n}}`` takes the ``n`` px square around ``[u, v]`` of the frame
the camera gives when the command is taken (a pixel outside that image, a size that doesn't fit it, or
a blank square is refused then, naming the field: :class:`~calibration.appearance.RegionFollower`),
and :class:`RegionSource` finds it in each later frame with that follower, the head's own turn between
the two frames' exposures taken out first: the steps at each exposure come from the worker's poll
history, the rotation from the tracker's model (the calibration, else the nominal lens), and the
homography ``K R K^-1`` predicts where the region went had only the head moved.
"""

from __future__ import annotations

import time

import numpy as np

from calibration.appearance import RegionFollower, homography_pix1_pix0, rotation_cam1_cam0
from calibration.pursuit import steps_at

from .errors import UnavailableError

MIN_CONFIDENCE = 0.2       # a finding this unsure is not a detection (the tracker coasts on its prediction)


async def clicked_region(feed, head_id: str, cmd) -> "RegionSource":
    """The region at ``cmd.pixel`` (``cmd.size_px`` across) of the head's current frame: the first read that
    began once the command was taken (the feed's last frame may be older than the scene: a reader left idle
    keeps it). :class:`ConfigError` naming ``pixel`` or ``size_px`` when that frame can't give it."""
    with feed.watching():
        frame = await feed.frame(started_after=time.monotonic())
    if frame.image is None:
        raise UnavailableError(f"camera of head {head_id} gave no image to take the clicked region from")
    return RegionSource(RegionFollower(frame.image, cmd.pixel, cmd.size_px, frame.exposure), frame.exposure)


class RegionSource:
    """Finds the clicked region in a track's frames (built on the frame it was clicked in, exposed at ``exposure``)."""

    def __init__(self, follower: RegionFollower, exposure: float):
        self.follower = follower
        self._ref_exposure = exposure     # the last frame the region was found in (the clicked one at first)
        self._ref_steps = None
        self.last = None                  # the last Found: where, how sure, or why it was lost

    def locate(self, image: np.ndarray, exposure: float, model, history) -> np.ndarray | None:
        """The region's centre (2,) in ``image`` exposed at ``exposure`` (monotonic s), or None when not found.

        ``model``: the head's model (K and the axes); ``history``: the worker's poll history, ``(t, pan, tilt)`` rows.
        """
        if not history:
            return None
        times, pans, tilts = zip(*history)
        if self._ref_steps is None:
            self._ref_steps = steps_at(times, pans, tilts, self._ref_exposure)
        steps = steps_at(times, pans, tilts, exposure)
        H = None if model is None else homography_pix1_pix0(model.K, rotation_cam1_cam0(model, self._ref_steps, steps))
        found = self.follower.step(image, H, exposure)
        self.last = found
        if found.lost:
            return None
        self._ref_exposure, self._ref_steps = exposure, steps     # the follower's reference is this frame now
        return None if found.confidence < MIN_CONFIDENCE else found.centre
