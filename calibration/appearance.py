"""Following a region of the image by its appearance, with the head's own motion taken out (issue 21).

A clicked region (a centre and a size in pixels) is followed from frame to frame. Between two
exposures the head turned by ``R_cam1_cam0``; for a camera that only rotates, everything far away
moves in the image by the homography ``H_pix1_pix0 = K R_cam1_cam0 K^-1`` (:func:`homography_pix1_pix0`).
The region is first *predicted* there (where the head's motion alone put it), and the search is only
for what the target itself did:

1. **Features** (Shi-Tomasi corners inside the region of the reference frame) are tracked by
   pyramidal Lucas-Kanade, starting at their predicted places, and back again (the forward-backward
   check: a feature that does not come back to within :data:`FB_MAX_PX` is dropped). What is left of
   each after the prediction is the target's own motion; their median is the region's, and the
   features within :data:`AGREE_PX` of it agree.
2. **A template** of the region's look is matched by normalised cross-correlation in a window around
   that, to anchor the centre to the region's appearance (frame-to-frame flow alone drifts), and to
   find the region again when the features don't agree.
3. The template is refreshed slowly (:data:`TEMPLATE_RATE` of the new look per good frame), so it
   follows a changing appearance without sliding off the target with each frame's small error.

Given the frames' exposure times, the region's own motion (what is left after the head's) is also
carried forward at its last rate (smoothed), so a target that moves steadily is searched for where it
will be; with the head's motion taken out that rate is the target's angular rate, which is smooth,
whereas the image motion of a target a head is chasing is not (the head accelerates).

"Lost" is when neither agrees: too few features agree and the template is not found with at least
:data:`NCC_REACQUIRE`. The reference (frame, centre) stays the last good one, so the next frame is
predicted from there (the head's motion since then) and the region can be found again.

Pure: numpy and OpenCV on arrays, no I/O, no clocks. Images are (H, W) uint8 grey or (H, W, 3) BGR;
pixels are (u, v) floats, OpenCV's convention (origin at the centre of the top-left pixel).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ConfigError
from .model import HeadModel

LK_WINDOW = (21, 21)        # Lucas-Kanade's window, pixels
LK_LEVELS = 3               # pyramid levels above the image: what the prediction leaves is found up to ~80 px
FB_MAX_PX = 1.0             # forward-backward: a feature that comes back farther than this is dropped
AGREE_PX = 2.0              # a feature agrees when its own motion is this close to the median's
MIN_AGREEING = 4            # ... and at least this many, and half of those tracked, must agree
MAX_FEATURES = 60
NCC_MIN = 0.6               # the template's match that confirms the features' centre
NCC_REACQUIRE = 0.75        # the template's match alone that finds the region (the features disagreeing)
TEMPLATE_RATE = 0.1         # the template takes this much of the new look per good frame
RATE_SMOOTHING = 0.5        # the own-motion rate takes this much of each new frame's
MIN_SIZE_PX = 12            # a smaller region has no room for features
MIN_CONTRAST = 4.0          # grey levels (standard deviation): below, the region is blank and can't be followed


def homography_pix1_pix0(K: np.ndarray, R_cam1_cam0: np.ndarray) -> np.ndarray:
    """(3, 3) homography taking pixels of frame 0 to frame 1 for a camera that only rotated by ``R_cam1_cam0``.

    Exact for points at infinity (and for a camera turning about its optical centre); a point at
    distance d is off by about the lever arm between the axes and the camera over d. Lens distortion
    is ignored: near the region it is nearly a shift, which the search takes up.
    """
    K = np.asarray(K, float).reshape(3, 3)
    return K @ np.asarray(R_cam1_cam0, float).reshape(3, 3) @ np.linalg.inv(K)


def rotation_cam1_cam0(model: HeadModel, steps0, steps1) -> np.ndarray:
    """(3, 3) rotation taking camera-frame directions at head steps ``steps0`` to those at ``steps1``."""
    R_base_cam0 = model.T_base_cam(*model.angles_from_steps(*steps0))[:3, :3]
    R_base_cam1 = model.T_base_cam(*model.angles_from_steps(*steps1))[:3, :3]
    return R_base_cam1.T @ R_base_cam0


def apply_homography(H: np.ndarray, pixels) -> np.ndarray:
    """Pixels (N, 2) (or (2,)) mapped by the homography H; same shape."""
    p = np.asarray(pixels, float)
    flat = p.reshape(-1, 2)
    h = np.c_[flat, np.ones(len(flat))] @ np.asarray(H, float).T
    return (h[:, :2] / h[:, 2:3]).reshape(p.shape)


@dataclass(frozen=True)
class Found:
    """What :meth:`RegionFollower.step` found in the new frame.

    ``centre`` (2,): the region's centre in the new frame (the prediction when ``lost``);
    ``predicted`` (2,): where the head's motion alone would have put it (the search began there plus the
    region's own motion carried forward); ``confidence`` in [0, 1];
    ``features``/``agreeing``: tracked by Lucas-Kanade there and back / agreeing with their median; ``ncc``: the
    template's best match (-1 to 1; None when it was not looked for); ``lost``: neither found it.
    """
    centre: np.ndarray
    predicted: np.ndarray
    confidence: float
    lost: bool
    features: int
    agreeing: int
    ncc: float | None
    reason: str | None = None


def grey(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(img, dtype=np.uint8)


def _patch(img: np.ndarray, centre, side: int) -> np.ndarray:
    return cv2.getRectSubPix(img, (side, side), (float(centre[0]), float(centre[1]))).astype(np.float32)


class RegionFollower:
    """Follows one region from frame to frame: build it on the frame it was clicked in, then :meth:`step`.

    Parameters
    ----------
    frame : the image the region was chosen in.
    centre : (2,) its centre there, pixels.
    size_px : its side, pixels.
    exposure : the frame's exposure time, seconds on any clock :meth:`step` is given (None: no own-motion rate).

    Raises :class:`ConfigError` (key ``pixel`` or ``size_px``) for a region outside the image, too small,
    or blank (nothing to follow).
    """

    def __init__(self, frame: np.ndarray, centre, size_px: float, exposure: float | None = None):
        img = grey(frame)
        h, w = img.shape
        c = np.asarray(centre, float).reshape(2)
        if not (0 <= c[0] <= w - 1 and 0 <= c[1] <= h - 1):
            raise ConfigError(f"pixel [{c[0]:g}, {c[1]:g}] is outside the {w}x{h} image", "pixel")
        if not MIN_SIZE_PX <= size_px <= min(w, h):
            raise ConfigError(f"size_px must be {MIN_SIZE_PX} to {min(w, h)} pixels for this {w}x{h} image, "
                              f"not {size_px:g}", "size_px")
        self.side = int(round(size_px)) | 1          # odd: the template has a centre pixel
        self.template = _patch(img, c, self.side)
        if float(self.template.std()) < MIN_CONTRAST:
            raise ConfigError(f"the {self.side} px region at pixel [{c[0]:g}, {c[1]:g}] is blank (no texture to "
                              "follow); click on something with detail or give a larger size_px", "pixel")
        self.ref_frame, self.ref_centre, self.ref_exposure = img, c, exposure
        self.rate_px_s: np.ndarray | None = None     # (2,) the region's own motion, after the head's

    @property
    def centre(self) -> np.ndarray:
        """The region's centre in the last frame it was found in."""
        return self.ref_centre.copy()

    def step(self, frame: np.ndarray, H_pix1_pix0: np.ndarray | None = None, exposure: float | None = None) -> Found:
        """Find the region in ``frame``, given the homography from the last good frame to it (None: identity,
        i.e. the head's motion not removed) and the frame's exposure (for the own-motion rate)."""
        img = grey(frame)
        H = np.eye(3) if H_pix1_pix0 is None else np.asarray(H_pix1_pix0, float)
        predicted = apply_homography(H, self.ref_centre)
        dt = None if exposure is None or self.ref_exposure is None else exposure - self.ref_exposure
        lead = self.rate_px_s * dt if dt is not None and self.rate_px_s is not None else np.zeros(2)
        own, n_tracked, n_agree = self._features(img, H, lead)
        flow_ok = own is not None
        guess = predicted + lead + own if flow_ok else predicted + lead
        # the template is looked for near the features' answer; within a region's side of the prediction when
        # they disagree (a jump the prediction did not foresee, or a region found again after being lost)
        radius = max(4, self.side // 4) if flow_ok else self.side
        at, ncc = self._match(img, guess, radius)
        if flow_ok and ncc is not None and ncc >= NCC_MIN and np.linalg.norm(at - guess) <= self.side / 4:
            centre, confidence = at, ncc * n_agree / max(n_tracked, 1)
        elif flow_ok:                                # the look changed more than the template follows
            centre, confidence = guess, 0.5 * n_agree / max(n_tracked, 1)
        elif ncc is not None and ncc >= NCC_REACQUIRE:
            centre, confidence = at, 0.5 * ncc
        else:
            why = (f"{n_agree} of {n_tracked} features agree and the template's best match is "
                   f"{'none' if ncc is None else f'{ncc:.2f}'}")
            return Found(predicted, predicted, 0.0, True, n_tracked, n_agree, ncc, why)
        h, w = img.shape
        if not (0 <= centre[0] <= w - 1 and 0 <= centre[1] <= h - 1):
            return Found(centre, predicted, 0.0, True, n_tracked, n_agree, ncc, "the region left the image")
        self.template = (1 - TEMPLATE_RATE) * self.template + TEMPLATE_RATE * _patch(img, centre, self.side)
        if dt is not None and dt > 0:
            rate = (centre - predicted) / dt
            self.rate_px_s = rate if self.rate_px_s is None else \
                (1 - RATE_SMOOTHING) * self.rate_px_s + RATE_SMOOTHING * rate
        self.ref_frame, self.ref_centre, self.ref_exposure = img, np.asarray(centre, float), exposure
        return Found(self.ref_centre.copy(), predicted, float(np.clip(confidence, 0, 1)), False, n_tracked, n_agree,
                     ncc)

    def _features(self, img: np.ndarray, H: np.ndarray, lead: np.ndarray):
        """(the region's own motion (2,) beyond ``H`` and ``lead``, or None when the features disagree; tracked,
        agreeing)."""
        ref = self.ref_frame
        half = int(0.4 * self.side)      # not on the region's border, where the window sees what is around it
        mask = np.zeros_like(ref)
        cu, cv_ = (int(round(x)) for x in self.ref_centre)
        mask[max(0, cv_ - half):cv_ + half + 1, max(0, cu - half):cu + half + 1] = 255
        p0 = cv2.goodFeaturesToTrack(ref, MAX_FEATURES, 0.01, 3, mask=mask, blockSize=5)
        if p0 is None:
            return None, 0, 0
        p0 = p0.reshape(-1, 2).astype(np.float32)
        guess = (apply_homography(H, p0) + lead).astype(np.float32)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(ref, img, p0, guess.copy(), winSize=LK_WINDOW, maxLevel=LK_LEVELS,
                                              criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(img, ref, p1, p0.copy(), winSize=LK_WINDOW, maxLevel=LK_LEVELS,
                                                criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(back - p0, axis=1) < FB_MAX_PX)
        n = int(ok.sum())
        if n == 0:
            return None, 0, 0
        own = (p1 - guess)[ok]
        median = np.median(own, axis=0)
        agree = np.linalg.norm(own - median, axis=1) < AGREE_PX
        n_agree = int(agree.sum())
        if n_agree < MIN_AGREEING or n_agree < n / 2:
            return None, n, n_agree
        return own[agree].mean(axis=0), n, n_agree

    def _match(self, img: np.ndarray, guess: np.ndarray, radius: int):
        """(best centre (2,), its normalised correlation) of the template within ``radius`` px of ``guess``."""
        h, w = img.shape
        if not (-radius <= guess[0] <= w - 1 + radius and -radius <= guess[1] <= h - 1 + radius):
            return guess, None
        window = _patch(img, guess, self.side + 2 * radius)
        scores = cv2.matchTemplate(window, self.template, cv2.TM_CCOEFF_NORMED)
        _, best, _, (x, y) = cv2.minMaxLoc(scores)
        dx, dy = _vertex(scores, x, y)
        return guess + np.array([x + dx - radius, y + dy - radius]), float(best)


def _vertex(scores: np.ndarray, x: int, y: int) -> tuple[float, float]:
    """Sub-pixel offset of a correlation peak: a parabola through it and its neighbours, per axis."""
    def one(a, b, c):
        d = a - 2 * b + c
        return 0.0 if d >= 0 else float(np.clip(0.5 * (a - c) / d, -0.5, 0.5))
    h, w = scores.shape
    dx = one(scores[y, x - 1], scores[y, x], scores[y, x + 1]) if 0 < x < w - 1 else 0.0
    dy = one(scores[y - 1, x], scores[y, x], scores[y + 1, x]) if 0 < y < h - 1 else 0.0
    return dx, dy
