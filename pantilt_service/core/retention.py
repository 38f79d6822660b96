"""Retention: the service prunes what it no longer needs to keep (``[retention]``, spec section 7 extended).

Finished runs with their events, station images and verification results after ``runs_days``; station
images alone after ``station_images_days``; audit records after ``audit_days`` (0 keeps a kind for ever).
Never a running run, the run of a calibration, a baseline's run, or a head's newest verification
(``Store.prune``). Pruned once at start and then hourly, on a thread of its own.
"""

from __future__ import annotations

import logging
import threading
import time
from datetime import datetime, timedelta, timezone

log = logging.getLogger("pantilt.retention")
EVERY_S = 3600.0


def _cutoff(now: float, days: int) -> str | None:
    if days <= 0:
        return None
    t = datetime.fromtimestamp(now, timezone.utc) - timedelta(days=days)
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


class Retention:
    def __init__(self, store, config, *, every_s: float = EVERY_S):
        self.store, self.config, self.every_s = store, config, every_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.last: dict | None = None   # what the last pruning deleted

    def prune(self, now: float | None = None) -> dict:
        """Prune now (``now``: Unix seconds the cut-offs count back from); how many of each kind went."""
        now = time.time() if now is None else now
        c = self.config
        counts = self.store.prune(runs_before=_cutoff(now, c.runs_days),
                                  images_before=_cutoff(now, c.station_images_days),
                                  audit_before=_cutoff(now, c.audit_days))
        self.last = counts
        if any(counts.values()):
            log.info("retention: pruned %s", ", ".join(f"{v} {k}" for k, v in counts.items() if v))
        return counts

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="pantilt-retention", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def _loop(self) -> None:
        while True:
            try:
                self.prune()
            except Exception:   # a database error now is tried again in an hour; nothing is lost by waiting
                log.exception("retention: pruning failed")
            if self._stop.wait(self.every_s):
                return
