"""The ONVIF device driven by onvif-zeep-async (what Home Assistant and Frigate use) on a simulated FLIR head.

Positions are checked against the simulator's own step counters (``true_steps``), not against
what the service reports, and MoveStatus against them too: IDLE only once the head has stopped.
"""

from __future__ import annotations

import asyncio
import time

import httpx
import pytest
from zeep.exceptions import Fault

from tests.onvif.conftest import arun

FOV = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/TranslationSpaceFov"
DEG_POS = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/SphericalPositionSpaceDegrees"
DEG_TRANS = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/SphericalTranslationSpaceDegrees"
DEG_VEL = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/VelocitySpaceDegrees"


async def services(dev):
    cam = dev.camera()
    await cam.update_xaddrs()
    return cam, await cam.create_devicemgmt_service(), await cam.create_media_service(), await cam.create_ptz_service()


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
        cam, dev, media, ptz = await services(device)
        try:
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
            assert p.VideoEncoderConfiguration.Resolution.Width == device.sim.rig.camera.width
            assert p.VideoEncoderConfiguration.Resolution.Height == device.sim.rig.camera.height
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
        finally:
            await cam.close()
    arun(body)


def test_snapshot_uri_is_fetched_as_a_jpeg_and_the_stream_uri_names_the_head(device):
    async def body():
        cam, dev, media, ptz = await services(device)
        try:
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
        finally:
            await cam.close()
    arun(body)


def test_absolute_moves_land_on_target_and_move_status_is_idle_only_once_stopped(device):
    h = device.head
    lim = device.live.client.get(f"/heads/{h}").json()["limits"]

    async def body():
        cam, dev, media, ptz = await services(device)
        try:
            await ptz.AbsoluteMove({"ProfileToken": h, "Position": {"PanTilt": {"x": 0.3, "y": -0.2}}})
            target = (round(lim["pan_steps"][0] + 1.3 / 2 * 6180), round(lim["tilt_steps"][0] + 0.8 / 2 * 1511))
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
            assert saw_moving        # 927 steps at 3000 steps/s: the first status after the move says MOVING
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
            assert device.true_steps()[0] == pytest.approx(round(lim["pan_steps"][0] + 0.5 * 6180), abs=0.5)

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
        finally:
            await cam.close()
    arun(body)


def test_relative_moves_in_generic_and_degree_spaces(device):
    h = device.head

    async def body():
        cam, dev, media, ptz = await services(device)
        try:
            await idle(ptz, h)
            p0, t0 = device.true_steps()
            await ptz.RelativeMove({"ProfileToken": h, "Translation": {"PanTilt": {"x": -0.05, "y": 0.02}}})
            await idle(ptz, h)
            assert device.true_steps() == pytest.approx((p0 - round(0.05 * 6180), t0 + round(0.02 * 1511)), abs=0.5)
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
        finally:
            await cam.close()
    arun(body)


def test_continuous_move_stops_by_its_timeout_and_stop_stops_at_once(device):
    h = device.head

    async def body():
        cam, dev, media, ptz = await services(device)
        try:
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
        finally:
            await cam.close()
    arun(body)


def test_presets_and_home(device):
    h = device.head

    async def body():
        cam, dev, media, ptz = await services(device)
        try:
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
        finally:
            await cam.close()
    arun(body)
