"""The media service (``/onvif/media_service``): one profile per head, its token the head's id.

A profile ties the head's camera (a video source ``vs-<head>``, its configuration ``vsc-<head>``, an
encoder configuration ``vec-<head>`` saying what its stream carries) to its PTZ configuration. The
images come from the REST API and the RTSP door: ``GetSnapshotUri`` gives
``/api/v1/heads/{id}/snapshot`` (a JPEG); ``GetStreamUri`` gives ``[onvif] stream_uri`` when one is
configured (an outside restream), else ``rtsp://HOST:PORT/{id}`` (H.264) with ``[rtsp]``, else
``/api/v1/heads/{id}/stream.mjpeg``. The ``[[onvif.users]]`` open all three (HTTP Digest).
"""

from __future__ import annotations

from .faults import SoapFault
from .ptz import configuration
from .soap import NS, el, text_of

FRAME_RATE = 25.0          # the camera reader's ceiling (camera_feed.MAX_FPS)


async def image_size(call, head: str) -> tuple[int, int] | None:
    """The head's image size as the core knows it (its calibration's, else its camera's); None without a
    camera that has given an image (the core reads one the first time, waiting a moment for it)."""
    size = (await call.control.head_info_async(head)).image_size
    return tuple(size) if size else None


def encoding(device) -> str:
    """What GetStreamUri's stream carries: the restream's declared encoding, H.264 from RTSP, else JPEG."""
    if device.stream_uri:
        return device.stream_encoding
    return "H264" if device.rtsp is not None else "JPEG"


def source_configuration(call, head: str, size, tag: str = "tt:VideoSourceConfiguration"):
    w, h = size
    name = call.control.head_info(head).name or head
    return el(tag, el("tt:Name", text=f"{name} camera"), el("tt:UseCount", text=1),
              el("tt:SourceToken", text=f"vs-{head}"), el("tt:Bounds", x=0, y=0, width=w, height=h),
              token=f"vsc-{head}")


def encoder_configuration(call, head: str, size, tag: str = "tt:VideoEncoderConfiguration"):
    w, h = size
    name = call.control.head_info(head).name or head
    enc, rtsp = encoding(call.device), call.device.rtsp
    parts = [el("tt:Name", text=f"{name} stream"), el("tt:UseCount", text=1), el("tt:Encoding", text=enc),
             el("tt:Resolution", el("tt:Width", text=w), el("tt:Height", text=h)), el("tt:Quality", text=85)]
    if rtsp is not None and not call.device.stream_uri:
        parts.append(el("tt:RateControl", el("tt:FrameRateLimit", text=int(FRAME_RATE)),
                        el("tt:EncodingInterval", text=1), el("tt:BitrateLimit", text=rtsp.bitrate_kbps)))
        parts.append(el("tt:H264", el("tt:GovLength", text=max(1, round(rtsp.keyframe_s * FRAME_RATE))),
                        el("tt:H264Profile", text="Baseline")))
    parts += [el("tt:Multicast", el("tt:Address", el("tt:Type", text="IPv4"), el("tt:IPv4Address", text="0.0.0.0")),
                 el("tt:Port", text=0), el("tt:TTL", text=0), el("tt:AutoStart", text=False)),
              el("tt:SessionTimeout", text="PT60S")]
    return el(tag, *parts, token=f"vec-{head}")


async def profile(call, head: str, tag: str = "trt:Profiles"):
    # 0 x 0 when the size can't be known (no camera, or it is down): ONVIF has no 'unknown' here
    size = await image_size(call, head) or (0, 0)
    name = call.control.head_info(head).name or head
    return el(tag, el("tt:Name", text=name), source_configuration(call, head, size),
              encoder_configuration(call, head, size), configuration(call, head), token=head, fixed=True)


async def get_profiles(call):
    out = el("trt:GetProfilesResponse")
    for head in call.control.head_ids():
        out.append(await profile(call, head))
    return out


async def get_profile(call):
    head = call.head("trt:ProfileToken")
    return el("trt:GetProfileResponse", await profile(call, head, "trt:Profile"))


def _uri(uri: str):
    return el("trt:MediaUri", el("tt:Uri", text=uri), el("tt:InvalidAfterConnect", text=False),
              el("tt:InvalidAfterReboot", text=False), el("tt:Timeout", text="PT0S"))


async def get_snapshot_uri(call):
    head = call.head("trt:ProfileToken")
    return el("trt:GetSnapshotUriResponse",
              _uri(f"{call.device.base(call.host_header, call.device.rest_port)}/api/v1/heads/{head}/snapshot"))


async def get_stream_uri(call):
    head = call.head("trt:ProfileToken")
    if call.device.stream_uri:
        uri = call.device.stream_uri.replace("{id}", head)
    elif call.device.rtsp is not None:
        uri = f"rtsp://{call.device.base(call.host_header, call.device.rtsp.port).split('://', 1)[1]}/{head}"
    else:
        uri = f"{call.device.base(call.host_header, call.device.rest_port)}/api/v1/heads/{head}/stream.mjpeg"
    return el("trt:GetStreamUriResponse", _uri(uri))


async def get_video_sources(call):
    out = el("trt:GetVideoSourcesResponse")
    for head in call.control.head_ids():
        w, h = await image_size(call, head) or (0, 0)
        out.append(el("trt:VideoSources", el("tt:Framerate", text=FRAME_RATE),
                      el("tt:Resolution", el("tt:Width", text=w), el("tt:Height", text=h)), token=f"vs-{head}"))
    return out


def service_capabilities(device=None):
    rtsp = device is not None and device.rtsp is not None
    return el("trt:Capabilities",
              el("trt:ProfileCapabilities", MaximumNumberOfProfiles=0),
              el("trt:StreamingCapabilities", RTPMulticast=False, RTP_TCP=rtsp, RTP_RTSP_TCP=rtsp,
                 NonAggregateControl=False, NoRTSPStreaming=not rtsp),
              SnapshotUri=True, Rotation=False, VideoSourceMode=False, OSD=False)


def _configured_head(call, prefix: str) -> str:
    """The head a ``vsc-<head>`` / ``vec-<head>`` configuration token names."""
    token = text_of(call.op, "trt:ConfigurationToken")
    if not token:
        raise SoapFault("ConfigurationToken is missing", subcodes=("ter:InvalidArgVal", "ter:NoConfig"))
    head = token[len(prefix):] if token.startswith(prefix) else None
    if head not in call.control.head_ids():
        known = ", ".join(prefix + h for h in call.control.head_ids()) or "none"
        raise SoapFault(f"no configuration {token[:64]!r} here (this device's are {known})",
                        subcodes=("ter:InvalidArgVal", "ter:NoConfig"))
    return head


def _optional_head(call, prefix: str) -> list[str]:
    """The heads an options request is about: its ConfigurationToken's, its ProfileToken's, else all."""
    if text_of(call.op, "trt:ConfigurationToken"):
        return [_configured_head(call, prefix)]
    if text_of(call.op, "trt:ProfileToken"):
        return [call.head("trt:ProfileToken")]
    return call.control.head_ids()


async def get_video_source_configurations(call):
    out = el("trt:GetVideoSourceConfigurationsResponse")
    for head in call.control.head_ids():
        out.append(source_configuration(call, head, await image_size(call, head) or (0, 0), "trt:Configurations"))
    return out


async def get_video_source_configuration(call):
    head = _configured_head(call, "vsc-")
    return el("trt:GetVideoSourceConfigurationResponse",
              source_configuration(call, head, await image_size(call, head) or (0, 0), "trt:Configuration"))


async def get_compatible_video_source_configurations(call):
    head = call.head("trt:ProfileToken")
    return el("trt:GetCompatibleVideoSourceConfigurationsResponse",
              source_configuration(call, head, await image_size(call, head) or (0, 0), "trt:Configurations"))


async def get_video_encoder_configurations(call):
    out = el("trt:GetVideoEncoderConfigurationsResponse")
    for head in call.control.head_ids():
        out.append(encoder_configuration(call, head, await image_size(call, head) or (0, 0), "trt:Configurations"))
    return out


async def get_video_encoder_configuration(call):
    head = _configured_head(call, "vec-")
    return el("trt:GetVideoEncoderConfigurationResponse",
              encoder_configuration(call, head, await image_size(call, head) or (0, 0), "trt:Configuration"))


async def get_compatible_video_encoder_configurations(call):
    head = call.head("trt:ProfileToken")
    return el("trt:GetCompatibleVideoEncoderConfigurationsResponse",
              encoder_configuration(call, head, await image_size(call, head) or (0, 0), "trt:Configurations"))


def _range(tag: str, lo, hi):
    return el(tag, el("tt:Min", text=lo), el("tt:Max", text=hi))


async def get_video_source_configuration_options(call):
    heads = _optional_head(call, "vsc-")
    w, h = (await image_size(call, heads[0]) if heads else None) or (0, 0)
    # the bounds are the whole picture, fixed: what the camera gives is what is streamed
    return el("trt:GetVideoSourceConfigurationOptionsResponse", el(
        "trt:Options", el("tt:BoundsRange", _range("tt:XRange", 0, 0), _range("tt:YRange", 0, 0),
                          _range("tt:WidthRange", w, w), _range("tt:HeightRange", h, h)),
        *(el("tt:VideoSourceTokensAvailable", text=f"vs-{x}") for x in heads)))


async def get_video_encoder_configuration_options(call):
    heads = _optional_head(call, "vec-")
    w, h = (await image_size(call, heads[0]) if heads else None) or (0, 0)
    resolution = el("tt:ResolutionsAvailable", el("tt:Width", text=w), el("tt:Height", text=h))
    fps = int(FRAME_RATE)
    options = el("trt:Options", _range("tt:QualityRange", 85, 85))
    enc = encoding(call.device)
    if enc == "JPEG":
        options.append(el("tt:JPEG", resolution, _range("tt:FrameRateRange", 1, fps),
                          _range("tt:EncodingIntervalRange", 1, 1)))
    elif enc == "H264":
        rtsp = call.device.rtsp
        gov = max(1, round(rtsp.keyframe_s * FRAME_RATE)) if rtsp is not None and not call.device.stream_uri else 1
        options.append(el("tt:H264", resolution, _range("tt:GovLengthRange", gov, gov),
                          _range("tt:FrameRateRange", 1, fps), _range("tt:EncodingIntervalRange", 1, 1),
                          el("tt:H264ProfilesSupported", text="Baseline")))
    return el("trt:GetVideoEncoderConfigurationOptionsResponse", options)


async def get_service_capabilities(call):
    caps = service_capabilities(call.device)
    caps[0].set("MaximumNumberOfProfiles", str(len(call.control.head_ids())))
    return el("trt:GetServiceCapabilitiesResponse", caps)


async def unsupported_change(call):
    raise SoapFault("this device's profiles are fixed (one per head)", code="Receiver",
                    subcodes=("ter:Action", "ter:CannotOverwriteProfile"), http_status=400)


OPERATIONS = {
    (NS["trt"], "GetProfiles"): (get_profiles, "viewer"),
    (NS["trt"], "GetProfile"): (get_profile, "viewer"),
    (NS["trt"], "GetSnapshotUri"): (get_snapshot_uri, "viewer"),
    (NS["trt"], "GetStreamUri"): (get_stream_uri, "viewer"),
    (NS["trt"], "GetVideoSources"): (get_video_sources, "viewer"),
    (NS["trt"], "GetVideoSourceConfigurations"): (get_video_source_configurations, "viewer"),
    (NS["trt"], "GetVideoSourceConfiguration"): (get_video_source_configuration, "viewer"),
    (NS["trt"], "GetCompatibleVideoSourceConfigurations"): (get_compatible_video_source_configurations, "viewer"),
    (NS["trt"], "GetVideoSourceConfigurationOptions"): (get_video_source_configuration_options, "viewer"),
    (NS["trt"], "GetVideoEncoderConfigurations"): (get_video_encoder_configurations, "viewer"),
    (NS["trt"], "GetVideoEncoderConfiguration"): (get_video_encoder_configuration, "viewer"),
    (NS["trt"], "GetCompatibleVideoEncoderConfigurations"): (get_compatible_video_encoder_configurations, "viewer"),
    (NS["trt"], "GetVideoEncoderConfigurationOptions"): (get_video_encoder_configuration_options, "viewer"),
    (NS["trt"], "GetServiceCapabilities"): (get_service_capabilities, None),
    (NS["trt"], "CreateProfile"): (unsupported_change, "operator"),
    (NS["trt"], "DeleteProfile"): (unsupported_change, "operator"),
}
