"""The leased unit: what a calibration run drives, a unit-shaped proxy over a head's worker."""

from __future__ import annotations

import threading

from drivers.unit import PanTiltUnit

from .errors import CalibrationCancelled
from .worker import ARRIVAL, HeadWorker

#: halts a run makes itself (a move that timed out) or that a cancel sends: they end the run as failed or cancelled
OWN_HALTS = frozenset({"run", "cancel"})


class RunHalted(CalibrationCancelled):
    """A halt (any door's, ``Control.halt_now`` or the worker's) came during the run: it ends there, as halted."""


class LeasedUnit:
    """A ``PanTiltUnit``-shaped proxy whose calls go through a head's worker under a lease.

    What a calibration run drives: every command is queued behind (and
    serialised with) the worker's own polling, and carries the run's lease.
    """

    protocol = "proxy"

    def __init__(self, worker: HeadWorker, owner: str, cancel: threading.Event | None = None, *,
                 halts_from: int | None = None):
        self._w, self._owner, self._cancel = worker, owner, cancel
        # the worker's halt count when the run began: every command the run sends counts from it, so the
        # worker refuses a move once any halt came since (checked under the port, as a halt takes it)
        self._halts_from = worker.halt_count if halts_from is None else halts_from
        self.moving_to: tuple | None = None   # the target of the run's move in flight, until its wait returns

    def _call(self, name, *args):
        if self._cancel is not None and self._cancel.is_set() and name not in ("halt",):
            raise CalibrationCancelled("the run was cancelled")
        token = ARRIVAL.set((self._w.id, self._halts_from))
        try:
            return self._w.run("call", name, *args, owner=self._owner)
        finally:
            ARRIVAL.reset(token)

    def open(self):
        pass

    def close(self):
        pass

    def limits(self):
        return self._w.limits if self._w.limits is not None else self._call("limits")

    def resolution(self):
        return self._w.resolution if self._w.resolution is not None else self._call("resolution")

    def health(self):
        return self._w.unit.health()

    @property
    def frames(self):
        return self._w.unit.frames

    def position(self):
        return self._call("position")

    def move_to(self, pan=None, tilt=None):
        self.moving_to = (pan, tilt)
        return self._call("move_to", pan, tilt)

    def move_by(self, pan=0, tilt=0):
        self.moving_to = (pan, tilt)
        return self._call("move_by", pan, tilt)

    def wait(self, *args, **kwargs):
        """``PanTiltUnit.wait``; a halt that stopped the move meanwhile ends the run (``RunHalted``)."""
        pos = PanTiltUnit.wait(self, *args, **kwargs)
        self.moving_to = None
        if self._w.halt_count != self._halts_from:
            raise RunHalted(f"the head was halted during the run's move, at ({pos[0]}, {pos[1]}) steps")
        return pos

    def velocity(self, pan=0.0, tilt=0.0):
        return self._call("velocity", pan, tilt)

    def halt(self):
        return self._w.halt("run")

    def set_speed(self, pan=None, tilt=None):
        return self._call("set_speed", pan, tilt)

    def set_acceleration(self, pan=None, tilt=None):
        return self._call("set_acceleration", pan, tilt)

    def is_moving(self):
        return self._call("is_moving")

    # the device API's own polling and conversions work on any object with its methods
    move_to_angles = PanTiltUnit.move_to_angles
    position_angles = PanTiltUnit.position_angles
