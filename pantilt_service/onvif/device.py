"""The device service (``/onvif/device_service``): who this device is, what it offers, its clock.

Read-only: nothing here reaches a head. The media, PTZ and event services it advertises are
served by the same app at ``/onvif/media_service``, ``/onvif/ptz_service`` and ``/onvif/events_service``.
"""

from __future__ import annotations

from datetime import datetime, timezone

from . import events, media, ptz
from .faults import SoapFault
from .soap import NS, el

VERSION = (2, 40)     # the ONVIF core version whose operations these are
SCOPES = ["onvif://www.onvif.org/type/ptz", "onvif://www.onvif.org/name/pantilt",
          "onvif://www.onvif.org/hardware/pantilt-serial-bridge", "onvif://www.onvif.org/location/"]
# only with an RTSP stream: Profile S (Streaming) is RTSP/RTP video, which an MJPEG-over-HTTP device lacks
STREAMING_SCOPES = ["onvif://www.onvif.org/type/video_encoder", "onvif://www.onvif.org/Profile/Streaming"]


def scopes(rtsp: bool) -> list[str]:
    """What the device says it is (GetScopes, WS-Discovery): streaming only when it streams RTSP."""
    return (STREAMING_SCOPES + SCOPES) if rtsp else list(SCOPES)
SERVICES = {"device": NS["tds"], "media": NS["trt"], "ptz": NS["tptz"], "events": NS["tev"]}


def firmware_version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("pantilt")
    except PackageNotFoundError:
        return "0+unknown"


def xaddr(call, service: str) -> str:
    return f"{call.base}/onvif/{service}_service"


def _version(major: int = VERSION[0], minor: int = VERSION[1]):
    return el("tt:Major", text=major), el("tt:Minor", text=minor)


async def get_device_information(call):
    protocols = sorted({call.control.head_info(h).protocol for h in call.control.head_ids()})
    return el("tds:GetDeviceInformationResponse",
              el("tds:Manufacturer", text="pantilt"),
              el("tds:Model", text="serial pan-tilt bridge (" + (", ".join(protocols) or "no heads") + ")"),
              el("tds:FirmwareVersion", text=firmware_version()),
              el("tds:SerialNumber", text=call.device.endpoint.rsplit(":", 1)[-1]),
              el("tds:HardwareId", text="pantilt"))


def _date_time(tag: str, t: datetime):
    return el(tag, el("tt:Time", el("tt:Hour", text=t.hour), el("tt:Minute", text=t.minute),
                      el("tt:Second", text=t.second)),
              el("tt:Date", el("tt:Year", text=t.year), el("tt:Month", text=t.month), el("tt:Day", text=t.day)))


async def get_system_date_and_time(call):
    now = datetime.now(timezone.utc)
    # "NTP": the host's clock, which the host keeps; a client must not try to set it (SetSystemDateAndTime)
    return el("tds:GetSystemDateAndTimeResponse", el(
        "tds:SystemDateAndTime", el("tt:DateTimeType", text="NTP"), el("tt:DaylightSavings", text=False),
        el("tt:TimeZone", el("tt:TZ", text="UTC0")), _date_time("tt:UTCDateTime", now),
        _date_time("tt:LocalDateTime", now)))


async def get_scopes(call):
    return el("tds:GetScopesResponse", *(el("tds:Scopes", el("tt:ScopeDef", text="Fixed"),
                                            el("tt:ScopeItem", text=s))
                                         for s in scopes(call.device.rtsp is not None)))


def _categories(call) -> set[str]:
    cats = {(c.text or "").strip() for c in call.op.findall(f"{{{NS['tds']}}}Category")} or {"All"}
    unknown = cats - {"All", "Device", "Media", "PTZ", "Analytics", "Events", "Imaging"}
    if unknown:
        raise SoapFault(f"unknown capability category {sorted(unknown)[0][:32]!r}", subcodes=("ter:InvalidArgVal",))
    if "All" not in cats and not cats & {"Device", "Media", "PTZ", "Events"}:
        raise SoapFault(f"this device has no {', '.join(sorted(cats))} service",
                        code="Receiver", subcodes=("ter:ActionNotSupported", "ter:NoSuchService"), http_status=400)
    return cats


async def get_capabilities(call):
    cats = _categories(call)
    caps = el("tds:Capabilities")
    if cats & {"All", "Device"}:
        caps.append(el(
            "tt:Device", el("tt:XAddr", text=xaddr(call, "device")),
            el("tt:Network", el("tt:IPFilter", text=False), el("tt:ZeroConfiguration", text=False),
               el("tt:IPVersion6", text=False), el("tt:DynDNS", text=False)),
            el("tt:System", el("tt:DiscoveryResolve", text=True), el("tt:DiscoveryBye", text=False),
               el("tt:RemoteDiscovery", text=False), el("tt:SystemBackup", text=False),
               el("tt:SystemLogging", text=False), el("tt:FirmwareUpgrade", text=False),
               el("tt:SupportedVersions", *_version())),
            el("tt:Security", *(el(f"tt:{k}", text=False) for k in (
                "TLS1.1", "TLS1.2", "OnboardKeyGeneration", "AccessPolicyConfig", "X.509Token", "SAMLToken",
                "KerberosToken", "RELToken")))))
    # in the schema's order (tt:Capabilities: Analytics, Device, Events, Imaging, Media, PTZ)
    if cats & {"All", "Events"}:
        caps.append(el("tt:Events", el("tt:XAddr", text=xaddr(call, "events")),
                       el("tt:WSSubscriptionPolicySupport", text=False), el("tt:WSPullPointSupport", text=True),
                       el("tt:WSPausableSubscriptionManagerInterfaceSupport", text=False)))
    if cats & {"All", "Media"}:
        rtsp = call.device.rtsp is not None
        caps.append(el("tt:Media", el("tt:XAddr", text=xaddr(call, "media")),
                       el("tt:StreamingCapabilities", el("tt:RTPMulticast", text=False),
                          el("tt:RTP_TCP", text=rtsp), el("tt:RTP_RTSP_TCP", text=rtsp))))
    if cats & {"All", "PTZ"}:
        caps.append(el("tt:PTZ", el("tt:XAddr", text=xaddr(call, "ptz"))))
    return el("tds:GetCapabilitiesResponse", caps)


def device_service_capabilities(device=None):
    return el("tds:Capabilities",
              el("tds:Network", IPFilter=False, ZeroConfiguration=False, IPVersion6=False, DynDNS=False,
                 Dot11Configuration=False, HostnameFromDHCP=False, NTP=0),
              el("tds:Security", **{"TLS1.0": False, "TLS1.1": False, "TLS1.2": False, "UsernameToken": True,
                                    "HttpDigest": True, "OnboardKeyGeneration": False, "AccessPolicyConfig": False,
                                    "DefaultAccessPolicy": False, "Dot1X": False, "RemoteUserHandling": False,
                                    "X.509Token": False, "SAMLToken": False, "KerberosToken": False,
                                    "RELToken": False}),
              el("tds:System", DiscoveryResolve=True, DiscoveryBye=False, RemoteDiscovery=False, SystemBackup=False,
                 SystemLogging=False, FirmwareUpgrade=False, HttpFirmwareUpgrade=False, HttpSystemBackup=False,
                 HttpSystemLogging=False, HttpSupportInformation=False))


async def get_service_capabilities(call):
    return el("tds:GetServiceCapabilitiesResponse", device_service_capabilities())


async def get_services(call):
    include = (call.op.findtext(f"{{{NS['tds']}}}IncludeCapability") or "false").strip().lower() in ("true", "1")
    caps = {"device": device_service_capabilities, "media": media.service_capabilities,
            "ptz": ptz.service_capabilities, "events": events.service_capabilities}
    out = el("tds:GetServicesResponse")
    for name, ns in SERVICES.items():
        s = el("tds:Service", el("tds:Namespace", text=ns), el("tds:XAddr", text=xaddr(call, name)))
        if include:
            s.append(el("tds:Capabilities", caps[name](call.device) if name in ("media", "events") else caps[name]()))
        s.append(el("tds:Version", *_version()))
        out.append(s)
    return out


# (namespace, operation) -> (handler, the least role; None: anyone who got past authentication)
OPERATIONS = {
    (NS["tds"], "GetDeviceInformation"): (get_device_information, "viewer"),
    (NS["tds"], "GetSystemDateAndTime"): (get_system_date_and_time, None),
    (NS["tds"], "GetScopes"): (get_scopes, "viewer"),
    (NS["tds"], "GetCapabilities"): (get_capabilities, None),
    (NS["tds"], "GetServices"): (get_services, None),
    (NS["tds"], "GetServiceCapabilities"): (get_service_capabilities, None),
}
