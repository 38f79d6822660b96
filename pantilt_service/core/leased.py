"""The leased unit: what a calibration run drives, a unit-shaped proxy over a head's worker."""

from __future__ import annotations

import threading

from drivers.unit import PanTiltUnit

from .errors import CalibrationCancelled, CalibrationError
from .worker import HeadWorker


class LeasedUnit:
    """A ``PanTiltUnit``-shaped proxy whose calls go through a head's worker under a lease.

    What a calibration run drives: every command is queued behind (and
    serialised with) the worker's own polling, and carries the run's lease.
    """

    protocol = "proxy"

    def __init__(self, worker: HeadWorker, owner: str, cancel: threading.Event | None = None):
        self._w, self._owner, self._cancel = worker, owner, cancel
        self._halts = worker.halt_count   # the worker's halt count when the run's last move was sent

    def _call(self, name, *args):
        if self._cancel is not None and self._cancel.is_set() and name not in ("halt",):
            raise CalibrationCancelled("the run was cancelled")
        return self._w.run("call", name, *args, owner=self._owner)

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
        self._halts = self._w.halt_count
        return self._call("move_to", pan, tilt)

    def move_by(self, pan=0, tilt=0):
        self._halts = self._w.halt_count
        return self._call("move_by", pan, tilt)

    def wait(self, *args, **kwargs):
        """``PanTiltUnit.wait``; a halt (``POST /halt``) that stopped the move meanwhile ends the run."""
        pos = PanTiltUnit.wait(self, *args, **kwargs)
        if self._w.halt_count != self._halts and not (self._cancel is not None and self._cancel.is_set()):
            raise CalibrationError(f"the head was halted during the run's move, at ({pos[0]}, {pos[1]}) steps: "
                                   "the run stops there; start a new one")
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
