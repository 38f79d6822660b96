"""The media service (``/onvif/media_service``): one profile per head, its token the head's id.

A profile ties the head's camera (a video source, an encoder configuration saying what its
stream carries) to its PTZ configuration. The images themselves come from the REST API:
``GetSnapshotUri`` gives ``/api/v1/heads/{id}/snapshot`` (a JPEG) and ``GetStreamUri``
``/api/v1/heads/{id}/stream.mjpeg`` (or ``[onvif] stream_uri``, e.g. an RTSP restream).
"""

from __future__ import annotations

from .faults import SoapFault
from .ptz import configuration
from .soap import NS, el


def image_size(call, head: str) -> tuple[int, int] | None:
    """The head's image size as the core knows it (its calibration's), None before a calibration."""
    size = call.control.head_info(head).image_size
    return tuple(size) if size else None


async def profile(call, head: str, tag: str = "trt:Profiles"):
    info = call.control.head_info(head)
    # 0 x 0 before a calibration says how large the images are (ONVIF has no 'unknown' here)
    w, h = image_size(call, head) or (0, 0)
    name = info.name or head
    vsc = el("tt:VideoSourceConfiguration", el("tt:Name", text=f"{name} camera"), el("tt:UseCount", text=1),
             el("tt:SourceToken", text=f"vs-{head}"), el("tt:Bounds", x=0, y=0, width=w, height=h),
             token=f"vsc-{head}")
    vec = el("tt:VideoEncoderConfiguration", el("tt:Name", text=f"{name} stream"), el("tt:UseCount", text=1),
             el("tt:Encoding", text=call.device.stream_encoding),
             el("tt:Resolution", el("tt:Width", text=w), el("tt:Height", text=h)),
             el("tt:Quality", text=85),
             el("tt:Multicast", el("tt:Address", el("tt:Type", text="IPv4"), el("tt:IPv4Address", text="0.0.0.0")),
                el("tt:Port", text=0), el("tt:TTL", text=0), el("tt:AutoStart", text=False)),
             el("tt:SessionTimeout", text="PT60S"), token=f"vec-{head}")
    return el(tag, el("tt:Name", text=name), vsc, vec, configuration(call, head), token=head, fixed=True)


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
    else:
        uri = f"{call.device.base(call.host_header, call.device.rest_port)}/api/v1/heads/{head}/stream.mjpeg"
    return el("trt:GetStreamUriResponse", _uri(uri))


async def get_video_sources(call):
    out = el("trt:GetVideoSourcesResponse")
    for head in call.control.head_ids():
        w, h = image_size(call, head) or (0, 0)
        out.append(el("trt:VideoSources", el("tt:Framerate", text=10.0),
                      el("tt:Resolution", el("tt:Width", text=w), el("tt:Height", text=h)), token=f"vs-{head}"))
    return out


def service_capabilities():
    return el("trt:Capabilities",
              el("trt:ProfileCapabilities", MaximumNumberOfProfiles=0),
              el("trt:StreamingCapabilities", RTPMulticast=False, RTP_TCP=False, RTP_RTSP_TCP=False,
                 NonAggregateControl=False, NoRTSPStreaming=True),
              SnapshotUri=True, Rotation=False, VideoSourceMode=False, OSD=False)


async def get_service_capabilities(call):
    caps = service_capabilities()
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
    (NS["trt"], "GetServiceCapabilities"): (get_service_capabilities, None),
    (NS["trt"], "CreateProfile"): (unsupported_change, "operator"),
    (NS["trt"], "DeleteProfile"): (unsupported_change, "operator"),
}
