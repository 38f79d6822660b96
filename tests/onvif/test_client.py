"""The ONVIF device driven by onvif-zeep-async (what Home Assistant and Frigate use) on a simulated FLIR head.

Positions are checked against the simulator's own step counters (``true_steps``), not against
what the service reports, and MoveStatus against them too: IDLE only once the head has stopped.
"""

from __future__ import annotations

import asyncio
import contextlib
import time

import httpx
import pytest
from zeep.exceptions import Fault

from tests.onvif.conftest import arun

FOV = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/TranslationSpaceFov"
DEG_POS = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/SphericalPositionSpaceDegrees"
DEG_TRANS = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/SphericalTranslationSpaceDegrees"
DEG_VEL = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/VelocitySpaceDegrees"


@contextlib.asynccontextmanager
async def services(dev):
    """(camera, device management, media, PTZ) of the device, the camera closed on the way out."""
    cam = dev.camera()
    try:
        await cam.update_xaddrs()
        yield cam, await cam.create_devicemgmt_service(), await cam.create_media_service(), \
            await cam.create_ptz_service()
    finally:
        await cam.close()


async def idle(ptz, head, timeout=15.0):
    """Poll GetStatus until IDLE; the status then."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        st = await ptz.GetStatus({"ProfileToken": head})
        if st.MoveStatus.PanTilt == "IDLE":
            return st
        await asyncio.sleep(0.05)
    raise AssertionError("the head never became IDLE")


def subcodes(fault: Fault) -> list[str]:
    return [q.localname for q in fault.subcodes or []]


def generic(steps, lim):
    return 2 * (steps - lim[0]) / (lim[1] - lim[0]) - 1


def test_device_media_and_ptz_describe_the_head(device):
    async def body():
        async with services(device) as (cam, dev, media, ptz):
            ns = set(cam.xaddrs)
            assert {"http://www.onvif.org/ver10/media/wsdl", "http://www.onvif.org/ver20/ptz/wsdl"} <= ns
            info = await dev.GetDeviceInformation()
            assert info.Manufacturer == "pantilt" and "flir-ptu" in info.Model
            caps = await cam.get_capabilities()
            assert caps["PTZ"]["XAddr"].endswith("/onvif/ptz_service")
            scopes = [s.ScopeItem for s in await dev.GetScopes()]
            assert "onvif://www.onvif.org/type/ptz" in scopes

            (p,) = await media.GetProfiles()                  # one profile per head, its token the head's id
            assert p.token == device.head
            pc = p.PTZConfiguration
            assert pc.NodeToken == device.head and pc.DefaultContinuousPanTiltVelocitySpace.endswith("VelocityGenericSpace")
            opts = await ptz.GetConfigurationOptions({"ConfigurationToken": pc.token})
            uris = [s.URI for s in opts.Spaces.RelativePanTiltTranslationSpace]
            assert FOV in uris and DEG_TRANS in uris                     # what Frigate's autotracking looks for
            lim = device.live.client.get(f"/heads/{device.head}").json()["limits"]
            (deg,) = [s for s in opts.Spaces.AbsolutePanTiltPositionSpace if s.URI == DEG_POS]
            assert [deg.XRange.Min, deg.XRange.Max] == pytest.approx(sorted(lim["pan_deg"]), abs=1e-4)
            (node,) = await ptz.GetNodes()
            assert node.token == device.head and node.HomeSupported
            sc = await ptz.GetServiceCapabilities()
            assert sc._attr_1["MoveStatus"] == "true"                    # Frigate needs MoveStatus for autotracking
    arun(body)


def test_snapshot_uri_is_fetched_as_a_jpeg_and_the_stream_uri_names_the_head(device):
    async def body():
        async with services(device) as (cam, dev, media, ptz):
            uri = (await media.GetSnapshotUri({"ProfileToken": device.head})).Uri
            assert uri == f"{device.live.url}/api/v1/heads/{device.head}/snapshot"
            r = httpx.get(uri, timeout=10)
            assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
            assert r.content[:2] == b"\xff\xd8" and len(r.content) > 10_000
            assert (await cam.get_snapshot(device.head))[:2] == b"\xff\xd8"      # the client's own fetch
            s = await media.GetStreamUri({"ProfileToken": device.head,
                                          "StreamSetup": {"Stream": "RTP-Unicast", "Transport": {"Protocol": "RTSP"}}})
            assert s.Uri == f"{device.live.url}/api/v1/heads/{device.head}/stream.mjpeg"
            with pytest.raises(Fault) as e:
                await media.GetSnapshotUri({"ProfileToken": "nope"})
            assert subcodes(e.value) == ["InvalidArgVal", "NoProfile"]
    arun(body)


def test_absolute_moves_land_on_target_and_move_status_is_idle_only_once_stopped(device):
    h = device.head
    lim = device.live.client.get(f"/heads/{h}").json()["limits"]

    async def body():
        async with services(device) as (cam, dev, media, ptz):
            await ptz.AbsoluteMove({"ProfileToken": h, "Position": {"PanTilt": {"x": 0.3, "y": -0.2}}})
            (plo, phi), (tlo, thi) = lim["pan_steps"], lim["tilt_steps"]
            # generic x turns the view right: on this FLIR head (positive pan turns the view left) x = +1 is
            # the lower pan limit; y = +1 is up, the upper tilt limit (tests/onvif/test_view_directions.py)
            target = (round(plo + (1 - 0.3) / 2 * (phi - plo)), round(tlo + 0.8 / 2 * (thi - tlo)))
            saw_moving = False
            end = time.monotonic() + 15
            while time.monotonic() < end:
                st = await ptz.GetStatus({"ProfileToken": h})
                truth = device.true_steps()
                if st.MoveStatus.PanTilt == "IDLE":
                    # honest: by the time it says IDLE the head really is at rest on the target
                    assert truth == pytest.approx(target, abs=0.5), (truth, target)
                    break
                assert st.MoveStatus.PanTilt == "MOVING"
                saw_moving = True
                await asyncio.sleep(0.02)
            else:
                raise AssertionError("never IDLE")
            assert saw_moving        # ~900 steps at 3000 steps/s: the first status after the move says MOVING
            assert st.Position.PanTilt.x == pytest.approx(0.3, abs=1e-3)
            assert st.Position.PanTilt.y == pytest.approx(-0.2, abs=1e-3)

            # degrees, as the REST API shows them
            await ptz.AbsoluteMove({"ProfileToken": h, "Position": {"PanTilt": {"x": -10.0, "y": 5.0, "space": DEG_POS}}})
            await idle(ptz, h)
            j = device.live.client.get(f"/heads/{h}").json()
            assert (j["pan"]["deg"], j["tilt"]["deg"]) == pytest.approx((-10.0, 5.0), abs=0.06)

            # a newer move replaces an older one still under way
            await ptz.AbsoluteMove({"ProfileToken": h, "Position": {"PanTilt": {"x": 0.9, "y": 0.0}}})
            await ptz.AbsoluteMove({"ProfileToken": h, "Position": {"PanTilt": {"x": 0.0, "y": 0.0}}})
            await idle(ptz, h)
            assert device.true_steps()[0] == pytest.approx(round(plo + 0.5 * (phi - plo)), abs=0.5)

            # outside the limits: refused before anything is sent, and the head stays put
            before = device.true_steps()
            with pytest.raises(Fault) as e:
                await ptz.AbsoluteMove({"ProfileToken": h, "Position": {"PanTilt": {"x": 1.5, "y": 0.0}}})
            assert subcodes(e.value) == ["InvalidArgVal", "InvalidPosition"] and "limit" in e.value.message
            with pytest.raises(Fault) as e:
                await ptz.AbsoluteMove({"ProfileToken": h, "Position": {"Zoom": {"x": 0.5}}})
            assert subcodes(e.value) == ["InvalidArgVal", "NoZoom"]
            await asyncio.sleep(0.2)
            assert device.true_steps() == before
    arun(body)


def test_relative_moves_in_generic_and_degree_spaces(device):
    h = device.head

    async def body():
        async with services(device) as (cam, dev, media, ptz):
            await idle(ptz, h)
            p0, t0 = device.true_steps()
            lim = device.live.client.get(f"/heads/{h}").json()["limits"]
            pspan, tspan = (lim[k][1] - lim[k][0] for k in ("pan_steps", "tilt_steps"))
            await ptz.RelativeMove({"ProfileToken": h, "Translation": {"PanTilt": {"x": -0.05, "y": 0.02}}})
            await idle(ptz, h)
            # x = -0.05 turns the view left: positive pan steps on this head
            assert device.true_steps() == pytest.approx((p0 + round(0.05 * pspan), t0 + round(0.02 * tspan)), abs=0.5)
            deg0 = device.live.client.get(f"/heads/{h}").json()["pan"]["deg"]
            await ptz.RelativeMove({"ProfileToken": h,
                                    "Translation": {"PanTilt": {"x": 3.0, "y": 0.0, "space": DEG_TRANS}},
                                    "Speed": {"PanTilt": {"x": 0.5, "y": 0.5}}})
            await idle(ptz, h)
            assert device.live.client.get(f"/heads/{h}").json()["pan"]["deg"] == pytest.approx(deg0 + 3.0, abs=0.06)
            # Home Assistant sends a zoom-only request with a zero PanTilt translation: nothing moves
            before = device.true_steps()
            await ptz.RelativeMove({"ProfileToken": h, "Translation": {"PanTilt": {"x": 0, "y": 0}, "Zoom": {"x": 0}}})
            await asyncio.sleep(0.2)
            assert device.true_steps() == before
    arun(body)


def test_continuous_move_stops_by_its_timeout_and_stop_stops_at_once(device):
    h = device.head

    async def body():
        async with services(device) as (cam, dev, media, ptz):
            await idle(ptz, h)
            start = device.true_steps()
            t0 = time.monotonic()
            await ptz.ContinuousMove({"ProfileToken": h, "Velocity": {"PanTilt": {"x": 0.25, "y": 0}},
                                      "Timeout": "PT0.4S"})
            st = await ptz.GetStatus({"ProfileToken": h})
            assert st.MoveStatus.PanTilt == "MOVING"
            await idle(ptz, h)                         # the dead-man stopped it: nobody sent Stop
            stopped_after = time.monotonic() - t0
            assert 0.35 < stopped_after < 2.0, stopped_after
            moved = device.true_steps()[0] - start[0]
            assert moved != 0
            await asyncio.sleep(0.3)
            assert device.true_steps()[0] - start[0] == moved       # and it stays stopped

            # degrees per second, the other way, no Timeout (DefaultPTZTimeout), then Stop
            p1 = device.true_steps()[0]
            await ptz.ContinuousMove({"ProfileToken": h, "Velocity": {"PanTilt": {"x": -8.0, "y": 0, "space": DEG_VEL}}})
            await asyncio.sleep(0.4)
            t_stop = time.monotonic()
            await ptz.Stop({"ProfileToken": h, "PanTilt": True, "Zoom": True})
            stop_call_s = time.monotonic() - t_stop
            after = device.true_steps()[0]
            await asyncio.sleep(0.4)
            assert abs(device.true_steps()[0] - after) < 60       # only the deceleration after the halt
            assert after < p1
            assert stop_call_s < 0.5
            assert (await ptz.GetStatus({"ProfileToken": h})).MoveStatus.PanTilt == "IDLE"

            with pytest.raises(Fault) as e:
                await ptz.ContinuousMove({"ProfileToken": h, "Velocity": {"PanTilt": {"x": 0.1, "y": 0}},
                                          "Timeout": "PT60S"})
            assert subcodes(e.value) == ["InvalidArgVal", "TimeoutNotSupported"]
            with pytest.raises(Fault) as e:
                await ptz.ContinuousMove({"ProfileToken": h, "Velocity": {"Zoom": {"x": 0.5}}})
            assert subcodes(e.value) == ["InvalidArgVal", "NoZoom"]
    arun(body)


def test_presets_and_home(device):
    h = device.head

    async def body():
        async with services(device) as (cam, dev, media, ptz):
            await ptz.AbsoluteMove({"ProfileToken": h, "Position": {"PanTilt": {"x": -0.2, "y": 0.3}}})
            await idle(ptz, h)
            here = device.true_steps()
            token = await ptz.SetPreset({"ProfileToken": h, "PresetName": "gate"})
            assert token == "gate"
            auto = await ptz.SetPreset({"ProfileToken": h})
            assert auto == "preset-1"
            presets = {p.token: p for p in await ptz.GetPresets({"ProfileToken": h})}
            assert set(presets) == {"gate", "preset-1"} and presets["gate"].Name == "gate"
            assert presets["gate"].PTZPosition.PanTilt.x == pytest.approx(-0.2, abs=1e-3)
            with pytest.raises(Fault) as e:
                await ptz.SetPreset({"ProfileToken": h, "PresetName": "gate"})
            assert subcodes(e.value) == ["InvalidArgVal", "PresetExist"]
            with pytest.raises(Fault) as e:
                await ptz.SetPreset({"ProfileToken": h, "PresetName": "../etc"})
            assert subcodes(e.value) == ["InvalidArgVal", "InvalidPresetName"]

            await ptz.GotoHomePosition({"ProfileToken": h})
            await idle(ptz, h)
            assert device.true_steps() == pytest.approx((0, 0), abs=0.5)
            await ptz.GotoPreset({"ProfileToken": h, "PresetToken": "gate"})
            await idle(ptz, h)
            assert device.true_steps() == pytest.approx(here, abs=0.5)

            await ptz.RemovePreset({"ProfileToken": h, "PresetToken": "gate"})
            await ptz.RemovePreset({"ProfileToken": h, "PresetToken": "preset-1"})
            assert await ptz.GetPresets({"ProfileToken": h}) == []
            with pytest.raises(Fault) as e:
                await ptz.GotoPreset({"ProfileToken": h, "PresetToken": "gate"})
            assert subcodes(e.value) == ["InvalidArgVal", "NoToken"]
            await asyncio.sleep(0.2)
            assert device.true_steps() == pytest.approx(here, abs=0.5)
    arun(body)


def test_what_home_assistant_does_at_setup_and_on_its_ptz_service(device):
    """Home Assistant's ONVIF integration, call for call (homeassistant/components/onvif/device.py): it lists
    only H264 profiles, so the device is configured with an H264 restream (``[onvif] stream_uri``)."""
    h = device.head
    device.onvif.device.stream_uri, device.onvif.device.stream_encoding = "rtsp://127.0.0.1:8554/{id}", "H264"

    async def body():
        from onvif.exceptions import ONVIFError
        cam = device.camera()
        try:
            await cam.update_xaddrs()
            assert (await cam.get_capabilities())["Media"]["XAddr"]
            dm = await cam.create_devicemgmt_service()
            assert (await dm.GetSystemDateAndTime()).UTCDateTime is not None
            assert (await dm.GetDeviceInformation()).Manufacturer == "pantilt"
            with pytest.raises(Fault) as e:               # HA tolerates exactly this wording
                await dm.GetNetworkInterfaces()
            assert "not implemented" in e.value.message
            media = await cam.create_media_service()
            assert (await media.GetServiceCapabilities()).SnapshotUri is True
            cam.get_definition("ptz")
            with pytest.raises(ONVIFError):                # no imaging service: HA carries on without it
                await cam.create_imaging_service()
            profiles = [p for p in await media.GetProfiles() if p.VideoEncoderConfiguration.Encoding == "H264"]
            assert [p.token for p in profiles] == [h]
            p = profiles[0]
            assert p.PTZConfiguration.DefaultRelativePanTiltTranslationSpace is not None
            assert p.PTZConfiguration.DefaultAbsolutePantTiltPositionSpace is not None
            ptz = await cam.create_ptz_service()
            assert await ptz.GetPresets(p.token) == []      # (HA passes the token positionally)
            req = media.create_type("GetStreamUri")
            req.ProfileToken = p.token
            req.StreamSetup = {"Stream": "RTP-Unicast", "Transport": {"Protocol": "RTSP"}}
            assert (await media.GetStreamUri(req)).Uri == f"rtsp://127.0.0.1:8554/{h}"

            # the onvif.ptz action: ContinuousMove, sleep continuous_duration, Stop
            start = device.true_steps()
            req = ptz.create_type("ContinuousMove")
            req.ProfileToken = p.token
            req.Velocity = {"PanTilt": {"x": -0.5, "y": 0.0}}
            await ptz.ContinuousMove(req)
            await asyncio.sleep(0.3)
            await ptz.Stop({"ProfileToken": p.token, "PanTilt": True, "Zoom": False})
            await idle(ptz, h)
            assert device.true_steps()[0] > start[0] + 50     # LEFT: positive pan steps on this FLIR head
            # RelativeMove and AbsoluteMove as HA sends them: with a Zoom and a Speed
            for mode, key, value in (("RelativeMove", "Translation", 0.05), ("AbsoluteMove", "Position", 0.1)):
                req = ptz.create_type(mode)
                req.ProfileToken = p.token
                setattr(req, key, {"PanTilt": {"x": value, "y": 0.0}, "Zoom": {"x": 0.0}})
                req.Speed = {"PanTilt": {"x": 0.5, "y": 0.5}, "Zoom": {"x": 0.5}}
                await getattr(ptz, mode)(req)
                await idle(ptz, h)
            lim = device.live.client.get(f"/heads/{h}").json()["limits"]["pan_steps"]
            assert device.true_steps()[0] == pytest.approx(round(lim[0] + (1 - 0.1) / 2 * (lim[1] - lim[0])), abs=0.5)
        finally:
            await cam.close()
    try:
        arun(body)
    finally:
        device.onvif.device.stream_uri, device.onvif.device.stream_encoding = None, "JPEG"


def test_what_frigate_does_for_ptz_and_autotracking(device):
    """Frigate's OnvifController, call for call (frigate/ptz/onvif.py): pick the PTZ profile, find the FOV
    space, build its RelativeMove from GetStatus's Position, move, check MoveStatus, stop, presets."""
    h = device.head

    async def body():
        cam = device.camera()
        try:
            await cam.update_xaddrs()
            media = await cam.create_media_service()
            cam.get_definition("ptz")
            profile = next(p for p in await media.GetProfiles() if p.VideoEncoderConfiguration and p.PTZConfiguration
                           and p.PTZConfiguration.DefaultContinuousPanTiltVelocitySpace is not None)
            configs = profile.PTZConfiguration
            ptz = await cam.create_ptz_service()
            request = ptz.create_type("GetConfigurationOptions")
            request.ConfigurationToken = profile.PTZConfiguration.token
            opts = await ptz.GetConfigurationOptions(request)
            fov_id = next(i for i, s in enumerate(opts.Spaces.RelativePanTiltTranslationSpace)
                          if "TranslationSpaceFov" in s["URI"])
            caps = await ptz.GetServiceCapabilities(ptz.create_type("GetServiceCapabilities"))
            assert caps._attr_1["MoveStatus"] == "true"
            status_request = ptz.create_type("GetStatus")
            status_request.ProfileToken = profile.token
            status = await ptz.GetStatus(status_request)
            move = ptz.create_type("RelativeMove")
            move.ProfileToken = profile.token
            move.Translation = status.Position
            move.Translation.PanTilt.space = opts.Spaces.RelativePanTiltTranslationSpace[fov_id]["URI"]
            if move["Translation"] is not None and "Zoom" in move["Translation"]:
                del move["Translation"]["Zoom"]
            move.Speed = configs.DefaultPTZSpeed
            fov = opts.Spaces.RelativePanTiltTranslationSpace[fov_id]
            assert (fov.XRange.Min, fov.XRange.Max, fov.YRange.Min, fov.YRange.Max) == (-1, 1, -1, 1)
            move.Speed = {"PanTilt": {"x": 1, "y": 1}}
            move.Translation.PanTilt.x, move.Translation.PanTilt.y = 0.2, -0.1
            before = device.true_steps()
            await ptz.RelativeMove(move)
            assert (await ptz.GetStatus(status_request)).MoveStatus.PanTilt == "MOVING"
            await idle(ptz, h)
            after = device.true_steps()
            assert after[0] < before[0] and after[1] < before[1]      # right (pan -) and down (tilt -), uncalibrated
            # manual PTZ buttons: ContinuousMove right, then Stop with PanTilt and Zoom
            cm = ptz.create_type("ContinuousMove")
            cm.ProfileToken = profile.token
            cm.Velocity = {"PanTilt": {"x": 0.5, "y": 0}}
            await ptz.ContinuousMove(cm)
            await asyncio.sleep(0.2)
            await ptz.Stop({"ProfileToken": profile.token, "PanTilt": True, "Zoom": True})
            await idle(ptz, h)
            await ptz.SetPreset({"ProfileToken": profile.token, "PresetName": "home"})
            presets = {(p.Name or f"preset {p['token']}").lower(): p["token"]
                       for p in await ptz.GetPresets({"ProfileToken": profile.token})}
            await ptz.GotoPreset({"ProfileToken": profile.token, "PresetToken": presets["home"]})
            await idle(ptz, h)
            await ptz.RemovePreset({"ProfileToken": profile.token, "PresetToken": "home"})
        finally:
            await cam.close()
    arun(body)
