"""One camera reader per head, shared by every viewer.

A :class:`CameraFeed` runs one thread that reads the head's camera while anyone
wants images (an open ``stream.mjpeg``, a pending ``GET /snapshot``), encodes
each frame to JPEG once, and hands the same frame to every waiting client. So
45 clients polling the snapshot cost the camera what one stream costs, instead
of each taking the camera lock in turn (and a thread-pool thread while waiting).
Waiting is ``async``: a waiting client holds no thread.

The thread reads as fast as the camera gives frames (a live source's
``snapshot()`` blocks until its next frame; an HTTP snapshot camera answers one
GET per frame), never faster than ``max_fps``, and ends ``idle_s`` after the
last viewer has gone: no thread stays behind a closed connection.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from calibration.errors import CalibrationError, PanTiltError
from drivers.camera import exposure_of
from drivers.errors import UnavailableError

log = logging.getLogger("pantilt.camera_feed")

MAX_FPS = 25.0          # a snapshot camera that answers at once is not asked more often than this
IDLE_S = 2.0            # the reader thread outlives its last viewer by this long (a poller's next request)
JPEG_QUALITY = 85
FAILURE_BACKOFF_S = (0.2, 0.5, 1.0, 2.0)


@dataclass(frozen=True)
class Frame:
    """One camera image as JPEG, numbered in the order read; ``started``: when its read began (monotonic);
    ``image``: the image as read (for the service's own detectors and the RTSP encoders: no JPEG round trip);
    ``exposed``: the middle of its exposure (monotonic) when the camera stamped it, else None."""

    seq: int
    jpeg: bytes
    width: int
    height: int
    started: float
    image: np.ndarray | None = field(default=None, repr=False, compare=False)
    exposed: float | None = None

    @property
    def exposure(self) -> float:
        """When the frame was exposed (monotonic): the camera's stamp, else the moment its read began (a
        camera that doesn't say is taken to have no latency)."""
        return self.started if self.exposed is None else self.exposed


def encode_jpeg(img: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise CalibrationError("the camera image could not be encoded as JPEG")
    return buf.tobytes()


class _Waiter:
    __slots__ = ("loop", "future", "after_seq", "started_after")

    def __init__(self, loop, future, after_seq: int, started_after: float):
        self.loop, self.future = loop, future
        self.after_seq, self.started_after = after_seq, started_after

    def wants(self, seq: int, started: float) -> bool:
        return seq > self.after_seq and started >= self.started_after


def _resolve(future: asyncio.Future, outcome) -> None:
    if future.done():      # the client went away meanwhile (cancelled)
        return
    if isinstance(outcome, BaseException):
        future.set_exception(outcome)
    else:
        future.set_result(outcome)


class CameraFeed:
    """The shared reader of one camera; ``grab()`` returns its current image (an ndarray) or raises."""

    def __init__(self, name: str, grab: Callable[[], np.ndarray], *, max_fps: float = MAX_FPS,
                 idle_s: float = IDLE_S):
        self.name, self._grab = name, grab
        self._min_interval = 1.0 / max_fps if max_fps > 0 else 0.0
        self._idle_s = float(idle_s)
        self._lock = threading.Condition()
        self._waiters: list[_Waiter] = []
        self._watchers = 0
        self._thread: threading.Thread | None = None
        self._closed = False
        self._seq = 0
        self.latest: Frame | None = None
        self.reads = 0           # camera reads so far (what sharing saves is visible in tests and metrics)

    # -- what viewers call ------------------------------------------------------------------------
    @property
    def watchers(self) -> int:
        return self._watchers

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def running(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    @contextlib.contextmanager
    def watching(self):
        """Keep the reader going while the ``with`` block lasts (a stream: frame after frame, unasked)."""
        with self._lock:
            self._watchers += 1
            self._ensure_thread()
            self._lock.notify_all()
        try:
            yield self
        finally:
            with self._lock:
                self._watchers -= 1
                self._lock.notify_all()

    async def frame(self, *, after_seq: int = 0, started_after: float = -math.inf,
                    timeout: float = 10.0) -> Frame:
        """The first frame numbered above ``after_seq`` whose read began at or after ``started_after``.

        Raises the camera's error (:class:`UnavailableError`) when the read that would have given
        it fails, and :class:`UnavailableError` when none comes within ``timeout`` seconds.
        """
        loop = asyncio.get_running_loop()
        with self._lock:
            f = self.latest
            if f is not None and f.seq > after_seq and f.started >= started_after:
                return f
            if self._closed:
                raise UnavailableError(f"camera of head {self.name}: the service is stopping")
            waiter = _Waiter(loop, loop.create_future(), after_seq, started_after)
            self._waiters.append(waiter)
            self._ensure_thread()
            self._lock.notify_all()
        try:
            return await asyncio.wait_for(waiter.future, timeout)
        except asyncio.TimeoutError:
            raise UnavailableError(f"camera of head {self.name} gave no image within {timeout:g} s") from None
        finally:
            with self._lock:
                if waiter in self._waiters:
                    self._waiters.remove(waiter)

    def next_frame(self, after_seq: int = 0, timeout: float = 1.0) -> Frame | None:
        """From a thread: the newest frame numbered above ``after_seq``, waiting up to ``timeout`` s (None
        then, or when the feed closes). The reader runs only while someone is ``watching()``."""
        end = time.monotonic() + timeout
        with self._lock:
            while not self._closed:
                f = self.latest
                if f is not None and f.seq > after_seq:
                    return f
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self._lock.wait(left)
        return None

    def close(self, timeout: float = 5.0) -> None:
        """Stop the reader; pending viewers get an :class:`UnavailableError`."""
        with self._lock:
            self._closed = True
            waiters, self._waiters = self._waiters, []
            self._lock.notify_all()
            thread = self._thread
        self._deliver(waiters, UnavailableError(f"camera of head {self.name}: the service is stopping"))
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)

    # -- the reader -------------------------------------------------------------------------------
    def _ensure_thread(self) -> None:
        # under self._lock
        if self._closed or (self._thread is not None and self._thread.is_alive()):
            return
        self._thread = threading.Thread(target=self._run, name=f"camera-feed:{self.name}", daemon=True)
        self._thread.start()

    def _wanted(self) -> bool:
        return self._watchers > 0 or bool(self._waiters)

    def _run(self) -> None:
        failures = 0
        last_start = -math.inf
        while True:
            with self._lock:
                idle_until = time.monotonic() + self._idle_s
                while not self._closed and not self._wanted():
                    left = idle_until - time.monotonic()
                    if left <= 0:
                        self._thread = None
                        return
                    self._lock.wait(left)
                if self._closed:
                    self._thread = None
                    return
            pause = last_start + self._min_interval - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            started = last_start = time.monotonic()
            try:
                img = self._grab()
                stamp = exposure_of(img)
                exposed = None if stamp is None else time.monotonic() - (time.time() - stamp)
                img = np.asarray(img)
                outcome = Frame(0, encode_jpeg(img), int(img.shape[1]), int(img.shape[0]), started, img, exposed)
                failures = 0
            except PanTiltError as e:
                outcome = e
            except Exception as e:   # a camera driver's own failure: the viewer sees why, the thread lives on
                log.exception("camera of head %s", self.name)
                outcome = UnavailableError(f"camera of head {self.name} failed: {e}")
            with self._lock:
                self.reads += 1
                if isinstance(outcome, Frame):
                    self._seq += 1
                    outcome = Frame(self._seq, outcome.jpeg, outcome.width, outcome.height, started, outcome.image,
                                    outcome.exposed)
                    self.latest = outcome
                    self._lock.notify_all()       # next_frame's waiters
                    seq = self._seq
                else:
                    seq = self._seq + 1   # a failed read answers whoever that read would have served
                due = [w for w in self._waiters if w.wants(seq, started)]
                self._waiters = [w for w in self._waiters if w not in due]
            self._deliver(due, outcome)
            if not isinstance(outcome, Frame):
                time.sleep(FAILURE_BACKOFF_S[min(failures, len(FAILURE_BACKOFF_S) - 1)])
                failures += 1

    @staticmethod
    def _deliver(waiters: list[_Waiter], outcome) -> None:
        for w in waiters:
            try:
                w.loop.call_soon_threadsafe(_resolve, w.future, outcome)
            except RuntimeError:   # that client's event loop has closed
                pass


class CameraFeeds:
    """The feeds of a service's heads, made on first use: ``feeds.get(head_id)``."""

    def __init__(self, grab_for: Callable[[str], Callable[[], np.ndarray]], **options):
        self._grab_for, self._options = grab_for, options
        self._feeds: dict[str, CameraFeed] = {}
        self._lock = threading.Lock()

    def get(self, head_id: str) -> CameraFeed:
        with self._lock:
            feed = self._feeds.get(head_id)
            if feed is None:
                feed = self._feeds[head_id] = CameraFeed(head_id, self._grab_for(head_id), **self._options)
            return feed

    def close(self) -> None:
        with self._lock:
            feeds = list(self._feeds.values())
        for f in feeds:
            f.close()
