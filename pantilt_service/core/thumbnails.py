"""Station thumbnails: a JPEG of a calibration station's image with its board detection drawn."""

from __future__ import annotations

import cv2
import numpy as np

from calibration.board import draw_detection

from .errors import CalibrationError


def station_thumbnail(image: np.ndarray, detection, board, max_width: int = 640) -> bytes:
    """A JPEG of a station's image with its detection drawn (``calibration.board.draw_detection``)."""
    img = image
    if detection is not None:
        try:
            img = draw_detection(image, detection)
        except TypeError:   # a detection the drawing can't take: the plain image is still worth keeping
            img = image
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    h, w = img.shape[:2]
    if w > max_width:
        img = cv2.resize(img, (max_width, round(h * max_width / w)), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    if not ok:
        raise CalibrationError("could not encode the station image")
    return buf.tobytes()
