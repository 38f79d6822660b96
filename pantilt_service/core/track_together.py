"""Several heads, one target (spec section 12, ``POST /targets/track``): triangulated where two or more see it,
followed by every named head, also the ones that don't see it.

Each head has a :class:`Follower`: one head's :class:`~.tracking.Tracker` (its thread, its marker finding in
the head's own frames or its external detections, its velocity pursuit, dead-man, limits, the unit's slowest
speed, and its ending at a halt or any newer move on its head: the core's rule, kept once, in the tracker),
whose sightings go to the shared :class:`TogetherTrack` instead of its own filter, and whose aim is the
world point's bearing from its head. A sighting is the target's pixel with the head's steps when that
frame was exposed (the poll history). Each new one is triangulated (:func:`calibration.triangulation.triangulate`,
with the calibration's noise or a detection's, whichever is larger) with the other heads' newest sightings
no older than :data:`MAX_SKEW_S`: no two heads' frames are exposed together, so each sighting's noise is grown
by how far the target may have moved between them (at its filtered speed) and by how far the image slid in the
exposure's timing uncertainty. A fix the filter's prediction can't explain (:data:`GATE_SIGMA`) is refused; the
others, with their covariance, update a constant-velocity filter of the point
(:class:`calibration.point_filter.PointFilter`). Every follower pursues the steps that put the predicted point
on its hold pixel, with the rate the point's velocity gives them as feed-forward, and coasts on the prediction
for :data:`COAST_S` without a fix.

When any follower ends (a halt or a newer move on its head, lost, an error), the whole track ends and the
other heads come to rest where the track's move is still their newest. One several-heads track at a time:
a new one replaces it, as does one head's own track on any of its heads.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import threading
import time

import numpy as np

from calibration import head_views
from calibration import triangulation as tri
from calibration.point_filter import PointFilter
from calibration.pursuit import steps_at
from calibration.reposition import solve

from . import commands as C
from .errors import NotFound, PanTiltError, UnavailableError
from .outcomes import TrackOutcome
from .ports import now_iso
from .targets import LocalHeads, _need_calibration, check_expiry, one_world
from .tracking import Tracker

log = logging.getLogger("pantilt.track")

MAX_SKEW_S = 0.6           # sightings of two heads this far apart in exposure are combined (the frames come at 2-25 Hz)
# a sighting's noise beyond the calibration's or a detection's (head_views.default_sigma_px): a moving head's
# frame is placed in time to within this (the read's start, not the sensor's exposure) ...
EXPOSURE_TIMING_S = 0.1
# ... and the target moves between two heads' exposures: at the filtered speed once it is known, this before
SPEED_PRIOR_M_S = 0.5
KNOWN_AFTER_FIXES = 3
GATE_SIGMA = 6.0           # a fix this many sigmas from where the filter expects the point is not the target's
ACCEL_M_S2 = 0.3           # the point's white acceleration, m/s^2: a walking target's turns
RATE_DT_S = 0.1            # the feed-forward rate: the steps of the point now and this much later
# the point's filter predicts its motion between fixes, which come as seldom as every 0.6 s (two heads' frames
# within MAX_SKEW_S): the heads follow the prediction this long without a fix, then hold still
COAST_S = 1.2
_ids = itertools.count(1)


class _Aim:
    """One axis of a follower's aim, as the tracker's own filters answer it: ``state_at(t)`` -> (steps, steps/s)."""

    def __init__(self, follower: "Follower", axis: int):
        self.follower, self.axis = follower, axis

    @property
    def started(self) -> bool:              # told of a fix: the filter has one
        return self.follower.last_seen is not None

    def state_at(self, t: float) -> tuple[float, float]:
        steps, rate = self.follower.aim(t)
        return steps[self.axis], rate[self.axis]


class Follower(Tracker):
    """One head of a several-heads track: a tracker whose sightings are the world's and whose aim is the point."""

    coast_s = COAST_S

    def __init__(self, together: "TogetherTrack", worker, cmd: C.Track, who, origin: str, epoch: int):
        super().__init__(together.trackers, worker, cmd, who, origin, epoch)
        self.together = together
        self.id = together.id
        self._aimed: tuple[float, tuple, tuple] | None = None
        with self._lock:
            self._state.update(id=self.id, sees=False, seen=None)

    def start(self) -> None:
        self._ensure_model()           # a head that sees nothing still aims: its model from the start
        super().start()

    def _ensure_model(self, image_size=None) -> None:
        super()._ensure_model(image_size)
        if self.filters is not None and not isinstance(self.filters[0], _Aim):
            self.filters = [_Aim(self, 0), _Aim(self, 1)]

    def _update(self, t_exp: float, pixel: np.ndarray) -> None:
        """A sighting in this head's frame: to the world, with the head's steps at its exposure."""
        self._ensure_model()
        hist = self.w.position_history()
        if self.model is None or not hist:
            return
        times, pans, tilts = zip(*hist)
        steps = steps_at(times, pans, tilts, t_exp)
        later = steps_at(times, pans, tilts, t_exp + EXPOSURE_TIMING_S)
        # how far the image slid in the exposure's timing uncertainty, pixels
        slide = self.model.K[0, 0] * math.hypot((later[0] - steps[0]) * self.model.pan_scale,
                                                (later[1] - steps[1]) * self.model.tilt_scale)
        with self._lock:
            self._state.update(pixel=[float(pixel[0]), float(pixel[1])], sees=True, seen=now_iso(),
                               error_px=float(np.linalg.norm(pixel - self.hold)),
                               detections=self._state["detections"] + 1,
                               latency_ms=1000.0 * (time.monotonic() - t_exp))
        self.together.sighting(self, t_exp, np.asarray(pixel, float), steps, slide)

    def fixed(self, now: float) -> None:
        """The world point was fixed again: the target is seen (by two heads, maybe not by this one)."""
        first = self.last_seen is None or self._state["state"] == "lost"
        self.last_seen = now
        self._seen_steps = list(self.aim(now)[0])      # where a search along the prediction is centred
        if first:
            with self._lock:
                self._state.update(state="tracking", since=now_iso(), lost_phase=None)
            self._publish()

    def aim(self, t: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """The steps that put the point predicted at ``t`` on the hold pixel, and their rate."""
        if self._aimed is not None and self._aimed[0] == t:
            return self._aimed[1], self._aimed[2]
        X, V, _ = self.together.predicted(t)
        hist = self.w.position_history()
        current = hist[-1][1:] if hist else (0, 0)
        try:                           # two solves: a tenth of one batched solve's time for two points
            a = solve(self.model, X, self.hold, current_steps=current).exact_steps
            b = solve(self.model, X + V * RATE_DT_S, self.hold, current_steps=a).exact_steps
        except PanTiltError:           # behind the camera, out of reach: this head stays where it is
            a, b = (float(current[0]), float(current[1])), (float(current[0]), float(current[1]))
        steps = (float(a[0]), float(a[1]))
        rate = (float((b[0] - a[0]) / RATE_DT_S), float((b[1] - a[1]) / RATE_DT_S))
        self._aimed = (t, steps, rate)
        return steps, rate

    def _finish(self, state: str, reason: str, *, stop_head: bool) -> None:
        super()._finish(state, reason, stop_head=stop_head)
        self.together.ended(self, state, reason)


class Fusion:
    """Sightings of one target by several heads, to fixes of the world point and its filter (one clock for all the
    times it is given: a host's monotonic one, or the fleet front's Unix one). Thread-safe."""

    def __init__(self, views: dict):
        self.views = views                     # head -> calibration.head_views.View
        self.filter = PointFilter(ACCEL_M_S2)
        self._latest: dict[str, tuple[float, np.ndarray, tuple, float]] = {}
        self._range: dict[str, float] = {}     # metres from each head to the point, at the last fix
        self._lock = threading.Lock()
        self.fixes = self.refused = 0
        self.last_refusal: str | None = None
        self.last_fix: dict | None = None

    def sighting(self, head: str, t: float, pixel, steps, slide_px: float = 0.0) -> bool:
        """Head ``head`` saw the target at ``pixel`` in a frame exposed at ``t`` with the head at ``steps``
        (``slide_px``: how far its image slid within the exposure's timing uncertainty); True when it gave a fix."""
        with self._lock:
            self._latest[head] = (t, np.asarray(pixel, float), tuple(steps), slide_px)
            used = [(h, s) for h, s in self._latest.items() if abs(s[0] - t) <= MAX_SKEW_S]
            if len(used) < 2:
                return False
            # the sightings are of different instants (no two heads' frames are exposed together): each is taken
            # as it was, its noise grown by how far the target may have moved in between, as its head sees it
            speed = SPEED_PRIOR_M_S
            if self.fixes >= KNOWN_AFTER_FIXES:
                speed = float(np.linalg.norm(self.filter.state_at(t)[1])) + 0.05
            views = []
            for h, s in used:
                v = self.views[h]
                moved_px = v.model.K[0, 0] * speed * abs(t - s[0]) / self._range.get(h, 2.0)
                views.append(dataclasses.replace(v, sigma_px=math.sqrt(v.sigma_px ** 2 + s[3] ** 2 + moved_px ** 2)))
            try:
                fix = tri.triangulate(views, np.array([s[1] for _, s in used], float),
                                      np.array([s[2] for _, s in used], float))
            except (PanTiltError, ArithmeticError, ValueError, np.linalg.LinAlgError) as e:
                self.refused += 1
                self.last_refusal = str(e)
                return False
            if self.fixes >= KNOWN_AFTER_FIXES:
                X, _, P = self.filter.state_at(t)
                d = fix.world - X
                if d @ np.linalg.solve(P + fix.covariance, d) > GATE_SIGMA ** 2:
                    self.refused += 1
                    self.last_refusal = (f"a fix {np.linalg.norm(d):.2f} m from where the point was expected: "
                                         "not taken")
                    return False
            if not self.filter.update(t, fix.world, fix.covariance):
                return False
            self._range.update({h: float(r) for (h, _), r in zip(used, fix.ranges_m)})
            self.fixes += 1
            self.last_fix = {"world": [float(v) for v in fix.world], "heads": [h for h, _ in used],
                             "angle_deg": float(fix.angle_deg), "residuals_px": [float(r) for r in fix.residuals_px],
                             "sigma_px": [round(v.sigma_px, 2) for v in views],
                             "skew_s": float(max(s[0] for _, s in used) - min(s[0] for _, s in used))}
            return True

    def predicted(self, t: float):
        """The point's (position, velocity, position covariance) at ``t``: the filter as the last fix left it."""
        with self._lock:
            return self.filter.state_at(t)

    def view(self, t: float | None) -> dict:
        """The point at ``t`` (None: at its last fix) and how it was found."""
        with self._lock:
            world = velocity = cov = None
            if self.filter.started:
                X, V, P = self.filter.state_at(self.filter.t if t is None else t)
                world, velocity = [float(v) for v in X], [float(v) for v in V]
                cov = [[float(v) for v in row] for row in P]
            return {"world": world, "velocity_m_s": velocity, "covariance": cov, "fixes": self.fixes,
                    "refused": self.refused, "last_refusal": self.last_refusal, "last_fix": self.last_fix}


class TogetherTrack:
    """One target followed by several heads: the fixes, the point's filter, the followers."""

    def __init__(self, control, workers: list, cals: dict, cmd: C.TrackTogether, who, origin: str, epochs: dict):
        self.id = f"w-{next(_ids)}"
        self.trackers = control.trackers
        self.cmd = cmd
        self.fusion = Fusion({h: head_views.view_from_result(h, c.model, c.result, None, "detection") for h, c in cals.items()})
        self._lock = threading.Lock()
        self._ending: str | None = None
        self.state, self.reason, self.since = "acquiring", None, now_iso()
        self.followers = {w.id: Follower(self, w, self._head_cmd(w), who, origin, epochs[w.id]) for w in workers}

    def _head_cmd(self, w) -> C.Track:
        t = self.cmd.target
        if t.source == "marker" and w.config.camera is not None:
            return t
        # a head without a camera sees nothing; an external target's sightings are posted per head
        return C.Track(source="external", hold_pixel=t.hold_pixel, lost_after_s=t.lost_after_s)

    def start(self) -> None:
        for f in self.followers.values():
            f.start()

    def stop(self, reason: str = "stopped", timeout: float = 3.0, keep=()) -> None:
        """End it; its heads come to rest, but those in ``keep``, which a newer command takes over as they are."""
        for h, f in self.followers.items():
            f.stop("replaced" if h in keep else reason, timeout=0)
        for h, f in self.followers.items():
            f.stop("replaced" if h in keep else reason, timeout=timeout)

    @property
    def alive(self) -> bool:
        return self.state in ("acquiring", "tracking")

    def predicted(self, t: float):
        return self.fusion.predicted(t)

    def detection(self, head: str, cmd: C.TrackDetection) -> None:
        f = self.followers.get(head)
        if f is None:
            raise NotFound(f"head {head} is not one of track {self.id}'s heads ({', '.join(self.followers)})")
        f.detection(cmd)

    # -- from the followers' threads ----------------------------------------------------------------
    def sighting(self, follower: Follower, t: float, pixel: np.ndarray, steps, slide_px: float) -> None:
        if not self.fusion.sighting(follower.w.id, t, pixel, steps, slide_px):
            return
        with self._lock:
            if self.state == "acquiring":
                self.state, self.since = "tracking", now_iso()
        now = time.monotonic()
        for f in self.followers.values():
            f.fixed(now)

    def ended(self, follower: Follower, state: str, reason: str) -> None:
        """One follower ended: the track ends, and its other heads come to rest."""
        with self._lock:
            if self._ending is not None:
                return
            self._ending = reason
            why = reason if reason in ("stopped", "the service is stopping") or reason.startswith("replaced") \
                else f"{reason} (head {follower.w.id})"
            self.state, self.reason, self.since = state, why, now_iso()
        for f in self.followers.values():
            if f is not follower:
                f.stop(why, timeout=0)
        self.trackers.service.bus.publish({"type": "track", "head": None, "track": self.id, "state": state,
                                           "reason": why, "heads": list(self.followers)})

    def view(self) -> dict:
        with self._lock:
            head = {"id": self.id, "state": self.state, "since": self.since, "reason": self.reason,
                    "source": self.cmd.target.source, "marker": self.cmd.target.marker}
        return {**head, **self.fusion.view(time.monotonic() if head["state"] in ("acquiring", "tracking") else None),
                "heads": {h: f.view() for h, f in self.followers.items()}}


class TogetherTracks:
    """The service's several-heads track: one at a time (a newer one, or a head's own track on one of its
    heads, replaces it)."""

    def __init__(self, control):
        self.control = control
        self._current: TogetherTrack | None = None
        self._lock = threading.Lock()

    def current(self) -> TogetherTrack:
        with self._lock:
            t = self._current
        if t is None:
            raise NotFound("no several-heads track since the service started; POST /targets/track starts one")
        return t

    def release(self, head: str, why: str) -> None:
        """A head's own track begins: the several-heads track that has this head ends first."""
        with self._lock:
            t = self._current
        if t is not None and t.alive and head in t.followers:
            t.stop(why, keep={head})

    def start(self, workers, cals, cmd, who, origin, epochs) -> TogetherTrack:
        with self._lock:
            old = self._current
        if old is not None and old.alive:
            old.stop("replaced by a newer several-heads track", keep={w.id for w in workers})
        for w in workers:              # one head's own track on any of them is replaced
            try:
                self.control.trackers.stop(w.id, "replaced")
            except NotFound:
                pass
        t = TogetherTrack(self.control, workers, cals, cmd, who, origin, epochs)
        with self._lock:
            self._current = t
        t.start()
        return t

    def close(self) -> None:
        with self._lock:
            t = self._current
        if t is not None and t.alive:
            t.stop("the service is stopping")


async def execute(control, command, who, meta: C.Meta):
    """``TrackTogether``, ``StopTrackTogether``, ``TrackTogetherDetection`` (``Control.execute(None, ...)``); the
    role is checked here as for any command."""
    import asyncio
    control.authorise(who, command)
    check_expiry(meta)
    loop = asyncio.get_running_loop()
    tracks: TogetherTracks = control.together
    if isinstance(command, C.StopTrackTogether):
        t = tracks.current()
        await loop.run_in_executor(None, t.stop, "stopped")
        for h in t.followers:
            await control._record(who, h, "track_stop", {"track": t.id}, meta)
        return TrackOutcome(t.view())
    if isinstance(command, C.TrackTogetherDetection):
        t = tracks.current()
        if not t.alive:
            raise NotFound(f"track {t.id} has ended ({t.state}); start a new one")
        t.detection(LocalHeads(control.service).check(command.head), command.detection)
        return TrackOutcome(t.view())
    heads = LocalHeads(control.service)
    ids = [heads.check(h) for h in command.heads]            # every name checked before any head moves
    cals = {h: _need_calibration(heads, h, "it can't place the target in the world nor point at it") for h in ids}
    one_world(cals)
    workers = [control.service.worker(h) for h in ids]
    for w in workers:
        w.check_lease(None)
        if not w.state().connected:
            raise UnavailableError(f"head {w.id} is not connected ({w.state().error}); no head was moved")
    if command.target.source == "marker" and sum(w.config.camera is not None for w in workers) < 2:
        raise NotFound(f"a marker is triangulated from two heads' frames, and only "
                       f"{sum(w.config.camera is not None for w in workers)} of {', '.join(ids)} has a camera "
                       "configured (heads.camera)")
    if command.target.source == "marker":
        for w in workers:
            if w.config.camera is not None:
                control.trackers.feed(w.id)
    epochs = {w.id: w.halt_count for w in workers}      # a halt on any of them from here on ends it
    t = await loop.run_in_executor(None, tracks.start, workers, cals, command, who, meta.origin, epochs)
    target = command.target
    for h in ids:
        await control._record(who, h, "track", {"track": t.id, "heads": ids, "source": target.source,
                                                "marker": target.marker, "lost_after_s": target.lost_after_s,
                                                "hold_pixel": None if target.hold_pixel is None
                                                else list(target.hold_pixel)}, meta)
    return TrackOutcome(t.view())
