"""The automated verification run: move, settle, capture, detect, then check the calibration (no fit).

:func:`run_verification` drives a unit (a service's leased unit, or any
``drivers.unit.PanTiltUnit``) through the stations of
:func:`calibration.verify.plan_verification`, detects the board at each and hands the stations to
:func:`calibration.verify.verify`. :func:`capture_views` takes the images of the board-free check
(:mod:`calibration.rotation_check`) the same way. Progress goes to ``on_event(dict)`` with the
event types of :mod:`.calibration_procedure` ("station", "skipped", "verifying", "done",
"failed"; station events carry "image" and "detection", which a service strips).
"""

from __future__ import annotations

import threading
import time
from typing import Callable, Sequence

import numpy as np

from calibration.errors import CalibrationError, PanTiltError

from ..errors import CalibrationCancelled
from .approach import FromBelow

#: fraction of the progress bar spent capturing the board's stations (the rest: the check, views)
CAPTURE_SHARE = 0.8


class _Visit:
    """Moves to a station and takes its image, failing the run with a reason a person can act on."""

    def __init__(self, unit, camera, emit, *, cancel, settle_s, move_timeout_s, approach_steps=None):
        self.unit, self.camera, self.emit = unit, camera, emit
        self.cancel, self.settle_s, self.move_timeout_s = cancel, settle_s, move_timeout_s
        self.progress = 0.0
        # the stations seen from the side the calibration saw its own from (a geared head's backlash)
        self.mover = FromBelow(unit, approach_steps, None if approach_steps is None else unit.limits(),
                               move_timeout_s)

    def failed(self, message: str, exc_type=CalibrationError, cancelled: bool = False):
        self.emit({"type": "failed", "progress": self.progress, "error": message, "cancelled": cancelled})
        return exc_type(message)

    def __call__(self, i: int, n: int, ps: int, ts: int) -> np.ndarray:
        """Move to the station, settle, and return its image."""
        self.move(i, n, ps, ts)
        if self.settle_s > 0:
            if self.cancel is not None:
                if self.cancel.wait(self.settle_s):
                    raise self.failed(f"cancelled after {i} of {n} stations", CalibrationCancelled, cancelled=True)
            else:
                time.sleep(self.settle_s)
        try:
            return np.asarray(self.camera.snapshot())
        except (PanTiltError, OSError) as e:
            raise self.failed(f"station {i}: no image from the camera ({e}): check the camera source") from e

    def move(self, i: int, n: int, ps: int, ts: int) -> None:
        from drivers.errors import CommandTimeout, LimitError, ProtocolError, UnavailableError
        if self.cancel is not None and self.cancel.is_set():
            raise self.failed(f"cancelled after {i} of {n} stations", CalibrationCancelled, cancelled=True)
        try:
            pos = self.mover.go(ps, ts)
        except LimitError:
            raise
        except CommandTimeout as e:
            try:
                self.unit.halt()
            except PanTiltError:
                pass
            raise self.failed(f"station {i}: the head did not reach ({ps}, {ts}) steps ({e}): is it blocked, "
                              "or not answering?") from e
        except (UnavailableError, ProtocolError) as e:
            raise self.failed(f"station {i}: the head is not answering ({e}): check its port, cable and power") from e
        if abs(pos[0] - ps) > 1 or abs(pos[1] - ts) > 1:
            raise self.failed(f"station {i}: the head stopped at ({pos[0]}, {pos[1]}) instead of ({ps}, {ts}) steps")


def run_verification(unit, camera, board, calibration, plan: Sequence[tuple[int, int]], *,
                     calibration_id: str | None = None, drift_px: float = 1.0, range_steps: dict | None = None,
                     on_event: Callable[[dict], None] | None = None, cancel: threading.Event | None = None,
                     settle_s: float = 0.3, min_corners: int = 8, move_timeout_s: float = 120.0,
                     detect: Callable | None = None, allow_no_board: bool = False,
                     approach_steps=None) -> tuple[dict | None, str | None]:
    """Visit ``plan`` and verify ``calibration`` (a result dict or HeadModel) from what the camera saw there.

    Returns
    -------
    (result, None): spec section 8's result (:func:`calibration.verify.verify`) plus ``"duration_s"``;
    or, with ``allow_no_board``, (None, why) when too few stations saw the board for a verdict.

    Raises
    ------
    CalibrationError : the run can't give a verdict (the message says why); CalibrationCancelled.
    LimitError : a station outside the limits (before it moves).

    ``approach_steps``: (pan, tilt): every station is reached from below by that much (:mod:`.approach`).
    """
    from calibration.solve import Station
    from calibration.verify import verify
    if detect is None:
        from calibration.board import detect
    emit = on_event or (lambda e: None)
    visit = _Visit(unit, camera, emit, cancel=cancel, settle_s=settle_s, move_timeout_s=move_timeout_s,
                   approach_steps=approach_steps)
    n = len(plan)
    t_start = time.monotonic()
    stations = []
    for i, (ps, ts) in enumerate(plan):
        image = visit(i, n, int(ps), int(ts))
        detection = detect(image, board)
        corners = len(detection.ids)
        visit.progress = CAPTURE_SHARE * (i + 1) / n
        event = {"index": i, "pan_steps": int(ps), "tilt_steps": int(ts), "corners": int(corners),
                 "progress": visit.progress, "image": image, "detection": detection,
                 "elapsed_s": time.monotonic() - t_start}
        stations.append(Station(int(ps), int(ts), detection))
        if corners < min_corners:
            emit({"type": "skipped", **event, "reason": f"{corners} board corners seen, fewer than {min_corners}"})
        else:
            emit({"type": "station", **event})
    emit({"type": "verifying", "progress": CAPTURE_SHARE, "message": f"checking the calibration at {n} stations"})
    try:
        result = verify(calibration, stations, calibration_id=calibration_id, drift_px=drift_px,
                        range_steps=range_steps, min_corners=min_corners)
    except CalibrationError as e:
        if allow_no_board:
            return None, str(e)
        raise visit.failed(str(e)) from None
    result["duration_s"] = round(time.monotonic() - t_start, 3)
    return result, None


def capture_views(unit, camera, steps: Sequence[tuple[int, int]], *, on_event=None, cancel=None, settle_s: float = 0.3,
                  move_timeout_s: float = 120.0, progress: tuple[float, float] = (0.8, 1.0),
                  approach_steps=None) -> list:
    """Images at ``steps`` for the board-free check: ``calibration.rotation_check.View`` per station, in order."""
    from calibration.rotation_check import View
    emit = on_event or (lambda e: None)
    visit = _Visit(unit, camera, emit, cancel=cancel, settle_s=settle_s, move_timeout_s=move_timeout_s,
                   approach_steps=approach_steps)
    visit.progress = progress[0]
    views = []
    for i, (ps, ts) in enumerate(steps):
        image = visit(i, len(steps), int(ps), int(ts))
        views.append(View(image, int(ps), int(ts)))
        visit.progress = progress[0] + (progress[1] - progress[0]) * (i + 1) / len(steps)
        emit({"type": "view", "index": i, "pan_steps": int(ps), "tilt_steps": int(ts), "progress": visit.progress})
    return views


def capture_both_sides(unit, camera, board, station, excursion, limits, *, cancel=None, settle_s: float = 0.3,
                       move_timeout_s: float = 120.0, detect: Callable | None = None):
    """(below, above): board detections at ``station`` (pan, tilt steps) reached from ``excursion`` (pan, tilt)
    steps below it, then from as far above (each turn-back kept inside ``limits``), for
    :func:`calibration.verify.dead_band`. A halt or ``cancel`` ends it like a station."""
    if detect is None:
        from calibration.board import detect
    visit = _Visit(unit, camera, lambda e: None, cancel=cancel, settle_s=settle_s, move_timeout_s=move_timeout_s)
    p, t = (int(v) for v in station)
    out = []
    for sign in (-1, +1):
        turn = [min(max(v + sign * int(e), lo), hi)
                for v, e, (lo, hi) in zip((p, t), excursion, (limits.pan, limits.tilt))]
        visit.move(0, 2, *turn)
        out.append(detect(visit(1, 2, p, t), board))
    return tuple(out)
