"""The ArUco markers a head's camera sees now, for a door that offers them as targets to follow.

A marker track (``core/tracking.py``) needs the marker's id; an operator knows where it is in the image,
not its id. ``markers_seen`` reads the head's shared camera feed (the frame the viewers get, no extra
camera read) and finds every marker of the head's ``heads.track_dictionary`` in it.
"""

from __future__ import annotations

import asyncio
import time

import cv2
import numpy as np

FRESH_S = 0.5      # a frame whose read began longer ago than this is not "now"
WAIT_S = 5.0       # the camera's slowest read the door waits for


def find_markers(img: np.ndarray, dictionary: str) -> list[dict]:
    """Every marker of ``dictionary`` in ``img``: ``{"id", "center": [u, v], "corners": [[u, v] x4]}``,
    by id."""
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)),
                                       cv2.aruco.DetectorParameters())
    corners, ids, _ = detector.detectMarkers(img)
    if ids is None:
        return []
    found = []
    for c, i in zip(corners, ids.ravel()):
        c = c.reshape(4, 2).astype(float)
        found.append({"id": int(i), "center": [round(float(x), 2) for x in c.mean(axis=0)],
                      "corners": [[round(float(u), 2), round(float(v), 2)] for u, v in c]})
    return sorted(found, key=lambda m: m["id"])


async def markers_seen(feed, dictionary: str) -> dict:
    """The markers in a frame of ``feed`` read within :data:`FRESH_S` (waiting for one if need be)."""
    frame = await feed.frame(started_after=time.monotonic() - FRESH_S, timeout=WAIT_S)
    loop = asyncio.get_running_loop()
    found = await loop.run_in_executor(None, find_markers, frame.image, dictionary)
    return {"dictionary": dictionary, "image_size": [frame.width, frame.height],
            "age_s": round(max(0.0, time.monotonic() - frame.started), 3), "markers": found}
