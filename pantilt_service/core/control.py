"""The head-control core: :class:`Control`, the one thing every front door calls.

An adapter (REST routes, the jog socket, the CLI, ONVIF, MQTT) parses its
input, authorises the caller with :func:`~pantilt_service.core.commands.required_role`,
builds a command and a :class:`~pantilt_service.core.commands.Meta`, calls
:meth:`Control.execute` and renders the outcome (or maps
:func:`~pantilt_service.core.errors.error_kind` of the refusal). Everything
else is here: degrees to steps, leases, limits, presets, pointing, runs,
deadlines and duplicates, and the audit log.

Halts go on a path of their own (:meth:`Control.halt_now`, a small executor
no client request shares), never behind a thread pool a flood of requests can fill.
Audit records are written by a thread of their own: a committed SQLite write waits
for the disk, which on a busy machine takes tens of milliseconds the event loop (and
a halt arriving meanwhile) must not wait for; a halt's record is written after its answer.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import logging
import threading
import time

from . import commands as C
from . import nominal, targets, track_together, view
from .angles import JOG_MAX_DEG_S, Angles
from .errors import (CommandTimeout, ConfigError, Duplicate, Superseded, TooMany,
                     UnavailableError, Unsupported)
from .outcomes import (AxisValue, DeletedOutcome, HaltOutcome, HeadInfo, MoveOutcome, PresetOutcome, RunOutcome,
                       SpeedOutcome, VelocityOutcome, approach_of)
from .pointing import Pointing
from .refusal_words import limit_in_degrees, schedule_words
from .roles import require_role
from .track_together import TogetherTracks
from .tracking import TrackCommands, Trackers
from .runs import check_result, run_view, start_run
from .worker import ARRIVAL

log = logging.getLogger("pantilt.core")

COMMAND_WAIT_S = 10.0      # how long a caller waits for its command to reach the wire
REQUEST_ID_TTL_S = 600.0   # a request_id is remembered (in the store: through restarts) this long
IMAGE_SIZE_WAIT_S = 3.0    # head_info_async: how long a door waits for the camera's first image


def _av(a: Angles, axis: str, steps) -> AxisValue:
    return AxisValue(steps, a.deg(axis, steps))


class Control(Pointing, TrackCommands):
    """The head-control port over a :class:`Service`; built by the app (``app.state.control``) or the CLI.

    Pointing (``Point``, ``Center``, ``CenterFov``) is in :mod:`pantilt_service.core.pointing`, tracking
    (``Track``, ``StopTrack``, ``TrackDetection``) in :mod:`pantilt_service.core.tracking`. ``feeds``: the heads'
    camera readers (:class:`pantilt_service.camera_feed.CameraFeeds`, built with the core) a track finds its marker in.
    """

    def __init__(self, service, *, feeds=None, safety_threads: int = 2):
        self.service = service
        self.trackers = Trackers(service, feeds)
        self.together = TogetherTracks(self)     # several heads, one target (core/track_together.py)
        # halts, jog-close stops and run cancels only: nothing a client can flood waits here
        self._safety = concurrent.futures.ThreadPoolExecutor(max_workers=safety_threads,
                                                             thread_name_prefix="pantilt-safety")
        # one thread, so records are written (and the audit log read) in the order commands were answered
        self._recorder = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="pantilt-audit")
        # request ids are claimed in the store (a committed write, milliseconds on a busy disk): off the event loop
        self._claims = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="pantilt-once")
        self._sessions: collections.OrderedDict[str, float] = collections.OrderedDict()
        self._lock = threading.Lock()
        self.audit_failures = 0
        self._signs: dict[str, tuple[tuple, dict]] = {}   # head -> (what they were worked out from, signs)
        self._handlers = {
            C.Move: self._move, C.Velocity: self._velocity, C.Halt: self._halt, C.Home: self._home,
            C.SetSpeed: self._speed, C.GotoPreset: self._goto_preset, C.SavePreset: self._save_preset,
            C.DeletePreset: self._delete_preset, C.Point: self._point, C.Center: self._center,
            C.CenterFov: self._center_fov, C.StartRun: self._start_run, C.CancelRun: self._cancel_run,
            C.Track: self._track, C.StopTrack: self._stop_track, C.TrackDetection: self._track_detection,
        }

    def close(self) -> None:
        self.together.close()
        self.trackers.close()
        self._safety.shutdown(wait=False)
        self._claims.shutdown(wait=True)
        self._recorder.shutdown(wait=True)   # the records still to write, before the store closes

    # -- what doors read ---------------------------------------------------------------------------
    def head_ids(self) -> list[str]:
        return list(self.service.workers)

    def angles(self, head_id: str) -> Angles:
        return Angles.of(self.service, head_id)

    def head_view(self, head_id: str) -> dict:
        """The GET /heads/{id} JSON (HeadOut)."""
        svc = self.service
        w = svc.worker(head_id)
        s = w.state()
        a = Angles.of(svc, w.id)
        lim = w.limits
        limits = None
        if lim is not None:
            limits = {"pan_steps": list(lim.pan), "tilt_steps": list(lim.tilt),
                      "pan_deg": [a.deg("pan", v) for v in lim.pan], "tilt_deg": [a.deg("tilt", v) for v in lim.tilt],
                      "resolution_deg": {"pan": a.deg_per_step("pan"), "tilt": a.deg_per_step("tilt")}}
        cal = svc.active_calibration(w.id)
        return {"id": w.id, "name": w.config.name, "protocol": w.config.protocol, "connected": s.connected,
                "move_status": s.move_status, "moving": s.moving, "position_source": s.position_source,
                "error": s.error, "time": s.time, "leased_by": w.leased_by,
                "pan": a.axis("pan", s.pan_steps), "tilt": a.axis("tilt", s.tilt_steps), "limits": limits,
                "calibration": None if cal is None else cal["id"], "degrees_from": a.source,
                "max_speed_deg_s": JOG_MAX_DEG_S, "verification": svc.verifications.latest(w.id),
                "view_signs": self._view_signs(w, a, None if cal is None else cal["id"], s.pan_steps, s.tilt_steps)}

    def view_signs(self, head_id: str) -> dict:
        """``{"pan": +1|-1, "tilt": +1|-1}``: the step directions that turn the head's view right and up
        (``core/view.py``), where it is now; what every door's "right" and "up" mean."""
        w = self.service.worker(head_id)
        s = w.state()
        cal = self.service.active_calibration(w.id)
        return self._view_signs(w, Angles.of(self.service, w.id), None if cal is None else cal["id"],
                                s.pan_steps, s.tilt_steps)

    def _view_signs(self, w, a: Angles, cid, pan_steps, tilt_steps) -> dict:
        sense = nominal.view_sense(w.config)
        # they change only with the model, or over degrees of travel: worked out again per degree moved

        def degree(steps, scale):
            return None if steps is None else steps // (max(1, int(0.0175 / abs(scale))) if scale else 1)
        key = (cid, a.pan_scale, a.tilt_scale, sense,
               degree(pan_steps, a.pan_scale), degree(tilt_steps, a.tilt_scale))
        hit = self._signs.get(w.id)
        if hit is not None and hit[0] == key:
            return hit[1]
        model = self.service.model(w.id) if cid is not None else None
        signs = view.head_view_signs(model, (a.pan_scale, a.tilt_scale), sense, pan_steps, tilt_steps)
        self._signs[w.id] = (key, signs)
        return signs

    def head_info(self, head_id: str) -> HeadInfo:
        """What a door needs to describe the head; never waits on the unit or the camera.

        ``image_size``: the active calibration's, else the camera's last image (the MJPEG feed's,
        a snapshot's); when neither is known yet, one image is read in the background, so a later
        call knows (:meth:`head_info_async` waits for it).
        """
        svc = self.service
        w = svc.worker(head_id)
        a = Angles.of(svc, w.id)
        lim = w.limits
        cal = svc.active_calibration(w.id)
        size = None
        if cal is not None:
            try:
                size = tuple(int(v) for v in cal["result"]["image_size"])
            except (KeyError, TypeError, ValueError):
                size = None
        if size is None:
            size = w.camera.image_size
            if size is None:
                w.camera.probe()
        return HeadInfo(
            id=w.id, name=w.config.name, protocol=w.config.protocol,
            pan_limits_steps=None if lim is None else tuple(lim.pan),
            tilt_limits_steps=None if lim is None else tuple(lim.tilt),
            pan_limits_deg=None if lim is None else tuple(a.deg("pan", v) for v in lim.pan),
            tilt_limits_deg=None if lim is None else tuple(a.deg("tilt", v) for v in lim.tilt),
            pan_deg_per_step=a.deg_per_step("pan"), tilt_deg_per_step=a.deg_per_step("tilt"),
            max_speed_deg_s=JOG_MAX_DEG_S, degrees_from=a.source, image_size=size,
            calibration=None if cal is None else cal["id"], fov_deg=w.config.fov_deg)

    async def head_info_async(self, head_id: str, wait_s: float = IMAGE_SIZE_WAIT_S) -> HeadInfo:
        """``head_info``, having waited up to ``wait_s`` for the camera's first image when its size is unknown."""
        info = self.head_info(head_id)
        if info.image_size is None:
            fut = self.service.worker(head_id).camera.probe()
            if fut is not None:
                try:
                    size = await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(fut)), wait_s)
                except asyncio.TimeoutError:
                    size = None
                if size is not None:
                    info = dataclasses.replace(info, image_size=tuple(size))
        return info

    async def audit_log(self, head: str | None = None, limit: int = 100) -> list[dict]:
        """The audit log, newest first, read after every record of a command answered so far."""
        return await asyncio.wrap_future(self._recorder.submit(self.service.store.audit_log, head, limit))

    def presets(self, head_id: str) -> list[PresetOutcome]:
        w = self.service.worker(head_id)
        a = Angles.of(self.service, w.id)
        return [self._preset_outcome(a, p) for p in self.service.store.list_presets(w.id)]

    def subscribe(self, after: int | None = None, last: int = 0):
        """An event subscription (see ``EventBus.subscribe``); from inside the event loop."""
        return self.service.bus.subscribe(after=after, last=last)

    def listen(self, fn) -> None:
        """Call ``fn(event)`` for every event, from the publishing thread (keep it quick)."""
        self.service.bus.listen(fn)

    # -- commands ------------------------------------------------------------------------------------
    async def execute(self, head_id: str, command, who, meta: C.Meta = C.Meta()):
        """Run ``command`` on ``head_id`` for ``who`` (a Principal); its outcome, or a refusal raised.

        ``head_id`` may be None for ``CancelRun`` (the run names its head) and for the multi-head commands
        ``Triangulate`` and ``Look`` (:mod:`.targets`).
        """
        if head_id is None and isinstance(command, C.TOGETHER):
            return await track_together.execute(self, command, who, meta)
        if head_id is None and isinstance(command, C.MULTI_HEAD):
            return await targets.execute(self, command, who, meta)
        if head_id is None and isinstance(command, C.CancelRun):
            head_id = self.service.store.get_run(command.run_id)["head"]
        w = self.service.worker(head_id)
        handler = self._handlers.get(type(command))
        if handler is None:
            C.required_role(command)   # names what it got
        self.authorise(who, command)
        # a halt that lands while this command is still being admitted or worked out (a solve, a lookup), or
        # since it reached a door that queued it, cancels it
        arrival = (w.id, w.halt_count if meta.halt_count is None else meta.halt_count)
        self._check_arrival(w.id, meta)
        if meta.request_id is not None and not isinstance(command, C.Halt):
            await asyncio.get_running_loop().run_in_executor(self._claims, self._claim_request, w.id, meta)
        token = ARRIVAL.set(arrival)
        try:
            return await handler(w, command, who, meta)
        finally:
            ARRIVAL.reset(token)

    def execute_sync(self, head_id: str, command, who, meta: C.Meta = C.Meta(), timeout: float = COMMAND_WAIT_S):
        """``execute`` from a thread that runs no event loop (the CLI, an MQTT client's thread)."""
        try:
            asyncio.get_running_loop()
        except RuntimeError:
            pass
        else:
            raise RuntimeError("execute_sync called from an event loop's thread: await execute() instead")

        async def bounded():
            try:
                return await asyncio.wait_for(self.execute(head_id, command, who, meta), timeout)
            except asyncio.TimeoutError:
                raise CommandTimeout(f"head {head_id}: the command did not finish within {timeout:.0f} s") from None
        return asyncio.run(bounded())

    def halt_count(self, head_id: str) -> int:
        """How many halts the head has had: a door that queues commands puts it in their ``Meta.halt_count``."""
        return self.service.worker(head_id).halt_count

    def halt_now(self, head_id: str, who, reason: str = "halt", meta: C.Meta | None = None) -> HaltOutcome:
        """Stop now, synchronously: pending moves are dropped and the halt goes ahead of anything on the port."""
        w = self.service.worker(head_id)
        if who is not None:
            self.authorise(who, C.Halt(reason))
        w.halt(reason)
        self._audit(who, w.id, "halt", None, meta or C.Meta())
        return HaltOutcome(True)

    async def halt_now_async(self, head_id: str, who, reason: str = "halt", meta: C.Meta | None = None) -> HaltOutcome:
        """``halt_now`` from an event loop: the halt on the safety path, answered once it went out; its
        record follows (``audit_log`` waits for it), so neither the loop nor the answer waits for the disk."""
        w = self.service.worker(head_id)
        if who is not None:
            self.authorise(who, C.Halt(reason))
        await asyncio.get_running_loop().run_in_executor(self._safety, w.halt, reason)
        await self._record(who, w.id, "halt", None, meta or C.Meta(), wait=False)
        return HaltOutcome(True)

    def stop_if_newest(self, head_id: str, move_seq: int | None, reason: str) -> bool:
        """Stop a client's own continuous move (its socket closed, its session gone) while it is the newest."""
        return self.service.worker(head_id).halt_if_newest(move_seq, reason)

    async def stop_if_newest_async(self, head_id: str, move_seq: int | None, reason: str) -> bool:
        """``stop_if_newest`` on the safety path, awaited from the event loop."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._safety, self.stop_if_newest, head_id, move_seq, reason)

    # -- rules every command passes ------------------------------------------------------------------
    def authorise(self, who, command) -> None:
        """Forbidden unless ``who`` holds the role the core requires for ``command`` (``required_role``)."""
        require_role(who, C.required_role(command))

    def _admit(self, head_id: str, meta: C.Meta) -> None:
        """Expired, duplicated and halted-since-arrival commands are refused here, before anything is queued.

        Called from a thread without an event loop (the duplicate check waits for a committed write);
        ``execute`` does the same in two steps, the write off its loop. A halt is never refused as a
        duplicate there: halting twice is harmless, and a halt waits for no disk.
        """
        self._check_arrival(head_id, meta)
        self._claim_request(head_id, meta)

    def _check_arrival(self, head_id: str, meta: C.Meta) -> None:
        if meta.halt_count is not None and meta.halt_count != self.service.worker(head_id).halt_count:
            raise Superseded(f"head {head_id} was halted after this command arrived and before it was executed; "
                             "nothing was done")
        targets.check_expiry(meta)

    def _claim_request(self, head_id: str, meta: C.Meta) -> None:
        """A request_id is done once per head within REQUEST_ID_TTL_S, through restarts (``Store.claim_once``)."""
        if meta.request_id is None:
            return
        now = time.time()
        if not self.service.store.claim_once(f"request:{head_id}", meta.request_id, now + REQUEST_ID_TTL_S, now=now):
            raise Duplicate(f"request {meta.request_id!r} was already received for head {head_id}; "
                            "it is not done twice")

    def _audit(self, who, head: str | None, action: str, detail: dict | None, meta: C.Meta) -> None:
        """Record a command and wait for it, from a thread without an event loop to keep free."""
        row = self._audit_row(who, head, action, detail, meta)
        if row is not None:
            self._submit_audit(row).result()

    async def _record(self, who, head: str | None, action: str, detail: dict | None, meta: C.Meta, *,
                      wait: bool = True) -> None:
        """Record a command from the event loop: written on the audit thread, awaited unless ``wait=False``."""
        row = self._audit_row(who, head, action, detail, meta)
        if row is not None:
            fut = self._submit_audit(row)
            if wait:
                await asyncio.wrap_future(fut)

    def _audit_row(self, who, head, action, detail, meta) -> tuple | None:
        """What to write, or None: a session (a jog socket's stream of moves) is recorded once."""
        if meta.session is not None:
            with self._lock:
                if meta.session in self._sessions:
                    return None
                self._sessions[meta.session] = time.time()
                while len(self._sessions) > 1000:
                    self._sessions.popitem(last=False)
        detail = dict(detail or {})
        detail["origin"] = meta.origin
        if meta.request_id is not None:
            detail["request_id"] = meta.request_id
        return getattr(who, "name", None) or "service", head, action, detail

    def _submit_audit(self, row: tuple) -> concurrent.futures.Future:
        try:
            return self._recorder.submit(self._write_audit, *row)
        except RuntimeError:   # closed (the service is stopping): written here, or counted as lost
            done: concurrent.futures.Future = concurrent.futures.Future()
            self._write_audit(*row)
            done.set_result(None)
            return done

    def _write_audit(self, name: str, head: str | None, action: str, detail: dict) -> None:
        """A failing write is logged and counted, never the failure of the command it records."""
        try:
            self.service.store.audit(name, head, action, detail)
        except Exception:
            self.audit_failures += 1
            metrics = getattr(self.service, "metrics", None)
            counter = getattr(metrics, "audit_failures", None)
            if counter is not None:
                counter.inc()
            log.exception("audit record of %s on %s could not be written", action, head)

    async def _store_write(self, fn, *args):
        """A committed store write from the event loop, on the audit thread (in order with the records)."""
        try:
            fut = self._recorder.submit(fn, *args)
        except RuntimeError:   # closed (the service is stopping)
            return fn(*args)
        return await asyncio.wrap_future(fut)

    async def _sent(self, fut, timeout: float = COMMAND_WAIT_S):
        """Wait (without blocking the loop) until the worker has put the command on the wire."""
        try:
            return await asyncio.wait_for(asyncio.wrap_future(fut), timeout)
        except asyncio.TimeoutError:
            raise CommandTimeout(f"the command was not sent within {timeout:.0f} s") from None

    # -- moves ---------------------------------------------------------------------------------------
    async def _speed_first(self, w, a: Angles, speed: C.SetSpeed | None) -> SpeedOutcome | None:
        """Set a move's speed through the queue before the move is queued (None: the command gave none).

        A unit that can't set the speed of position moves (Pelco-D) is no refusal: the outcome says
        so and the move goes at the unit's own speed. Any other refusal (a speed outside the unit's
        bounds, the unit gone) refuses the command, before anything moves. A halt while the speed
        was being set cancels the move (``Superseded``), as it would have had both been queued.
        """
        if speed is None:
            return None
        halts = w.halt_count
        p = None if speed.pan_deg_s is None else round(a.speed_steps_per_s("pan", speed.pan_deg_s), 3)
        t = None if speed.tilt_deg_s is None else round(a.speed_steps_per_s("tilt", speed.tilt_deg_s), 3)
        try:
            await self._sent(w.submit("speed", p, t))
            out = SpeedOutcome(True, p, t)
        except Unsupported as e:
            out = SpeedOutcome(False, None, None, note=f"{e}; the move goes at the unit's own speed")
        if w.halt_count != halts:
            raise Superseded("cancelled by a halt while its speed was being set")
        return out

    async def _send_move(self, w, a: Angles, who, meta, pan, tilt, *, relative=False, action="move",
                         detail=None, speed: C.SetSpeed | None = None) -> MoveOutcome:
        detail = dict(detail or {})
        if speed is not None:
            detail["speed_deg_s"] = [speed.pan_deg_s, speed.tilt_deg_s]
        try:
            sp = await self._speed_first(w, a, speed)
            # an absolute move finishes from below (the head's approach_steps); a relative one is a nudge
            res = await self._sent(w.submit("move_by" if relative else "approach_to", pan, tilt))
        except Superseded:
            await self._record(who, w.id, action, {**detail, "superseded": True}, meta)
            return MoveOutcome(True, True, _av(a, "pan", pan), _av(a, "tilt", tilt))
        if sp is not None and not sp.accepted:
            detail["speed_applied"] = False
        await self._record(who, w.id, action, {**detail, **res}, meta)
        return MoveOutcome(True, False, _av(a, "pan", res["pan_steps"]), _av(a, "tilt", res["tilt_steps"]), sp,
                           approach=approach_of(res, a))

    @staticmethod
    def _axis_detail(pan, tilt) -> dict:
        d = {}
        for axis, ax in (("pan", pan), ("tilt", tilt)):
            if ax is not None and ax.deg is not None:
                d[f"{axis}_deg"] = ax.deg
        for axis, ax in (("pan", pan), ("tilt", tilt)):
            if ax is not None and ax.steps is not None:
                d[f"{axis}_steps"] = ax.steps
        return d

    async def _move(self, w, cmd: C.Move, who, meta) -> MoveOutcome:
        w.check_lease(None)
        a = Angles.of(self.service, w.id)
        target = []
        for axis, ax in (("pan", cmd.pan), ("tilt", cmd.tilt)):
            if ax is None:
                target.append(0 if cmd.relative else None)
            elif ax.steps is not None:
                target.append(ax.steps)
            else:
                target.append(a.dsteps(axis, ax.deg) if cmd.relative else a.steps(axis, ax.deg))
        if not cmd.relative:
            limit_in_degrees(w.limits, a, (("pan", cmd.pan, target[0]), ("tilt", cmd.tilt, target[1])))
        detail = {**self._axis_detail(cmd.pan, cmd.tilt), "relative": cmd.relative}
        return await self._send_move(w, a, who, meta, target[0], target[1], relative=cmd.relative, detail=detail,
                                     speed=cmd.speed)

    async def _home(self, w, cmd: C.Home, who, meta) -> MoveOutcome:
        w.check_lease(None)
        return await self._send_move(w, Angles.of(self.service, w.id), who, meta, 0, 0, action="home",
                                     speed=cmd.speed)

    async def _goto_preset(self, w, cmd: C.GotoPreset, who, meta) -> MoveOutcome:
        p = self.service.store.get_preset(w.id, cmd.name)
        w.check_lease(None)
        return await self._send_move(w, Angles.of(self.service, w.id), who, meta, p["pan_steps"], p["tilt_steps"],
                                     action="preset_goto", detail={"name": cmd.name}, speed=cmd.speed)

    async def _velocity(self, w, cmd: C.Velocity, who, meta) -> VelocityOutcome:
        w.check_lease(None)
        a = Angles.of(self.service, w.id)
        # signed through the active calibration: positive degrees per second turn towards positive degrees
        p = round(a.steps_per_s("pan", cmd.pan_deg_s), 3)
        t = round(a.steps_per_s("tilt", cmd.tilt_deg_s), 3)
        seq = None
        try:
            res = await self._sent(w.submit("velocity", p, t, cmd.timeout_s))
            seq = res.get("move_seq")
        except Superseded:
            res = {"stopped": False}
        await self._record(who, w.id, "velocity", {"pan_deg_s": cmd.pan_deg_s, "tilt_deg_s": cmd.tilt_deg_s,
                                                   "timeout_s": cmd.timeout_s}, meta)
        return VelocityOutcome(True, res["stopped"], p, t, cmd.timeout_s, seq)

    async def _halt(self, w, cmd: C.Halt, who, meta) -> HaltOutcome:
        await asyncio.get_running_loop().run_in_executor(self._safety, w.halt, cmd.reason)
        # the head has been told to stop: that is the answer, and its record follows (audit_log waits for it)
        await self._record(who, w.id, "halt", None, meta, wait=False)
        return HaltOutcome(True)

    async def _speed(self, w, cmd: C.SetSpeed, who, meta) -> SpeedOutcome:
        w.check_lease(None)
        a = Angles.of(self.service, w.id)
        p = None if cmd.pan_deg_s is None else round(a.speed_steps_per_s("pan", cmd.pan_deg_s), 3)
        t = None if cmd.tilt_deg_s is None else round(a.speed_steps_per_s("tilt", cmd.tilt_deg_s), 3)
        await self._sent(w.submit("speed", p, t))
        await self._record(who, w.id, "speed", {k: v for k, v in (("pan_deg_s", cmd.pan_deg_s),
                                                                   ("tilt_deg_s", cmd.tilt_deg_s)) if v is not None},
                           meta)
        return SpeedOutcome(True, p, t)

    # -- presets -------------------------------------------------------------------------------------
    @staticmethod
    def _preset_outcome(a: Angles, p: dict) -> PresetOutcome:
        return PresetOutcome(p["name"], _av(a, "pan", p["pan_steps"]), _av(a, "tilt", p["tilt_steps"]), p["created"])

    async def _save_preset(self, w, cmd: C.SavePreset, who, meta) -> PresetOutcome:
        a = Angles.of(self.service, w.id)
        s = w.state()
        values = {}
        for axis, ax in (("pan", cmd.pan), ("tilt", cmd.tilt)):
            steps = None
            if ax is not None:
                steps = ax.steps if ax.steps is not None else a.steps(axis, ax.deg)
            if steps is None:
                steps = getattr(s, f"{axis}_steps")
                if steps is None or not s.position_known:
                    raise UnavailableError(f"head {w.id}'s {axis} position is unknown; give {axis}_steps or "
                                           f"{axis}_deg")
            values[axis] = steps
        limit_in_degrees(w.limits, a, (("pan", cmd.pan, values["pan"]), ("tilt", cmd.tilt, values["tilt"])))
        w.check_target(values["pan"], values["tilt"])   # a preset one can never go to is refused now
        p = await self._store_write(self._save_capped, w.id, cmd.name, values["pan"], values["tilt"])
        await self._record(who, w.id, "preset_save", {"name": cmd.name, **values}, meta)
        return self._preset_outcome(a, p)

    def _save_capped(self, head_id: str, name: str, pan: int, tilt: int) -> dict:
        """Save a preset unless it would be one more than a head keeps (on the store's thread: the count and
        the write in order with other saves)."""
        names = {p["name"] for p in self.service.store.list_presets(head_id)}
        if name not in names and len(names) >= C.MAX_PRESETS:
            raise TooMany(f"head {head_id} has {len(names)} presets, as many as it keeps; delete one first "
                          "(saving under an existing name replaces that one)")
        return self.service.store.save_preset(head_id, name, pan, tilt)

    async def _delete_preset(self, w, cmd: C.DeletePreset, who, meta) -> DeletedOutcome:
        await self._store_write(self.service.store.delete_preset, w.id, cmd.name)
        await self._record(who, w.id, "preset_delete", {"name": cmd.name}, meta)
        return DeletedOutcome(cmd.name)

    # -- runs ----------------------------------------------------------------------------------------
    async def _start_run(self, w, cmd: C.StartRun, who, meta) -> RunOutcome:
        loop = asyncio.get_running_loop()
        name = getattr(who, "name", None) or "service"
        # a snapshot (the kept intrinsics' image size) and the store: not on the event loop
        rid = await loop.run_in_executor(None, start_run, self.service, w.id, cmd, name)
        params = self.service.store.get_run(rid)["params"]
        await self._record(who, w.id, cmd.kind, {"run": rid, **params}, meta)
        out = run_view(self.service, rid)
        if out["state"] == "queued":
            out["state"] = "running"
        return RunOutcome(rid, out["state"], out)

    async def _cancel_run(self, w, cmd: C.CancelRun, who, meta) -> RunOutcome:
        loop = asyncio.get_running_loop()
        run = await loop.run_in_executor(self._safety, self.service.cancel_run, cmd.run_id)
        await self._record(who, run["head"], "cancel", {"run": cmd.run_id}, meta)
        out = run_view(self.service, cmd.run_id)
        return RunOutcome(cmd.run_id, out["state"], out)

    def run_view(self, rid: str) -> dict:
        return run_view(self.service, rid)

    # -- schedules and verifications (core/scheduler.py, core/runs/verify.py) ---------------------
    def schedules(self, head_id: str) -> list[dict]:
        """The head's schedules with their status (``GET /heads/{id}/schedules``)."""
        return self.service.scheduler.view(self.service.worker(head_id).id)

    def put_schedules(self, head_id: str, items, who, meta: C.Meta = C.Meta()) -> list[dict]:
        """Replace the head's schedules (admin; stored, so they survive a restart); ConfigError naming the key."""
        w = self.service.worker(head_id)
        self._need(who, "admin")
        try:
            out = self.service.scheduler.put(w.id, items, getattr(who, "name", None))
        except ConfigError as e:   # "schedules[1].every ..." is where the parser looked; people count from 1
            raise ConfigError(schedule_words(str(e)), e.key) from None
        self._audit(who, w.id, "schedules", {"count": len(out)}, meta)
        return out

    def run_schedule(self, head_id: str, index: int, who, meta: C.Meta = C.Meta()) -> dict:
        """Start schedule ``index`` now (admin): without its quiet wait, never over a run going (BusyError)."""
        w = self.service.worker(head_id)
        self._need(who, "admin")
        self._admit(w.id, meta)
        out = self.service.scheduler.run_now(w.id, index, getattr(who, "name", None) or "service")
        self._audit(who, w.id, "schedule_run", {"schedule": index, "run": out["run"]}, meta)
        return {**out, "run_view": run_view(self.service, out["run"])}

    # -- the active calibration -----------------------------------------------------------------------
    def activate_calibration(self, head_id: str, cid: str, who, meta: C.Meta = C.Meta()) -> dict:
        """Make the stored calibration ``cid`` the head's active one (admin); its row."""
        w = self.service.worker(head_id)
        self._need(who, "admin")
        row = self.service.activate(w.id, cid)
        self._audit(who, w.id, "activate", {"calibration": row["id"]}, meta)
        return row

    def upload_calibration(self, head_id: str, result: dict, who, meta: C.Meta = C.Meta(), *, activate: bool = True,
                           source: str = "upload") -> dict:
        """Store a section 4 result (admin), active unless ``activate`` is False (the CLI keeping a file's
        intrinsics for a run); refused (ConfigError naming the field) unless plausible, this head's, and
        usable as a model; nothing is stored when refused. Its stored row. Every door that brings a
        calibration from outside (REST's PUT, the CLI's files) comes through here."""
        w = self.service.worker(head_id)
        self._need(who, "admin")
        check_result(result)
        if result.get("head") not in (None, "", w.id):   # another head's model would point this one wrong
            raise ConfigError(f"this calibration is for head {result['head']!r}, not {w.id!r} "
                              "(its 'head' field); calibrate this head, or correct the field", "head")
        try:
            from calibration.result import model_from_result
            model_from_result(result)
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise ConfigError(f"the calibration can't be used: {e}", "calibration") from None
        cid = self.service.store_calibration(w.id, result, source=source, activate=activate)
        self._audit(who, w.id, "activate" if activate else "calibration_stored", {"calibration": cid, "uploaded": True,
                                                                                  "source": source}, meta)
        return self.service.store.get_calibration(cid)

    def verifications(self, head_id: str, limit: int = 200) -> list[dict]:
        """The head's verifications, newest first: run, time, calibration, verdict, median_px, drift, ..."""
        w = self.service.worker(head_id)
        out = []
        for row in self.service.store.list_verifications(w.id, limit=limit, with_result=True):
            r = row.pop("result")
            pe = r.get("pointing_error_px") or {}
            bf = r.get("board_free") if isinstance(r.get("board_free"), dict) else None
            out.append({**row, "max_px": pe.get("max"), "drift_px": r.get("drift_px"), "drift": r.get("drift"),
                        "method": r.get("method"), "message": r.get("message"),
                        "board_free": None if bf is None else {k: bf.get(k) for k in ("verdict", "change",
                                                                                        "baseline_taken")}})
        return out

    @staticmethod
    def _need(who, role: str) -> None:
        require_role(who, role)

