"""ONVIF media as NVRs and validators use it, with onvif-zeep-async (Home Assistant's and Frigate's client):
GetStreamUri hands out the RTSP door, the [[onvif.users]] account opens every media URI the device hands
out (snapshot, MJPEG, RTSP) by HTTP Digest while [[tokens]] guard the REST API, the video source and
encoder calls, capabilities and scopes that say what is true, and SOAP over HTTP Digest with a 401 challenge.
"""

from __future__ import annotations

import json
import subprocess

import httpx
import pytest
from lxml import etree

from tests.onvif.conftest import NS, arun, envelope, fault_codes
from tests.rtsp.conftest import small_sim
from tests.service.conftest import Live, make_config

USER, PASSWORD = "nvr", "nvr-operator-pw"
TOKEN = "onvif-media-test-token-0123"
STREAMING = "onvif://www.onvif.org/Profile/Streaming"


@pytest.fixture(scope="module")
def dev(tmp_path_factory):
    from pantilt_service.app import create_app
    from pantilt_service.config import OnvifConfig, OnvifUserConfig, RtspConfig
    from pantilt_service.onvif.server import OnvifServer
    from pantilt_service.rtsp.door import RtspDoor
    sim = small_sim()
    config = make_config([sim], tokens={TOKEN: "admin"})
    config.onvif = OnvifConfig(port=0, discovery=False, users=[OnvifUserConfig(USER, PASSWORD, "operator")])
    config.rtsp = RtspConfig(port=0)
    live = Live(create_app(config, store_path=tmp_path_factory.mktemp("media") / "pantilt.db"), token=TOKEN)
    head = config.heads[0].id
    live.wait_connected(head)
    started = [live]
    try:
        door = RtspDoor(live.app.state.control, live.app.state.feeds, config).start()
        started.append(door)
        with_rtsp = OnvifServer(live.app.state.control, config, rest_port=live.port, host="127.0.0.1", port=0,
                                rtsp=door).start()
        started.append(with_rtsp)
        without = OnvifServer(live.app.state.control, config, rest_port=live.port, host="127.0.0.1", port=0).start()
        started.append(without)
        yield {"live": live, "door": door, "onvif": with_rtsp, "plain": without, "head": head, "sim": sim}
    finally:
        for s in reversed(started):
            s.stop()
        sim.sim.close()


def camera(srv, user=USER, password=PASSWORD):
    from onvif import ONVIFCamera
    return ONVIFCamera("127.0.0.1", srv.port, user, password)


def test_stream_uri_is_the_rtsp_door_and_the_onvif_account_opens_it(dev):
    async def body():
        cam = camera(dev["onvif"])
        try:
            await cam.update_xaddrs()
            media = await cam.create_media_service()
            (p,) = await media.GetProfiles()
            assert p.VideoEncoderConfiguration.Encoding == "H264"      # Home Assistant takes H264 profiles only
            req = media.create_type("GetStreamUri")
            req.ProfileToken = p.token
            req.StreamSetup = {"Stream": "RTP-Unicast", "Transport": {"Protocol": "RTSP"}}
            return (await media.GetStreamUri(req)).Uri
        finally:
            await cam.close()
    uri = arun(body)
    assert uri == f"rtsp://127.0.0.1:{dev['door'].port}/{dev['head']}"
    # what an NVR does next: its ONVIF login on the RTSP URI (HTTP Digest)
    r = subprocess.run(["ffprobe", "-v", "error", "-rtsp_transport", "tcp", "-analyzeduration", "0", "-probesize",
                        "32768", "-show_entries", "stream=codec_name", "-of", "json",
                        uri.replace("rtsp://", f"rtsp://{USER}:{PASSWORD}@")], capture_output=True, text=True,
                       timeout=40)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["streams"][0]["codec_name"] == "h264"


def test_the_onvif_account_opens_the_snapshot_as_home_assistant_fetches_it(dev):
    async def body(password):
        cam = camera(dev["onvif"], USER, password)
        try:
            await cam.update_xaddrs()
            await cam.create_media_service()
            return await cam.get_snapshot(dev["head"])       # aiohttp's DigestAuthMiddleware, as HA's camera does
        finally:
            await cam.close()
    jpeg = arun(body, PASSWORD)
    assert jpeg[:3] == b"\xff\xd8\xff"
    # the bearer token still opens it, and nothing opens it without credentials
    url = f"{dev['live'].url}/api/v1/heads/{dev['head']}/snapshot"
    assert httpx.get(url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=15).status_code == 200
    r = httpx.get(url, timeout=15)
    assert r.status_code == 401 and r.headers["www-authenticate"].startswith('Digest realm="pantilt"')
    assert r.headers.get_list("www-authenticate")[1] == "Bearer"
    assert httpx.get(url, auth=httpx.DigestAuth(USER, "wrong-password"), timeout=15).status_code == 401


def test_the_onvif_account_opens_the_mjpeg_stream(dev):
    url = f"{dev['live'].url}/api/v1/heads/{dev['head']}/stream.mjpeg"
    with httpx.stream("GET", url, auth=httpx.DigestAuth(USER, PASSWORD), timeout=15) as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("multipart/x-mixed-replace")
        first = next(r.iter_bytes())
    assert b"Content-Type: image/jpeg" in first
    with httpx.stream("GET", url, auth=httpx.DigestAuth(USER, "wrong-password"), timeout=15) as r:
        assert r.status_code == 401


def test_video_sources_and_their_source_and_encoder_configurations(dev):
    h = dev["head"]

    async def body():
        cam = camera(dev["onvif"])
        try:
            await cam.update_xaddrs()
            media = await cam.create_media_service()
            (src,) = await media.GetVideoSources()
            (vsc,) = await media.GetVideoSourceConfigurations()
            one = await media.GetVideoSourceConfiguration({"ConfigurationToken": vsc.token})
            (vec,) = await media.GetVideoEncoderConfigurations()
            enc = await media.GetVideoEncoderConfiguration({"ConfigurationToken": vec.token})
            opts = await media.GetVideoEncoderConfigurationOptions({"ConfigurationToken": vec.token})
            src_opts = await media.GetVideoSourceConfigurationOptions({"ProfileToken": h})
            (compatible,) = await media.GetCompatibleVideoEncoderConfigurations({"ProfileToken": h})
            from zeep.exceptions import Fault
            with pytest.raises(Fault) as e:
                await media.GetVideoEncoderConfiguration({"ConfigurationToken": "vec-nope"})
            missing = [q.localname for q in e.value.subcodes]
            return src, vsc, one, vec, enc, opts, src_opts, compatible, missing
        finally:
            await cam.close()
    src, vsc, one, vec, enc, opts, src_opts, compatible, missing = arun(body)
    assert (src.token, src.Resolution.Width, src.Resolution.Height) == (f"vs-{h}", 320, 240)
    assert src.Framerate == enc.RateControl.FrameRateLimit == 25     # the camera reader's ceiling, both
    assert vsc.SourceToken == src.token and one.token == vsc.token == f"vsc-{h}"
    assert (vsc.Bounds.width, vsc.Bounds.height) == (320, 240)
    assert enc.token == vec.token == compatible.token == f"vec-{h}"
    assert enc.Encoding == "H264" and (enc.Resolution.Width, enc.Resolution.Height) == (320, 240)
    assert enc.RateControl.BitrateLimit == 2000
    assert enc.H264.GovLength == 25 and enc.H264.H264Profile == "Baseline"
    assert [(r.Width, r.Height) for r in opts.H264.ResolutionsAvailable] == [(320, 240)]
    assert opts.H264.H264ProfilesSupported == ["Baseline"]
    assert src_opts.VideoSourceTokensAvailable == [f"vs-{h}"]
    assert missing == ["InvalidArgVal", "NoConfig"]


def capabilities(srv):
    async def body():
        cam = camera(srv)
        try:
            await cam.update_xaddrs()
            dm = await cam.create_devicemgmt_service()
            media = await cam.create_media_service()
            scopes = [s.ScopeItem for s in await dm.GetScopes()]
            caps = await dm.GetCapabilities({"Category": "All"})
            return scopes, caps.Media.StreamingCapabilities, (await media.GetServiceCapabilities()), \
                (await dm.GetServiceCapabilities()).Security.HttpDigest
        finally:
            await cam.close()
    return arun(body)


def test_capabilities_and_scopes_say_what_is_true(dev):
    scopes, streaming, media, digest = capabilities(dev["onvif"])
    assert STREAMING in scopes and digest is True
    assert streaming.RTP_RTSP_TCP is True and media.StreamingCapabilities.NoRTSPStreaming is False
    scopes, streaming, media, digest = capabilities(dev["plain"])      # the same device without [rtsp]
    assert STREAMING not in scopes
    assert streaming.RTP_RTSP_TCP is False and media.StreamingCapabilities.NoRTSPStreaming is True


def soap(srv, body, **kw):
    return httpx.post(f"http://127.0.0.1:{srv.port}/onvif/ptz_service", content=envelope(body, None).encode(),
                      headers={"Content-Type": "application/soap+xml; charset=utf-8"}, timeout=30, **kw)


MOVE = ('<tptz:RelativeMove><tptz:ProfileToken>{h}</tptz:ProfileToken><tptz:Translation>'
        '<tt:PanTilt x="0.02" y="0"/></tptz:Translation></tptz:RelativeMove>')


def test_soap_over_http_digest_with_a_401_challenge(dev):
    h, srv, sim = dev["head"], dev["onvif"], dev["sim"]
    status = f"<tptz:GetStatus><tptz:ProfileToken>{h}</tptz:ProfileToken></tptz:GetStatus>"
    r = soap(srv, status)
    assert r.status_code == 401 and r.headers["www-authenticate"].startswith('Digest realm="pantilt"')
    assert fault_codes(etree.fromstring(r.content)) == ["Sender", "NotAuthorized"]
    r = soap(srv, status, auth=httpx.DigestAuth(USER, PASSWORD))
    assert r.status_code == 200
    assert etree.fromstring(r.content).find("s:Body/tptz:GetStatusResponse", NS) is not None
    assert soap(srv, status, auth=httpx.DigestAuth(USER, "wrong-password")).status_code == 401

    # a move over Digest moves; the same request sent again (its Authorization captured) moves nothing
    before = sim.true_steps()
    sent = []

    def keep(request):
        sent.append(request)
    with httpx.Client(auth=httpx.DigestAuth(USER, PASSWORD), event_hooks={"request": [keep]}, timeout=30) as c:
        r = c.post(f"http://127.0.0.1:{srv.port}/onvif/ptz_service", content=envelope(MOVE.format(h=h), None))
    assert r.status_code == 200, r.text
    dev["live"].wait_idle(h)
    moved = sim.true_steps()
    assert moved[0] != before[0]
    replay = httpx.post(str(sent[-1].url), content=sent[-1].content, headers=dict(sent[-1].headers), timeout=30)
    assert replay.status_code == 401 and "replay" in replay.text
    dev["live"].wait_idle(h)
    assert sim.true_steps() == moved
