"""A head's camera as the service shares it: opened on first use, one snapshot at a time."""

from __future__ import annotations

import threading
from typing import Callable

import numpy as np

from .errors import NotFound, PanTiltError, UnavailableError


class HeadCamera:
    """The camera of head ``head_id`` (``source``: the configuration's ``heads.camera``), behind one lock."""

    def __init__(self, head_id: str, source, factory: Callable | None = None):
        self.head_id, self.source, self._factory = head_id, source, factory
        self._camera = None
        self._lock = threading.Lock()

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
                return self._camera.snapshot()
            except PanTiltError:
                raise
            except Exception as e:
                raise UnavailableError(f"head {self.head_id}: camera snapshot failed: {e}") from None

    def close(self) -> None:
        with self._lock:
            if self._camera is not None and hasattr(self._camera, "close"):
                try:
                    self._camera.close()
                except Exception:
                    pass
            self._camera = None
