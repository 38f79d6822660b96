"""Camera sources: an HTTP snapshot URL, a V4L2 device, or a stream through ``cv2.VideoCapture``.

``open_camera(source)`` picks by the config value (spec section 3, ``camera``):

- ``http://...`` / ``https://...``: one GET per snapshot (the simulator's
  ``/snapshot.png`` and most IP cameras' snapshot URLs); a
  ``multipart/x-mixed-replace`` reply (an MJPEG stream) gives its first frame.
- an integer, a string of digits, or ``/dev/videoN``: a V4L2 device.
- ``rtsp://``, ``rtmp://``, ``udp://`` and other stream URLs, or a video file:
  ``cv2.VideoCapture``; for live sources a reader thread keeps only the
  newest frame, so a snapshot is what the camera sees now, not a buffered
  frame from seconds ago.

Every failure to get an image is an :class:`~drivers.errors.UnavailableError`
naming the source (with any password in the URL masked).
"""

from __future__ import annotations

import math
import re
import threading
import time
from abc import ABC, abstractmethod
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

import cv2
import numpy as np

from .errors import ConfigError, UnavailableError

DEFAULT_TIMEOUT_S = 5.0
_MAX_SNAPSHOT_BYTES = 64 * 1024 * 1024


def redact(source: str) -> str:
    """``source`` with the password of any ``user:password@`` part replaced by ``***``."""
    try:
        parts = urlsplit(source)
    except ValueError:
        return source
    if parts.password is None:
        return source
    netloc = f"{parts.username}:***@{parts.hostname}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit(parts._replace(netloc=netloc))


def as_image(img: np.ndarray | None, source: str) -> np.ndarray:
    """A decoded frame as grey (H, W) or BGR (H, W, 3) uint8."""
    if img is None or img.size == 0:
        raise UnavailableError(f"camera {source}: no image")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return np.ascontiguousarray(img)


class ExposedImage(np.ndarray):
    """An image that says when it was exposed: ``exposed_at``, Unix seconds of its exposure's middle (a
    camera's own stamp, e.g. the simulator's ``X-Exposure-Time``), or None. Arithmetic and views keep it;
    OpenCV's results are plain arrays."""

    exposed_at: float | None = None

    def __array_finalize__(self, obj):
        self.exposed_at = getattr(obj, "exposed_at", None)


def with_exposure(img: np.ndarray, exposed_at: float | None) -> np.ndarray:
    """``img`` stamped with its exposure (Unix s); unchanged when there is no stamp."""
    if exposed_at is None:
        return img
    out = img.view(ExposedImage)
    out.exposed_at = float(exposed_at)
    return out


def exposure_of(img) -> float | None:
    """When ``img`` was exposed (Unix s, the middle of its exposure), if its camera said."""
    return getattr(img, "exposed_at", None)


def _exposure_header(value: str | None) -> float | None:
    try:
        t = float(value) if value else None
    except ValueError:
        return None
    return t if t is not None and math.isfinite(t) and t > 0 else None


class Camera(ABC):
    """A source of still images. ``snapshot()`` returns grey (H, W) or BGR (H, W, 3) uint8."""

    source: str

    @abstractmethod
    def snapshot(self) -> np.ndarray:
        """The current image; :class:`UnavailableError` naming the source when there is none."""

    def close(self) -> None:
        """Release the device or connection (idempotent)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.source!r})"


class HttpSnapshotCamera(Camera):
    """One HTTP GET per snapshot, decoded with ``cv2.imdecode``; a reply's ``X-Exposure-Time`` header (Unix
    seconds of the exposure's middle, as the simulator sends) stamps the image (:class:`ExposedImage`)."""

    def __init__(self, url: str, timeout: float = DEFAULT_TIMEOUT_S):
        import httpx

        self.url, self.timeout = url, float(timeout)
        self.source = redact(url)
        self._httpx = httpx
        self._client = httpx.Client(timeout=self.timeout, follow_redirects=True)
        self._lock = threading.Lock()

    def snapshot(self) -> np.ndarray:
        httpx = self._httpx
        with self._lock:
            if self._client is None:
                raise UnavailableError(f"camera {self.source} is closed")
            try:
                with self._client.stream("GET", self.url, headers={"Cache-Control": "no-cache"}) as resp:
                    if resp.status_code >= 400:
                        raise UnavailableError(f"camera {self.source} answered HTTP {resp.status_code} "
                                               f"{resp.reason_phrase}")
                    ctype = resp.headers.get("content-type", "")
                    exposed_at = _exposure_header(resp.headers.get("x-exposure-time"))
                    if ctype.lower().startswith("multipart/"):
                        data = _first_jpeg(resp.iter_bytes(), self.source)
                    else:
                        data = resp.read()
            except httpx.TimeoutException:
                raise UnavailableError(f"camera {self.source} did not answer within {self.timeout:g} s") from None
            except httpx.HTTPError as e:
                raise UnavailableError(f"camera {self.source} can't be reached: {e}") from None
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
        if img is None:
            raise UnavailableError(f"camera {self.source} sent {len(data)} bytes of {ctype or 'unknown type'} "
                                   f"that are not an image")
        return with_exposure(as_image(img, self.source), exposed_at)

    def close(self) -> None:
        with self._lock:
            if self._client is not None:
                self._client.close()
                self._client = None


def _first_jpeg(chunks, source: str) -> bytes:
    """The first complete JPEG (SOI ... EOI) in an MJPEG multipart stream."""
    buf = bytearray()
    for chunk in chunks:
        buf += chunk
        start = buf.find(b"\xff\xd8")
        if start >= 0:
            end = buf.find(b"\xff\xd9", start + 2)
            if end >= 0:
                return bytes(buf[start:end + 2])
        if len(buf) > _MAX_SNAPSHOT_BYTES:
            break
    raise UnavailableError(f"camera {source}: the MJPEG stream ended before a whole frame came")


class CaptureCamera(Camera):
    """A ``cv2.VideoCapture`` source: V4L2 device, stream URL or video file.

    Live sources (devices, streams) are read continuously by a daemon thread
    that keeps the newest frame; :meth:`snapshot` returns a frame captured
    after the call started. Files are read frame by frame on demand.
    """

    def __init__(self, target, *, source: str | None = None, api: int = cv2.CAP_ANY, live: bool = True,
                 timeout: float = DEFAULT_TIMEOUT_S):
        self.source = source or redact(str(target))
        self.timeout, self.live = float(timeout), live
        ms = int(self.timeout * 1000)
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
        try:
            cap = cv2.VideoCapture(target, api, params)
        except cv2.error as e:
            raise UnavailableError(f"camera {self.source} can't be opened: {e}") from None
        if not cap.isOpened():
            cap.release()
            raise UnavailableError(f"camera {self.source} can't be opened (no such device or stream, "
                                   f"or no OpenCV backend for it)")
        self._cap = cap
        self._lock = threading.Lock()
        self._cond = threading.Condition()
        self._frame: np.ndarray | None = None
        self._frame_time = 0.0
        self._error: str | None = None
        self._stop = threading.Event()
        self._thread = None
        if live:
            try:
                cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
            except cv2.error:
                pass
            self._thread = threading.Thread(target=self._reader, name=f"camera:{self.source}", daemon=True)
            self._thread.start()

    def _reader(self):
        failures = 0
        while not self._stop.is_set():
            with self._lock:
                cap = self._cap
                if cap is None:
                    return
                ok, frame = cap.read()
            with self._cond:
                if ok and frame is not None:
                    failures = 0
                    self._frame, self._frame_time, self._error = frame, time.monotonic(), None
                else:
                    failures += 1
                    self._error = "the stream gives no frames"
                self._cond.notify_all()
            if not ok:
                time.sleep(min(0.5, 0.02 * failures))

    def snapshot(self) -> np.ndarray:
        if not self.live:
            with self._lock:
                if self._cap is None:
                    raise UnavailableError(f"camera {self.source} is closed")
                ok, frame = self._cap.read()
            if not ok or frame is None:
                raise UnavailableError(f"camera {self.source}: no more frames")
            return as_image(frame, self.source)
        asked = time.monotonic()
        deadline = asked + self.timeout
        with self._cond:
            while self._frame is None or self._frame_time < asked:
                if self._cap is None:
                    raise UnavailableError(f"camera {self.source} is closed")
                left = deadline - time.monotonic()
                if left <= 0:
                    why = f": {self._error}" if self._error else ""
                    raise UnavailableError(f"camera {self.source} gave no frame within {self.timeout:g} s{why}")
                self._cond.wait(left)
            frame = self._frame
        return as_image(frame, self.source)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=self.timeout + 1)
        with self._lock:
            if self._cap is not None:
                self._cap.release()
                self._cap = None
        with self._cond:
            self._cond.notify_all()


_STREAM_SCHEMES = ("rtsp", "rtsps", "rtmp", "rtmps", "rtp", "udp", "tcp", "srt", "mms", "gst")


def open_camera(source, *, timeout: float = DEFAULT_TIMEOUT_S) -> Camera:
    """A :class:`Camera` for a config value: HTTP snapshot URL, V4L2 index or path, stream URL, or video file.

    Raises
    ------
    ConfigError
        ``source`` is not something a camera can be opened from.
    UnavailableError
        A device or stream that can't be opened (HTTP sources are contacted at
        the first snapshot, so a camera that comes up later still works).
    """
    if isinstance(source, bool) or source is None:
        raise ConfigError(f"camera must be an HTTP snapshot URL, a stream URL or a V4L2 index, not {source!r}",
                          "camera")
    if isinstance(source, int):
        return _v4l2(source, f"V4L2 device {source}", timeout)
    if not isinstance(source, str) or not source.strip():
        raise ConfigError(f"camera must be an HTTP snapshot URL, a stream URL or a V4L2 index, not {source!r}",
                          "camera")
    s = source.strip()
    if s.isdigit():
        return _v4l2(int(s), f"V4L2 device {s}", timeout)
    if re.fullmatch(r"/dev/video\d+", s) or s.startswith("/dev/v4l/"):
        if not Path(s).exists():
            raise UnavailableError(f"camera {s}: no such V4L2 device")
        return _v4l2(s, s, timeout)
    scheme = urlsplit(s).scheme.lower() if "://" in s else ""
    if scheme in ("http", "https"):
        return HttpSnapshotCamera(s, timeout)
    if scheme in _STREAM_SCHEMES or scheme.startswith("rtsp"):
        return CaptureCamera(s, api=cv2.CAP_FFMPEG, live=True, timeout=timeout)
    if scheme == "file":
        s = urlsplit(s).path
        scheme = ""
    if not scheme:
        if not Path(s).is_file():
            raise ConfigError(f"camera {s!r} is neither a URL, a V4L2 device nor an existing video file", "camera")
        return CaptureCamera(s, live=False, timeout=timeout)
    raise ConfigError(f"camera URL scheme {scheme!r} is not supported (use http(s):// for snapshots, "
                      f"rtsp:// or another stream URL, or a V4L2 index)", "camera")


def _v4l2(target, name: str, timeout: float) -> CaptureCamera:
    api = cv2.CAP_V4L2 if hasattr(cv2, "CAP_V4L2") else cv2.CAP_ANY
    return CaptureCamera(target, source=name, api=api, live=True, timeout=timeout)
