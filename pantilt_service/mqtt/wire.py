"""What travels on the command topics: a payload to a core command and its Meta, an outcome to a reply.

A command's payload is the REST body of its verb, checked by the same pydantic models as REST
(``pantilt_service.schemas``), plus ``"request_id"`` and ``"expires_at"`` (Unix seconds). MQTT 5
correlation data stands in for a missing request_id, and a message expiry interval becomes an
``expires_at`` counted from when the message arrived. With an expiry interval an ``expires_at`` in
the payload is ignored: the interval needs no clock shared between hosts (the broker counts it
down while it holds the message and drops the message when it runs out), while an absolute time
from a host whose clock runs ahead would refuse every command. The core, not this module,
refuses the expired and the duplicated.

A reply is ``{"request_id", "status", "body"}``: status as REST's HTTP status for the same thing
(202 for an accepted move, 422 for a limit, 409 for a duplicate or an expired command ...), body
the REST answer or the error (``{"detail", "error"}``). Kinds map to statuses
in the one error table
(``pantilt_service.edge.error_table``), and only there.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..core import commands as C
from ..core.errors import ConfigError
from ..edge.error_table import error_body as refusal_body
from ..edge.error_table import wire
from ..edge.validation import validation_body
from ..schemas import CenterIn, MoveIn, PointIn, PresetIn, SpeedIn, StrictIn, VelocityIn

MAX_PAYLOAD = 64 * 1024          # a command is a few hundred bytes
MAX_PACKET = 256 * 1024          # what a service takes from the broker at all (its presets list is the largest)
MAX_REQUEST_ID = 128


class PresetName(StrictIn):
    """``cmd/preset`` going to (default) or deleting a stored preset: its name, whatever it is stored under
    (the core's rule for names is for saving new ones)."""
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1)


class PresetGoto(PresetName):
    """``cmd/preset`` going to a preset: its name, and optionally the speed to go at (as ``cmd/move``'s)."""
    speed: SpeedIn | None = None


class Empty(BaseModel):
    model_config = ConfigDict(extra="forbid")


@dataclass(frozen=True)
class Parsed:
    command: object          # a core command
    meta: C.Meta
    request_id: str | None


class Refused(Exception):
    """A command payload refused before the core saw it; ``reply`` is its reply body."""

    def __init__(self, kind: str, detail: str, request_id: str | None = None, **extra):
        super().__init__(detail)
        self.kind, self.request_id = kind, request_id
        self.body = {"detail": detail, "error": kind, **extra}


def _validate(model: type[BaseModel], body: dict, rid):
    try:
        return model.model_validate(body)
    except ValidationError as e:
        b = validation_body(e.errors(), fallback="invalid command")
        raise Refused("validation", b["detail"], rid, **{k: v for k, v in b.items() if k not in ("detail", "error")}) \
            from None


def validated(model: type[BaseModel], body: dict, rid=None):
    """``body`` checked by ``model`` (a REST body's), else :class:`Refused` naming each field that is wrong."""
    return _validate(model, body, rid)


def command_for(verb: str, body: dict, rid=None):
    """The core command of ``verb`` with REST body ``body`` (request_id and expires_at removed)."""
    if verb == "move":
        return _validate(MoveIn, body, rid).command()
    if verb == "velocity":
        b = _validate(VelocityIn, body, rid)
        return C.Velocity(b.pan_deg_s, b.tilt_deg_s, b.timeout_s)
    if verb == "home":
        _validate(Empty, body, rid)
        return C.Home()
    if verb == "halt":
        return C.Halt("mqtt")   # whatever else the body holds: a halt always halts
    if verb == "point":
        b = _validate(PointIn, body, rid)
        return C.Point(tuple(b.world), None if b.pixel is None else tuple(b.pixel), move=b.move)
    if verb == "center":
        b = _validate(CenterIn, body, rid)
        return C.Center(tuple(b.pixel), b.depth, move=b.move)
    if verb == "track":      # spec section 12: the REST bodies, an "action" for the other two routes
        from ..track_schemas import DetectionIn, TrackIn
        return _track_action(body, rid, TrackIn, C.StopTrack, DetectionIn)
    if verb == "preset":
        body = dict(body)
        action = body.pop("action", "goto")
        if action == "goto":
            b = _validate(PresetGoto, body, rid)
            return C.GotoPreset(b.name, speed=None if b.speed is None else b.speed.command())
        if action == "delete":
            return C.DeletePreset(_validate(PresetName, body, rid).name)
        if action == "save":
            return _validate(PresetIn, body, rid).command()
        raise Refused("validation", f"action must be 'goto' (the default), 'save' or 'delete', not {action!r}", rid)
    from .topics import VERBS
    raise Refused("unknown_verb", f"no command {verb!r}; the verbs are {', '.join(VERBS)}", rid)


def together_command(verb: str, body: dict, rid=None):
    """``<prefix>/<site>/_targets/cmd/track``: several heads of the site follow one target (spec section 12), the
    body of ``POST /targets/track``; ``"action": "stop"`` its DELETE, ``"detection"`` its detections."""
    from ..track_schemas import TogetherDetectionIn, TrackTogetherIn
    if verb != "track":
        raise Refused("unknown_verb", f"no command {verb!r} for several heads here; the verb is track", rid)
    return _track_action(body, rid, TrackTogetherIn, C.StopTrackTogether, TogetherDetectionIn)


def _track_action(body: dict, rid, start_body, stop, detection_body):
    """A track verb's command: its ``"action"`` ('start', the default: the POST's body; 'stop': the
    DELETE; 'detection': a detection's body), for one head's track and for several heads' alike."""
    body = dict(body)
    action = body.pop("action", "start")
    if action == "start":
        return _validate(start_body, body, rid).command()
    if action == "stop":
        _validate(Empty, body, rid)
        return stop()
    if action == "detection":
        return _validate(detection_body, body, rid).command()
    raise Refused("validation", f"action must be 'start' (the default), 'stop' or 'detection', not {action!r}", rid)


def parse(verb: str, payload: bytes, *, correlation: bytes | None = None, expiry_interval: float | None = None,
          received_at: float | None = None, build=None) -> Parsed:
    """A command message to its core command and Meta; :class:`Refused` with the reply body when it is bad.

    ``build(verb, body, request_id)``: the core command of a body (default :func:`command_for`, a head's verbs)."""
    rid = _correlation_id(correlation)
    if len(payload) > MAX_PAYLOAD:
        raise Refused("too_large", f"a command payload is at most {MAX_PAYLOAD} bytes, not {len(payload)}", rid)
    body: object = {}
    if payload.strip():
        try:
            body = json.loads(payload)
        except RecursionError:
            raise Refused("invalid_json", "the payload can't be parsed as JSON: it is nested too deeply", rid) \
                from None
        except UnicodeDecodeError as e:
            raise Refused("invalid_json", f"the payload is not UTF-8 text (byte {e.start})", rid) from None
        except ValueError as e:
            raise Refused("invalid_json", f"the payload can't be parsed as JSON: {str(e)[:200]}", rid) from None
    if not isinstance(body, dict):
        raise Refused("validation", f"the payload must be a JSON object (the REST body), not {type(body).__name__}",
                      rid)
    body = dict(body)
    if "request_id" in body:
        rid = _request_id(body.pop("request_id"), rid)
    expires_at = None
    if "expires_at" in body:
        expires_at = body.pop("expires_at")
        if isinstance(expires_at, bool) or not isinstance(expires_at, (int, float)) or not math.isfinite(expires_at):
            raise Refused("validation", f"expires_at must be Unix seconds (a finite number), not {expires_at!r}", rid)
        expires_at = float(expires_at)
    if expiry_interval is not None:
        # the broker counts the interval down while it holds the message: what is left runs from its arrival
        expires_at = (received_at if received_at is not None else time.time()) + float(expiry_interval)
    try:
        command = (build or command_for)(verb, body, rid)
    except ConfigError as e:   # a command's own shape check (the core's dataclasses)
        raise Refused("validation", str(e), rid) from None
    return Parsed(command, C.Meta(request_id=rid, expires_at=expires_at, origin="mqtt"), rid)


def request_id_of(payload: bytes, correlation: bytes | None = None) -> str | None:
    """The request_id of a command refused before it is parsed (best effort: None when there is none)."""
    rid = _correlation_id(correlation)
    if len(payload) <= MAX_PAYLOAD:
        try:
            body = json.loads(payload)
            if isinstance(body, dict) and "request_id" in body:
                rid = _request_id(body["request_id"], rid)
        except (ValueError, RecursionError, Refused):
            pass
    return rid


def _request_id(v, fallback):
    if isinstance(v, bool) or not isinstance(v, (str, int)) or (isinstance(v, str) and not v) \
            or len(str(v)) > MAX_REQUEST_ID:
        raise Refused("validation", f"request_id must be a string or an integer of 1-{MAX_REQUEST_ID} characters, "
                                    f"not {str(v)[:40]!r}", fallback)
    return str(v)


def _correlation_id(data: bytes | None) -> str | None:
    if not data:
        return None
    try:
        text = data.decode()
    except UnicodeDecodeError:
        text = "hex:" + data.hex()
    return text[:MAX_REQUEST_ID]


# -- replies -----------------------------------------------------------------------------------

def status_of(kind: str) -> int:
    return wire(kind).mqtt


def refusal(kind: str, detail: str) -> tuple[int, dict]:
    """A refusal the adapter makes itself (no such head, stopping, a full lane): the table's status."""
    return status_of(kind), {"detail": detail, "error": kind}


def ok_status(command) -> int:
    if isinstance(command, C.Halt):
        return 200
    if isinstance(command, C.SavePreset):
        return 201
    if isinstance(command, (C.DeletePreset, C.StopTrack, C.StopTrackTogether)):
        return 200
    return 202


def reply(request_id: str | None, status: int, body) -> bytes:
    return json.dumps({"request_id": request_id, "status": status, "body": body}, separators=(",", ":"),
                      allow_nan=False, default=str).encode()


def error_body(e: BaseException) -> tuple[int, dict]:
    """A core refusal (or a bug) as a reply's status and body, as REST would answer it."""
    kind, body = refusal_body(e)
    return status_of(kind), body
