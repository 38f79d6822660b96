"""The PTZ service (``/onvif/ptz_service``): one PTZ node and configuration per head, token = head id.

Each operation parses its request into one core command and renders the outcome: moves, presets,
home and continuous moves go through ``control.execute`` (which checks leases, limits, the
dead-man and duplicates); Stop is ``control.halt_now_async``, on the safety path. See ``spaces.py`` for
how the ONVIF spaces map onto a head. A ``Speed`` (GenericSpeedSpace 0..1 of the head's top speed)
becomes the command's ``speed``, which the core sets before the move; a unit that can't set one
(Pelco-D) moves anyway and the response's ``pt:Speed`` header says so. FOV-space RelativeMoves are
the core's ``CenterFov``, calibrated or not (the core decides, and the ``pt:Pointing`` header says).
"""

from __future__ import annotations

from datetime import datetime, timezone

from ..core.commands import (DEADMAN_RANGE_S, MAX_PRESETS, Axis, CenterFov, DeletePreset, GotoPreset, Halt, Home,
                             Move, SavePreset, SetSpeed, Velocity, required_role)
from ..core.errors import ConfigError
from . import spaces as S
from .faults import SoapFault, fault_for
from .soap import NS, el, format_duration, parse_bool, parse_duration, parse_float, q, text_of

DEFAULT_TIMEOUT_S = 5.0       # a ContinuousMove without Timeout stops after this (DefaultPTZTimeout)
TIMEOUT_RANGE_S = DEADMAN_RANGE_S  # the core's dead-man range, advertised as PTZTimeout


def _range(tag: str, lo, hi):
    return el(tag, el("tt:Min", text=float(lo)), el("tt:Max", text=float(hi)))


def _space2d(tag: str, uri: str, xr, yr):
    return el(tag, el("tt:URI", text=uri), _range("tt:XRange", *xr), _range("tt:YRange", *yr))


def _deg_span(lim):
    if lim is None or lim[0] is None or lim[1] is None:
        return None
    return lim[1] - lim[0]


def spaces(call, head: str, tag: str):
    """The head's coordinate spaces with their ranges (node's SupportedPTZSpaces, options' Spaces)."""
    info = call.control.head_info(head)
    g = (-1.0, 1.0)
    out = el(tag)
    out.append(_space2d("tt:AbsolutePanTiltPositionSpace", S.POSITION_GENERIC, g, g))
    if info.pan_limits_deg and None not in info.pan_limits_deg and info.tilt_limits_deg \
            and None not in info.tilt_limits_deg:
        out.append(_space2d("tt:AbsolutePanTiltPositionSpace", S.POSITION_DEGREES,
                            sorted(info.pan_limits_deg), sorted(info.tilt_limits_deg)))
    out.append(_space2d("tt:RelativePanTiltTranslationSpace", S.TRANSLATION_GENERIC, g, g))
    pspan, tspan = _deg_span(info.pan_limits_deg), _deg_span(info.tilt_limits_deg)
    if pspan is not None and tspan is not None:
        out.append(_space2d("tt:RelativePanTiltTranslationSpace", S.TRANSLATION_DEGREES,
                            (-abs(pspan), abs(pspan)), (-abs(tspan), abs(tspan))))
    out.append(_space2d("tt:RelativePanTiltTranslationSpace", S.TRANSLATION_FOV, g, g))
    out.append(_space2d("tt:ContinuousPanTiltVelocitySpace", S.VELOCITY_GENERIC, g, g))
    v = info.max_speed_deg_s
    out.append(_space2d("tt:ContinuousPanTiltVelocitySpace", S.VELOCITY_DEGREES, (-v, v), (-v, v)))
    out.append(el("tt:PanTiltSpeedSpace", el("tt:URI", text=S.SPEED_GENERIC), _range("tt:XRange", 0, 1)))
    return out


def configuration(call, head: str, tag: str = "tt:PTZConfiguration"):
    name = call.control.head_info(head).name or head
    return el(tag, el("tt:Name", text=name), el("tt:UseCount", text=1), el("tt:NodeToken", text=head),
              el("tt:DefaultAbsolutePantTiltPositionSpace", text=S.POSITION_GENERIC),
              el("tt:DefaultRelativePanTiltTranslationSpace", text=S.TRANSLATION_GENERIC),
              el("tt:DefaultContinuousPanTiltVelocitySpace", text=S.VELOCITY_GENERIC),
              el("tt:DefaultPTZSpeed", el("tt:PanTilt", x=1.0, y=1.0, space=S.SPEED_GENERIC)),
              el("tt:DefaultPTZTimeout", text=format_duration(DEFAULT_TIMEOUT_S)),
              el("tt:PanTiltLimits", _space2d("tt:Range", S.POSITION_GENERIC, (-1.0, 1.0), (-1.0, 1.0))),
              token=head)


def node(call, head: str, tag: str):
    name = call.control.head_info(head).name or head
    return el(tag, el("tt:Name", text=name), spaces(call, head, "tt:SupportedPTZSpaces"),
              el("tt:MaximumNumberOfPresets", text=MAX_PRESETS), el("tt:HomeSupported", text=True),
              token=head, FixedHomePosition=True)


async def get_nodes(call):
    return el("tptz:GetNodesResponse", *(node(call, h, "tptz:PTZNode") for h in call.control.head_ids()))


async def get_node(call):
    return el("tptz:GetNodeResponse", node(call, call.head("tptz:NodeToken"), "tptz:PTZNode"))


async def get_configurations(call):
    return el("tptz:GetConfigurationsResponse",
              *(configuration(call, h, "tptz:PTZConfiguration") for h in call.control.head_ids()))


async def get_configuration(call):
    head = call.head("tptz:PTZConfigurationToken")
    return el("tptz:GetConfigurationResponse", configuration(call, head, "tptz:PTZConfiguration"))


async def get_configuration_options(call):
    head = call.head("tptz:ConfigurationToken")
    return el("tptz:GetConfigurationOptionsResponse", el(
        "tptz:PTZConfigurationOptions", spaces(call, head, "tt:Spaces"),
        el("tt:PTZTimeout", el("tt:Min", text=format_duration(TIMEOUT_RANGE_S[0])),
           el("tt:Max", text=format_duration(TIMEOUT_RANGE_S[1])))))


def _limits(call, head: str):
    info = call.control.head_info(head)
    if info.pan_limits_steps is None or info.tilt_limits_steps is None:
        raise SoapFault(f"head {head}'s limits are not known yet (the unit has not been reached)",
                        code="Receiver", subcodes=("ter:Action", "ter:Unavailable"), http_status=503,
                        kind="unavailable")
    return info.pan_limits_steps, info.tilt_limits_steps


def _signs(call, head: str) -> tuple[int, int]:
    """The step directions that turn the view right and up (the core's): the generic spaces' x and y."""
    s = call.control.view_signs(head)
    return s["pan"], s["tilt"]


def _position(call, head: str, pan_steps, tilt_steps, signs=None):
    (plo, phi), (tlo, thi) = _limits(call, head)
    sx, sy = signs or _signs(call, head)
    return el("tt:PanTilt", x=S.steps_to_generic(pan_steps, plo, phi, sx),
              y=S.steps_to_generic(tilt_steps, tlo, thi, sy), space=S.POSITION_GENERIC)


def _utc() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


async def get_status(call):
    head = call.head()
    v = call.control.head_view(head)
    status = el("tptz:PTZStatus")
    p, t = v["pan"]["steps"], v["tilt"]["steps"]
    if p is not None and t is not None and v.get("position_source") == "unit":
        status.append(el("tt:Position", _position(call, head, p, t)))
    status.append(el("tt:MoveStatus", el("tt:PanTilt", text=v["move_status"])))
    if v.get("error"):
        status.append(el("tt:Error", text=str(v["error"])[:500]))
    status.append(el("tt:UtcTime", text=_utc()))
    return el("tptz:GetStatusResponse", status)


def _pan_tilt(call, container: str):
    """(x, y, space) of the request's ``container``/tt:PanTilt; a NoZoom fault when it has none (zoom only)."""
    c = call.op.find(q("tptz", container))
    if c is None:
        raise SoapFault(f"{container} is missing", subcodes=("ter:InvalidArgVal",))
    pt = c.find(q("tt", "PanTilt"))
    if pt is None:
        raise SoapFault(f"{container} has no PanTilt: this head has no zoom, so there is nothing to move",
                        subcodes=("ter:InvalidArgVal", "ter:NoZoom"))
    return (parse_float(pt.get("x"), f"{container}.PanTilt x"), parse_float(pt.get("y"), f"{container}.PanTilt y"),
            (pt.get("space") or "").strip() or None)


def _speed(call, head: str) -> SetSpeed | None:
    """The request's Speed as the core's (degrees per second per axis); None without one.

    GenericSpeedSpace: 0..1 of the head's top speed; 0 (or an absent axis) leaves that axis's speed.
    """
    sp = call.op.find(q("tptz", "Speed"))
    pt = None if sp is None else sp.find(q("tt", "PanTilt"))
    if pt is None:   # none, or a zoom speed only (this head has no zoom)
        return None
    space = (pt.get("space") or "").strip() or None
    if space not in (None, S.SPEED_GENERIC):
        raise SoapFault(f"speed space {space[:200]!r} is not this head's: {S.SPEED_GENERIC}",
                        subcodes=("ter:InvalidArgVal", "ter:SpaceNotSupported"))
    top = call.control.head_info(head).max_speed_deg_s
    deg_s = []
    for a in ("x", "y"):
        v = None if pt.get(a) is None else parse_float(pt.get(a), f"Speed.PanTilt {a}")
        if v is not None and not 0.0 <= v <= 1.0:
            raise SoapFault(f"Speed.PanTilt {a} = {v:g}: a speed in GenericSpeedSpace is 0..1",
                            subcodes=("ter:InvalidArgVal", "ter:InvalidSpeed"))
        deg_s.append(v * top if v else None)
    return None if deg_s == [None, None] else SetSpeed(*deg_s)


def _speed_header(outcome):
    """``<pt:Speed applied="...">``: whether the unit took the request's Speed (none without one)."""
    sp = getattr(outcome, "speed", None)
    if sp is None:
        return []
    return [el("pt:Speed", text=sp.note, applied=sp.accepted)]


def _unknown_space(space: str, allowed) -> SoapFault:
    return SoapFault(f"space {space[:200]!r} is not one of this head's: {', '.join(allowed)}",
                     subcodes=("ter:InvalidArgVal", "ter:SpaceNotSupported"))


async def absolute_move(call):
    head = call.head()
    speed = _speed(call, head)
    x, y, space = _pan_tilt(call, "Position")
    if space in (None, S.POSITION_GENERIC):
        (plo, phi), (tlo, thi) = _limits(call, head)
        sx, sy = _signs(call, head)
        cmd = Move(pan=Axis(steps=S.generic_to_steps(x, plo, phi, sx)),
                   tilt=Axis(steps=S.generic_to_steps(y, tlo, thi, sy)), speed=speed)
    elif space == S.POSITION_DEGREES:
        cmd = Move(pan=Axis(deg=x), tilt=Axis(deg=y), speed=speed)
    else:
        raise _unknown_space(space, (S.POSITION_GENERIC, S.POSITION_DEGREES))
    out = await call.run(head, cmd, limit="ter:InvalidPosition")
    return el("tptz:AbsoluteMoveResponse"), _speed_header(out)


def _pointing_header(outcome):
    """``<pt:Pointing calibrated="...">``: how a FOV move was worked out (the core's outcome)."""
    h = el("pt:Pointing", calibrated=not outcome.uncalibrated)
    if outcome.error_px is not None:
        h.set("errorPx", f"{outcome.error_px:.3f}")
    if outcome.outside_coverage:
        h.set("outsideCoverage", "true")
    if outcome.uncalibrated:
        fov = outcome.nominal_fov_deg
        h.set("nominalFovDeg", f"{fov[0]:.2f} {fov[1]:.2f}")
        h.text = outcome.note
    return h


async def relative_move(call):
    head = call.head()
    speed = _speed(call, head)
    x, y, space = _pan_tilt(call, "Translation")
    if space == S.TRANSLATION_FOV:
        if not (-1.0 <= x <= 1.0 and -1.0 <= y <= 1.0):
            raise SoapFault(f"({x:g}, {y:g}) is outside TranslationSpaceFov's -1..1 (the image)",
                            subcodes=("ter:InvalidArgVal", "ter:InvalidTranslation"))
        out = await call.run(head, CenterFov(x, y, speed=speed), limit="ter:InvalidTranslation")
        return el("tptz:RelativeMoveResponse"), [_pointing_header(out), *_speed_header(out)]
    if space in (None, S.TRANSLATION_GENERIC):
        (plo, phi), (tlo, thi) = _limits(call, head)
        sx, sy = _signs(call, head)
        dp, dt = S.generic_translation_steps(x, plo, phi, sx), S.generic_translation_steps(y, tlo, thi, sy)
        cmd = Move(pan=Axis(steps=dp), tilt=Axis(steps=dt), relative=True, speed=speed) if dp or dt else None
    elif space == S.TRANSLATION_DEGREES:
        cmd = Move(pan=Axis(deg=x), tilt=Axis(deg=y), relative=True, speed=speed) if x or y else None
    else:
        raise _unknown_space(space, (S.TRANSLATION_GENERIC, S.TRANSLATION_DEGREES, S.TRANSLATION_FOV))
    if cmd is None:   # a zero translation (clients send one with a zoom-only request): nothing to do
        call.require(required_role(Move(pan=Axis(steps=0))))
        return el("tptz:RelativeMoveResponse")
    out = await call.run(head, cmd, limit="ter:InvalidTranslation")
    return el("tptz:RelativeMoveResponse"), _speed_header(out)


async def continuous_move(call):
    head = call.head()
    x, y, space = _pan_tilt(call, "Velocity")
    timeout = text_of(call.op, "tptz:Timeout")
    timeout_s = DEFAULT_TIMEOUT_S if not timeout else parse_duration(timeout, "Timeout")
    if space in (None, S.VELOCITY_GENERIC):
        top = call.control.head_info(head).max_speed_deg_s
        sx, sy = _signs(call, head)
        a = call.control.angles(head)
        x, y = S.generic_velocity_deg_s(x, top, sx, a.pan_scale), S.generic_velocity_deg_s(y, top, sy, a.tilt_scale)
    elif space != S.VELOCITY_DEGREES:
        raise _unknown_space(space, (S.VELOCITY_GENERIC, S.VELOCITY_DEGREES))
    try:
        cmd = Velocity(pan_deg_s=x, tilt_deg_s=y, timeout_s=timeout_s)
    except ConfigError as e:
        if e.key != "timeout_s":
            raise fault_for(e) from None
        lo, hi = TIMEOUT_RANGE_S
        raise SoapFault(f"Timeout {timeout} is outside this head's PT{lo:g}S..PT{hi:g}S",
                        subcodes=("ter:InvalidArgVal", "ter:TimeoutNotSupported")) from None
    await call.run(head, cmd, limit="ter:InvalidVelocity")
    return el("tptz:ContinuousMoveResponse")


async def stop(call):
    head = call.head()
    pan_tilt = parse_bool(text_of(call.op, "tptz:PanTilt"), "PanTilt", True)
    who = call.require(required_role(Halt()))
    if pan_tilt:   # (Zoom alone: this head has none, nothing to stop)
        try:
            # on the core's safety path, answered once the halt went out (its audit record follows)
            await call.control.halt_now_async(head, who, "onvif stop", call.meta)
        except Exception as e:
            raise fault_for(e) from None
    return el("tptz:StopResponse")


# -- presets ------------------------------------------------------------------------------------------

def _new_preset(name: str) -> SavePreset:
    """The core's command, its name refused with ONVIF's own subcode for a bad preset name."""
    try:
        return SavePreset(name)
    except ConfigError as e:
        raise SoapFault(f"PresetName: {e}", subcodes=("ter:InvalidArgVal", "ter:InvalidPresetName")) from None


async def get_presets(call):
    head = call.head()
    out = el("tptz:GetPresetsResponse")
    signs = _signs(call, head)
    for p in call.control.presets(head):
        pos = None
        if p.pan.steps is not None and p.tilt.steps is not None:
            pos = el("tt:PTZPosition", _position(call, head, p.pan.steps, p.tilt.steps, signs))
        out.append(el("tptz:Preset", el("tt:Name", text=p.name), pos, token=p.name))
    return out


async def set_preset(call):
    head = call.head()
    call.require(required_role(SavePreset))
    name = text_of(call.op, "tptz:PresetName") or None
    token = text_of(call.op, "tptz:PresetToken") or None
    existing = {p.name for p in call.control.presets(head)}
    if token is not None:
        if token not in existing:
            raise SoapFault(f"no preset {token[:64]!r} to overwrite", subcodes=("ter:InvalidArgVal", "ter:NoToken"))
        if name is not None and name != token:
            raise SoapFault("a preset's token is its name here, so it can't be renamed; remove it and set a new one",
                            subcodes=("ter:InvalidArgVal", "ter:InvalidPresetName"))
        name = token
    elif name is not None:
        if name in existing:
            raise SoapFault(f"a preset named {name[:64]!r} exists already", subcodes=("ter:InvalidArgVal",
                                                                                     "ter:PresetExist"))
    else:
        n = 1
        while f"preset-{n}" in existing:
            n += 1
        name = f"preset-{n}"
    out = await call.run(head, _new_preset(name))
    return el("tptz:SetPresetResponse", el("tptz:PresetToken", text=out.name))


def _preset_token(call) -> str:
    token = text_of(call.op, "tptz:PresetToken")
    if not token:
        raise SoapFault("PresetToken is missing", subcodes=("ter:InvalidArgVal", "ter:NoToken"))
    return token


async def goto_preset(call):
    head = call.head()
    speed = _speed(call, head)
    out = await call.run(head, GotoPreset(_preset_token(call), speed=speed), not_found="ter:NoToken")
    return el("tptz:GotoPresetResponse"), _speed_header(out)


async def remove_preset(call):
    head = call.head()
    await call.run(head, DeletePreset(_preset_token(call)), not_found="ter:NoToken")
    return el("tptz:RemovePresetResponse")


async def goto_home_position(call):
    head = call.head()
    out = await call.run(head, Home(speed=_speed(call, head)))
    return el("tptz:GotoHomePositionResponse"), _speed_header(out)


async def set_home_position(call):
    call.head()
    raise SoapFault("the home position is fixed: step (0, 0) of the unit", code="Receiver",
                    subcodes=("ter:Action", "ter:CannotOverwriteHome"), http_status=409)


def service_capabilities():
    # MoveStatus and StatusPosition (PTZ 2.x attributes, not in the 2.4 schema): GetStatus reports both
    return el("tptz:Capabilities", EFlip=False, Reverse=False, GetCompatibleConfigurations=False,
              MoveStatus=True, StatusPosition=True)


async def get_service_capabilities(call):
    return el("tptz:GetServiceCapabilitiesResponse", service_capabilities())


OPERATIONS = {
    (NS["tptz"], "GetServiceCapabilities"): (get_service_capabilities, None),
    (NS["tptz"], "GetNodes"): (get_nodes, "viewer"),
    (NS["tptz"], "GetNode"): (get_node, "viewer"),
    (NS["tptz"], "GetConfigurations"): (get_configurations, "viewer"),
    (NS["tptz"], "GetConfiguration"): (get_configuration, "viewer"),
    (NS["tptz"], "GetConfigurationOptions"): (get_configuration_options, "viewer"),
    (NS["tptz"], "GetStatus"): (get_status, "viewer"),
    (NS["tptz"], "GetPresets"): (get_presets, "viewer"),
    # commands: the core's required_role(command), checked in Call.run / stop
    (NS["tptz"], "AbsoluteMove"): (absolute_move, None),
    (NS["tptz"], "RelativeMove"): (relative_move, None),
    (NS["tptz"], "ContinuousMove"): (continuous_move, None),
    (NS["tptz"], "Stop"): (stop, None),
    (NS["tptz"], "SetPreset"): (set_preset, None),
    (NS["tptz"], "GotoPreset"): (goto_preset, None),
    (NS["tptz"], "RemovePreset"): (remove_preset, None),
    (NS["tptz"], "GotoHomePosition"): (goto_home_position, None),
    (NS["tptz"], "SetHomePosition"): (set_home_position, "operator"),
}
