"""Following a moving target (issue 21, spec section 12): one tracker per head, in the core.

A :class:`Tracker` is a thread that takes the target's detections (an ArUco marker it finds in the
head's own camera frames, a clicked region it follows there by its appearance (:mod:`.region_source`),
or detections an external detector posts with their exposure times),
turns each into the steps that would put the target on the hold pixel *at the pose the head had when
that frame was exposed* (the worker's poll history, :func:`calibration.pursuit.steps_at`, and
:func:`calibration.pursuit.required_steps` through the active calibration, else the nominal lens of
:mod:`.nominal`, which the state says), filters those per axis (:class:`calibration.pursuit.AxisFilter`),
predicts them to the moment its command reaches the wire, and commands velocity moves (feed-forward
plus a bounded correction, within the limits) with a short dead-man, through the head's worker.

It follows only while nothing else moves the head: every command it sends is conditional on its own
being the newest move (:meth:`HeadWorker.submit_unless_moved`) and counts from the halts when the track
began (``ARRIVAL``), so a halt, or any other move from any door, ends the track at once, and the worker
refuses the tracker's next command if the tracker has not noticed yet. A target missed for a moment is
followed on the prediction (:data:`COAST_S`); then it is ``lost``: held (``lost_phase`` ``hold``, the head at
rest where it lost it, :data:`HOLD_S`), then searched for along its predicted path (``search``: the prediction
pursued, within the limits and :data:`SEARCH_DEG` of where it was last seen), re-acquired if it shows again,
and after ``lost_after_s`` without a detection the track ends ``stopped`` with the head at rest. State
changes are ``track`` events, and each sighting (its pixel and the head's steps at its exposure) a
``track_sighting`` event, which the fleet front triangulates over hosts.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import logging
import math
import threading
import time

import cv2
import numpy as np

from calibration.pursuit import AxisFilter, pursuit_rate, required_steps, steps_at

from . import commands as C
from . import markers, nominal
from .angles import Angles
from .errors import ConfigError, LimitError, NoCalibration, NotFound, PanTiltError, Superseded, UnavailableError
from .outcomes import TrackOutcome
from .ports import now_iso
from .region_source import RegionSource, clicked_region
from .worker import ARRIVAL

log = logging.getLogger("pantilt.track")

DEADMAN_S = 0.5          # a tracker's velocity stops this long after its last command (a dead tracker)
COMMAND_EVERY_S = 0.15   # re-commanded at least this often (the dead-man's keep-alive) ...
MIN_CHANGE_DEG_S = 0.2   # ... or as soon as the rate changes by more than this
TICK_S = 0.05            # how long the loop waits for a measurement before it re-checks and re-commands
COAST_S = 0.4            # a missed detection or two: the head follows the prediction this long, still "tracking"
HOLD_S = 0.3             # then "lost", phase "hold": at rest, where the target may show again (no motion blur)
SEARCH_DEG = 25.0        # then phase "search": the prediction pursued, no farther than this from the last sighting
GAIN = 2.0               # 1/s: how fast the residual is corrected (the frames come at 5-25 Hz)
CORRECTION_DEG_S = 20.0  # the correction's bound, degrees per second
MAX_RATE_DEG_S = 60.0    # the tracker never turns faster than this
LIMIT_MARGIN_DEG = 1.0   # the target is followed no closer than this to a limit
WIRE_S = 0.03            # from deciding a command to its acting (the worker's queue and the serial line)
# the filter: constant acceleration driven by white jerk (bench/tracking.py's choice: follows manoeuvres)
FILTER_ORDER, FILTER_JERK_DEG = 2, 20.0
DETECTION_SIGMA_PX = 0.5
ROI_SIDES = 3.0          # a marker is looked for within this many of its sides of where it was last seen

STATES = ("acquiring", "tracking", "lost", "stopped")
LOST_PHASES = ("hold", "search")
AXES = ("pan", "tilt")
_ids = itertools.count(1)


class Tracker:
    """One track of one head; :meth:`start`, :meth:`stop`, :meth:`view`, :meth:`detection`."""

    coast_s = COAST_S     # a follower of a world point filtered over several heads coasts longer

    def __init__(self, trackers: "Trackers", worker, cmd: C.Track, who, origin: str, epoch: int,
                 region: RegionSource | None = None):
        self.trackers, self.w, self.cmd = trackers, worker, cmd
        self.region = region                  # a pixel target's source: the clicked region
        self.id = f"t-{next(_ids)}"
        self.who = getattr(who, "name", None)
        self.origin = origin
        self.epoch = epoch                    # the head's halt count when the track was asked for
        self.seq = worker.moves_sent          # the newest move: ours once we have sent one
        self.sent_any = False
        self._stop = threading.Event()
        self._stop_reason = "stopped"
        self._lock = threading.Lock()
        self._external: collections.deque = collections.deque(maxlen=64)
        self._have_external = threading.Event()
        self._thread: threading.Thread | None = None
        self.model = None
        self.model_from = None
        self.hold = None if cmd.hold_pixel is None else np.asarray(cmd.hold_pixel, float)
        self.filters: list[AxisFilter] | None = None
        self.started_at = time.monotonic()
        self.last_seen: float | None = None
        self.last_v = (0.0, 0.0)
        self.last_sent = -math.inf
        self.angles = Angles.of(trackers.service, worker.id)
        self._state = {"id": self.id, "head": worker.id, "state": "acquiring", "pixel": None, "error_px": None,
                       "rate_deg_s": {"pan": 0.0, "tilt": 0.0}, "since": now_iso(), "source": cmd.source,
                       "marker": cmd.marker, "hold_pixel": None if self.hold is None else list(self.hold),
                       "model": None, "note": None, "latency_ms": None, "detections": 0, "reason": None,
                       "confidence": None, "lost_phase": None}
        self._seen_steps: list[float] | None = None   # the filtered target where it was last seen (the search's centre)
        self._detector = None
        self._roi = None                      # (u, v, side) of the marker's last sighting
        self._frame_seq = 0
        speeds = worker.speed_range or {}
        self._min_speed = [speeds.get(a, (0.0, 0.0))[0] for a in AXES]   # steps/s: a FLIR's base speed
        self._fresh: float | None = None      # the exposure of a detection no command has acted on yet
        #: seconds from a frame's exposure to the first command on the wire that acted on it (the newest 2000)
        self.exposure_to_command: collections.deque[float] = collections.deque(maxlen=2000)

    # -- what the core calls ---------------------------------------------------------------------
    def start(self) -> None:
        self._publish()
        self._thread = threading.Thread(target=self._run, name=f"track-{self.w.id}-{self.id}", daemon=True)
        self._thread.start()

    def stop(self, reason: str = "stopped", timeout: float = 3.0) -> None:
        """End the track; the head comes to rest if the track's move is still the newest."""
        self._stop_reason = reason
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout)

    @property
    def alive(self) -> bool:
        return self._state["state"] in ("acquiring", "tracking", "lost")

    def view(self) -> dict:
        with self._lock:
            return {**self._state, "rate_deg_s": dict(self._state["rate_deg_s"])}

    def detection(self, cmd: C.TrackDetection) -> None:
        """An external detection: the frame exposed at ``cmd.time`` (Unix s) showed the target at its centre."""
        if self.cmd.source != "external":
            what = f"marker {self.cmd.marker}" if self.cmd.source == "marker" else "a clicked region"
            raise ConfigError(f"track {self.id} follows {what} in the head's own frames; "
                              "detections are for a track of an \"external\" target", "target")
        t_mono = time.monotonic() - (time.time() - float(cmd.time))
        self._external.append((t_mono, np.asarray(cmd.centre, float)))
        self._have_external.set()

    # -- the thread ------------------------------------------------------------------------------
    def _run(self) -> None:
        ARRIVAL.set((self.w.id, self.epoch))    # a halt since the track began voids every command it sends
        feed = self.trackers.feed(self.w.id) if self.cmd.source != "external" else None
        try:
            with feed.watching() if feed is not None else contextlib.nullcontext():
                while True:
                    ended = self._ended_by_others()
                    if ended is not None:
                        return self._finish("stopped", ended, stop_head=False)
                    if self._stop.is_set():
                        return self._finish("stopped", self._stop_reason, stop_head=self._stop_reason != "replaced")
                    for t_exp, pixel in self._measurements(feed):
                        self._update(t_exp, pixel)
                    now = time.monotonic()
                    if now - (self.last_seen if self.last_seen is not None else self.started_at) > \
                            self.cmd.lost_after_s:
                        searched = " (held, then searched along its path)" if self.last_seen is not None else ""
                        return self._finish("stopped", f"lost: no detection for {self.cmd.lost_after_s:g} s{searched}",
                                            stop_head=True)
                    self._command(now)
        except Superseded as e:
            halted = self.w.halt_count != self.epoch
            self._finish("stopped", "halt" if halted else f"superseded: {e}", stop_head=False)
        except Exception as e:   # the track ends, the head stops; the service goes on
            if not isinstance(e, PanTiltError):
                log.exception("track %s of head %s failed", self.id, self.w.id)
            self._finish("stopped", f"error: {e}", stop_head=True)

    def _ended_by_others(self) -> str | None:
        if self.w.halt_count != self.epoch:
            return "halt"
        if self.w.moves_sent != self.seq:
            return "superseded: a newer move came from elsewhere"
        return None

    def _measurements(self, feed):
        if feed is None:
            self._have_external.wait(TICK_S)
            self._have_external.clear()
            out = []
            while self._external:
                out.append(self._external.popleft())
            return sorted(out, key=lambda m: m[0])
        frame = feed.next_frame(self._frame_seq, TICK_S)
        if frame is None or frame.image is None:
            return []
        self._frame_seq = frame.seq
        self._ensure_model((frame.width, frame.height))
        if self.region is not None:
            pixel = self.region.locate(frame.image, frame.exposure, self.model, self.w.position_history())
            with self._lock:
                self._state["confidence"] = round(self.region.last.confidence, 3) if self.region.last else None
        else:
            pixel = self._find_marker(frame.image)
        return [] if pixel is None else [(frame.exposure, pixel)]

    def _find_marker(self, img: np.ndarray):
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if self._detector is None:
            params = cv2.aruco.DetectorParameters()
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.w.config.track_dictionary))
            self._detector = cv2.aruco.ArucoDetector(dictionary, params)
        x0 = y0 = 0
        if self._roi is not None:      # where it was: a small search first, the whole frame if it isn't there
            u, v, side = self._roi
            r = int(ROI_SIDES * side) + 16
            x0, y0 = max(0, int(u) - r), max(0, int(v) - r)
            found = self._detect(img[y0:int(v) + r, x0:int(u) + r], x0, y0)
            if found is not None:
                return found
        return self._detect(img, 0, 0)

    def _detect(self, img, x0, y0):
        if img.size == 0:
            return None
        corners, ids, _ = self._detector.detectMarkers(img)
        if ids is None:
            return None
        for c, i in zip(corners, ids.ravel()):
            if int(i) == self.cmd.marker:
                c = c.reshape(4, 2) + [x0, y0]
                centre = c.mean(axis=0)
                self._roi = (centre[0], centre[1], float(np.linalg.norm(c[0] - c[2])) / math.sqrt(2))
                return centre
        return None

    def _ensure_model(self, image_size=None) -> None:
        if self.model is not None:
            return
        svc = self.trackers.service
        model = svc.model(self.w.id)
        if model is not None:
            self.model, self.model_from, note = model, "calibration", None
        else:
            size = image_size or self.w.camera.image_size
            if size is None:                     # an external target's track reads no frames: ask the camera once
                probe = self.w.camera.probe()
                with contextlib.suppress(Exception):
                    size = probe.result(3.0) if probe is not None else None
            res = self.w.resolution
            if size is None or res is None:
                return
            fov = nominal.nominal_fov_deg(size, self.w.config.fov_deg)
            self.model = nominal.nominal_model(size, fov, (res.pan, res.tilt))
            self.model_from = "nominal"
            note = ("no active calibration: bearings from a nominal lens of %.1f x %.1f deg and the reference "
                    "mounting; calibrate the head for exact tracking" % fov)
        if self.hold is None:
            self.hold = np.asarray(self.model.principal_point, float)
        deg = [math.degrees(abs(self.model.pan_scale)), math.degrees(abs(self.model.tilt_scale))]
        meas = DETECTION_SIGMA_PX / (self.model.K[0, 0] * abs(self.model.pan_scale))
        self.filters = [AxisFilter(noise_sigma=FILTER_JERK_DEG / d, meas_sigma=meas, order=FILTER_ORDER) for d in deg]
        self._deg_per_step = deg
        with self._lock:
            self._state.update(model=self.model_from, note=note, hold_pixel=[float(x) for x in self.hold])

    def _update(self, t_exp: float, pixel: np.ndarray) -> None:
        self._ensure_model()
        if self.model is None:
            return
        hist = self.w.position_history()
        if not hist:
            return
        times, pans, tilts = zip(*hist)
        s_e = steps_at(times, pans, tilts, t_exp)
        try:
            req = required_steps(self.model, pixel, s_e, self.hold, depth_m=self.w.config.default_depth_m)
        except PanTiltError:          # a pixel past the lens's fold, a pose the model can't solve: not news
            return
        for f, z in zip(self.filters, req):
            f.update(t_exp, z)
        self._seen_steps = [f.state_at(t_exp)[0] for f in self.filters]
        # the sighting with the head's steps at its exposure, for whoever triangulates it (the fleet front)
        self.trackers.service.bus.publish({
            "type": "track_sighting", "head": self.w.id, "track": self.id,
            "time": time.time() - (time.monotonic() - t_exp), "pixel": [float(pixel[0]), float(pixel[1])],
            "pan_steps": float(s_e[0]), "tilt_steps": float(s_e[1])})
        self._fresh = t_exp
        now = time.monotonic()
        first = self.last_seen is None or self._state["state"] == "lost"
        self.last_seen = now
        with self._lock:
            lat = 1000.0 * (now - t_exp)
            old = self._state["latency_ms"]
            self._state.update(pixel=[float(pixel[0]), float(pixel[1])],
                               error_px=float(np.linalg.norm(pixel - self.hold)), detections=self._state["detections"] + 1,
                               latency_ms=lat if old is None else 0.8 * old + 0.2 * lat)
            if first:
                self._state.update(state="tracking", since=now_iso(), lost_phase=None)
        if first:
            self._publish()

    def _command(self, now: float) -> None:
        if self.filters is None or not self.filters[0].started:
            return                                         # acquiring: the head stays where it is
        hist = self.w.position_history()
        unseen = now - self.last_seen
        phase = None if unseen <= self.coast_s else "hold" if unseen <= self.coast_s + HOLD_S else "search"
        if phase is not None:
            self._lost(phase)
        if phase == "hold" or not hist:
            v = (0.0, 0.0)                                 # hold: at rest, for the target to show again
        else:
            times, pans, tilts = zip(*hist)
            head = steps_at(times, pans, tilts, now)
            t_act = now + WIRE_S
            lim = self.w.limits
            v = []
            for k, f in enumerate(self.filters):
                x, r = f.state_at(t_act)
                d = self._deg_per_step[k]
                if lim is not None:                        # not past a limit: wait there for the target
                    lo, hi = lim.pan if k == 0 else lim.tilt
                    margin = LIMIT_MARGIN_DEG / d
                    if not lo + margin <= x <= hi - margin:
                        x, r = min(max(x, lo + margin), hi - margin), 0.0
                if phase == "search":                      # along its path, but not forever
                    reach = SEARCH_DEG / d
                    seen = self._seen_steps[k]
                    if not seen - reach <= x <= seen + reach:
                        x, r = min(max(x, seen - reach), seen + reach), 0.0
                head_act = head[k] + self.last_v[k] * WIRE_S
                v.append(round(pursuit_rate(x, r, head_act, gain=GAIN, max_rate=MAX_RATE_DEG_S / d,
                                            max_correction=CORRECTION_DEG_S / d)))
            v = self._within_speeds(v)
        change = max(abs(a - b) * d for a, b, d in zip(v, self.last_v, self._deg_per_step))
        idle = v == (0.0, 0.0) and self.last_v == (0.0, 0.0)
        if idle or (change <= MIN_CHANGE_DEG_S and now - self.last_sent < COMMAND_EVERY_S):
            return
        self._send(v)

    def _lost(self, phase: str) -> None:
        """Not seen for a while: the state is ``lost`` in ``phase`` (an event when that changes)."""
        with self._lock:
            changed = self._state["state"] != "lost" or self._state["lost_phase"] != phase
            if changed:
                self._state.update(state="lost", lost_phase=phase, pixel=None, error_px=None, since=now_iso())
        if changed:
            self._publish()

    def _send(self, v) -> None:
        v = self._within_speeds(v)
        for _ in range(3):
            try:
                res = self.w.submit_unless_moved(self.seq, "velocity", v[0], v[1], DEADMAN_S).result(5.0)
                break
            except LimitError as e:                     # into a limit the head is at: that axis waits there
                k = AXES.index(e.axis) if e.axis in AXES else None
                if k is None or not v[k]:
                    raise
                v = tuple(0.0 if i == k else x for i, x in enumerate(v))
        else:
            raise LimitError(f"head {self.w.id}: no velocity the unit takes follows the target", None, v, None)
        if "move_seq" in res and res["move_seq"] is not None:
            self.seq = res["move_seq"]
        self.sent_any = True
        self.last_v, self.last_sent = tuple(v), time.monotonic()
        if self._fresh is not None:
            self.exposure_to_command.append(self.last_sent - self._fresh)
            self._fresh = None
        a = self.angles
        with self._lock:
            self._state["rate_deg_s"] = {
                "pan": 0.0 if a.pan_scale is None else round(math.degrees(a.pan_scale * v[0]), 4),
                "tilt": 0.0 if a.tilt_scale is None else round(math.degrees(a.tilt_scale * v[1]), 4)}

    def _within_speeds(self, v) -> tuple[float, float]:
        """Below a unit's slowest speed: that speed when the command is at least half of it, else still."""
        out = []
        for k, x in enumerate(v):
            lo = self._min_speed[k]
            if 0 < abs(x) < lo:
                x = math.copysign(lo, x) if abs(x) >= lo / 2 else 0.0
            out.append(float(x))
        return out[0], out[1]

    def _finish(self, state: str, reason: str, *, stop_head: bool) -> None:
        if stop_head and self.sent_any:
            try:
                self.w.halt_if_newest(self.seq, f"track {self.id} {state}")
            except PanTiltError as e:
                log.warning("track %s: the head could not be stopped: %s", self.id, e)
        with self._lock:
            self._state.update(state=state, reason=reason, since=now_iso(), pixel=None, error_px=None,
                               rate_deg_s={"pan": 0.0, "tilt": 0.0})
        self._publish()

    def _publish(self) -> None:
        v = self.view()
        self.trackers.service.bus.publish({"type": "track", "head": self.w.id, "track": v["id"], "state": v["state"],
                                           "reason": v["reason"], "model": v["model"], "lost_phase": v["lost_phase"]})


class Trackers:
    """The service's trackers, one per head at a time (a new track replaces the head's old one)."""

    def __init__(self, service, feeds=None):
        self.service = service
        self._feeds = feeds
        self._by_head: dict[str, Tracker] = {}
        self._lock = threading.Lock()
        # held from reading a head's tracker to the new one running: two starts at once can't both find no
        # tracker (two would follow), nor one find the other's before it started (nothing to join)
        self._starting = threading.Lock()

    def feed(self, head_id: str):
        if self._feeds is None:
            raise UnavailableError(f"head {head_id}: this service reads no camera frames, so it can't find a "
                                   "marker; follow an \"external\" target instead")
        return self._feeds.get(head_id)

    def start(self, worker, cmd: C.Track, who, origin: str, epoch: int,
              region: RegionSource | None = None) -> Tracker:
        if cmd.source != "external":
            self.camera_feed(worker, cmd)
        elif self.service.model(worker.id) is None and worker.config.camera is None:
            raise NoCalibration(f"head {worker.id} has neither a calibration nor a camera: an external target's "
                                "pixels can't be turned into bearings without the image's size; calibrate the head")
        with self._starting:
            with self._lock:
                old = self._by_head.get(worker.id)
            if old is not None and old.alive:
                old.stop("replaced")
            tracker = Tracker(self, worker, cmd, who, origin, epoch, region)
            with self._lock:
                self._by_head[worker.id] = tracker    # a stop meanwhile finds it, and its thread ends at once
            tracker.start()
        return tracker

    def camera_feed(self, worker, cmd: C.Track):
        """The feed a marker or a clicked region is looked for in; NotFound without a camera."""
        if worker.config.camera is None:
            what = f"find marker {cmd.marker} in" if cmd.source == "marker" else "follow a clicked region in"
            raise NotFound(f"head {worker.id} has no camera configured (heads.camera) to {what}")
        return self.feed(worker.id)

    def get(self, head_id: str) -> Tracker:
        with self._lock:
            t = self._by_head.get(head_id)
        if t is None:
            raise NotFound(f"head {head_id} has not tracked anything since the service started")
        return t

    def stop(self, head_id: str, reason: str) -> Tracker:
        t = self.get(head_id)
        if t.alive:
            t.stop(reason)
        return t

    def close(self) -> None:
        with self._lock:
            trackers = list(self._by_head.values())
        for t in trackers:
            if t.alive:
                t.stop("the service is stopping")


class TrackCommands:
    """Mixed into :class:`~pantilt_service.core.control.Control`: ``Track``, ``StopTrack``, ``TrackDetection``."""

    async def _track(self, w, cmd: C.Track, who, meta) -> TrackOutcome:
        w.check_lease(None)
        if not w.state().connected:
            raise UnavailableError(f"head {w.id} is not connected ({w.state().error})")
        region = None
        if cmd.source == "pixel":
            moves = w.moves_sent
            region = await clicked_region(self.trackers.camera_feed(w, cmd), w.id, cmd)
            if w.moves_sent != moves:      # a move sent while the frame was read is newer than this track
                raise Superseded(f"head {w.id}: a newer move went out while the clicked region's frame was "
                                 "read; the track did not start")
        arrival = ARRIVAL.get()
        epoch = arrival[1] if arrival is not None and arrival[0] == w.id else w.halt_count
        loop = asyncio.get_running_loop()
        def start():
            self.together.release(w.id, f"replaced by head {w.id}'s own track")
            return self.trackers.start(w, cmd, who, meta.origin, epoch, region)
        # stopping a head's earlier track waits for its thread: off the loop, and off the halts' executor
        t = await loop.run_in_executor(None, start)
        await self._record(who, w.id, "track", {"track": t.id, "source": cmd.source, "marker": cmd.marker,
                                                "pixel": None if cmd.pixel is None else list(cmd.pixel),
                                                "size_px": cmd.size_px if cmd.source == "pixel" else None,
                                                "hold_pixel": None if cmd.hold_pixel is None else list(cmd.hold_pixel),
                                                "lost_after_s": cmd.lost_after_s}, meta)
        return TrackOutcome(t.view())

    async def _stop_track(self, w, cmd: C.StopTrack, who, meta) -> TrackOutcome:
        loop = asyncio.get_running_loop()
        t = await loop.run_in_executor(None, self.trackers.stop, w.id, "stopped")
        await self._record(who, w.id, "track_stop", {"track": t.id}, meta)
        return TrackOutcome(t.view())

    async def _track_detection(self, w, cmd: C.TrackDetection, who, meta) -> TrackOutcome:
        t = self.trackers.get(w.id)
        if not t.alive:
            raise NotFound(f"head {w.id}'s track {t.id} has ended ({t.view()['state']}); start a new one")
        t.detection(cmd)
        return TrackOutcome(t.view())

    def track_view(self, head_id: str) -> dict:
        """The head's current (or last) track, ``GET /heads/{id}/track``."""
        self.service.worker(head_id)
        return self.trackers.get(head_id).view()

    async def markers_seen(self, head_id: str) -> dict:
        """The markers a marker track could follow on this head now, ``GET /heads/{id}/track/markers``."""
        w = self.service.worker(head_id)
        if w.config.camera is None:
            raise NotFound(f"head {head_id} has no camera configured (heads.camera) to see markers in")
        return {"head": head_id, **await markers.markers_seen(self.trackers.feed(head_id), w.config.track_dictionary)}
