"""What the tracking tests measure a track by: the state it reaches, and where OpenCV's own ArUco
detector (default settings, not the tracker's code) finds the marker in the head's rendered image."""

from __future__ import annotations

import time

import cv2
import numpy as np

DETECTOR = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                                   cv2.aruco.DetectorParameters())


def wait_state(client, path: str, states, timeout: float = 8.0) -> dict:
    """GET ``path`` until its ``state`` is one of ``states`` (or ``timeout`` s passed): the last answer."""
    end = time.monotonic() + timeout
    while True:
        s = client.get(path).json()
        if s["state"] in states or time.monotonic() > end:
            return s
        time.sleep(0.05)


def wait_track(client, head, states, timeout=8.0) -> dict:
    return wait_state(client, f"/heads/{head}/track", states, timeout)


def image_error(client, head, hold, marker: int = 7) -> float | None:
    """Where OpenCV finds ``marker`` in the head's current image, as a distance from ``hold`` (None: not seen)."""
    img = cv2.imdecode(np.frombuffer(client.get(f"/heads/{head}/snapshot").content, np.uint8), cv2.IMREAD_GRAYSCALE)
    corners, ids, _ = DETECTOR.detectMarkers(img)
    if ids is None or marker not in ids.ravel():
        return None
    c = corners[list(ids.ravel()).index(marker)].reshape(4, 2).mean(axis=0)
    return float(np.linalg.norm(c - hold))
