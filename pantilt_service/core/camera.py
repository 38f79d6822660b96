"""A head's camera as the service shares it: opened on first use, one snapshot at a time.

It remembers the size of the last image it gave (every reader goes through it: the MJPEG feed,
snapshots, calibration runs), so a door can say how large the images are before any calibration;
:meth:`HeadCamera.probe` reads one image in the background when none has been read yet.
"""

from __future__ import annotations

import concurrent.futures
import logging
import threading
import time
from typing import Callable

import numpy as np

from .errors import NotFound, PanTiltError, UnavailableError

log = logging.getLogger("pantilt.camera")

PROBE_RETRY_S = 10.0     # a probe that failed (camera down) is not retried sooner than this


class HeadCamera:
    """The camera of head ``head_id`` (``source``: the configuration's ``heads.camera``), behind one lock."""

    def __init__(self, head_id: str, source, factory: Callable | None = None):
        self.head_id, self.source, self._factory = head_id, source, factory
        self._camera = None
        self._lock = threading.Lock()
        self.image_size: tuple[int, int] | None = None     # (width, height) of the last image read
        self._probe: concurrent.futures.Future | None = None
        self._probe_t = -PROBE_RETRY_S
        self._probe_lock = threading.Lock()
        self._closed = False

    def snapshot(self) -> np.ndarray:
        if self.source is None:
            # not an outage: there is no such image (404), so don't answer as if a server failed
            raise NotFound(f"head {self.head_id} has no camera configured (heads.camera)")
        with self._lock:
            if self._camera is None:
                try:
                    factory = self._factory
                    if factory is None:
                        from drivers.camera import open_camera as factory
                    self._camera = factory(self.source)
                except PanTiltError:
                    raise
                except Exception as e:
                    raise UnavailableError(f"head {self.head_id}: camera {self.source!r} can't be opened: {e}") \
                        from None
            try:
                img = self._camera.snapshot()
            except PanTiltError:
                raise
            except Exception as e:
                raise UnavailableError(f"head {self.head_id}: camera snapshot failed: {e}") from None
        shape = getattr(img, "shape", ())
        if len(shape) >= 2:
            self.image_size = (int(shape[1]), int(shape[0]))
        return img

    def probe(self) -> concurrent.futures.Future | None:
        """A future of the image size (None if unreadable) from one image read on a thread of its own.

        None when there is no camera. While a read is going, the same future; after a failed one,
        that failure's until ``PROBE_RETRY_S`` has passed (a dead camera is not hammered).
        """
        if self.source is None or self._closed:
            return None
        with self._probe_lock:
            fut = self._probe
            if fut is not None and (not fut.done() or fut.result() is not None
                                    or time.monotonic() - self._probe_t < PROBE_RETRY_S):
                return fut
            fut = self._probe = concurrent.futures.Future()
            fut.set_running_or_notify_cancel()   # a waiter that gives up can't cancel it for the others
            self._probe_t = time.monotonic()
        threading.Thread(target=self._read_size, args=(fut,), name=f"camera-probe:{self.head_id}",
                         daemon=True).start()
        return fut

    def _read_size(self, fut: concurrent.futures.Future) -> None:
        try:
            if not self._closed:
                self.snapshot()
        except Exception as e:
            log.info("head %s: the camera's image size is not known yet: %s", self.head_id, e)
        fut.set_result(self.image_size)

    def close(self) -> None:
        self._closed = True      # no background read reopens it after the service stopped
        with self._lock:
            if self._camera is not None and hasattr(self._camera, "close"):
                try:
                    self._camera.close()
                except Exception:
                    pass
            self._camera = None
