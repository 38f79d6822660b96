"""What the ONVIF device now takes from the core: a move's Speed reaches the unit (the simulator's own
speed setting is read), a Pelco-D head moves anyway and says it can't, and the media profiles give
the camera's image size before any calibration (they said 0 x 0).
"""

from __future__ import annotations

import time

import pytest
from zeep.exceptions import Fault

from tests.onvif.conftest import NS, arun, fault_codes
from tests.onvif.test_client import idle, services, subcodes

DEG_POS = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/SphericalPositionSpaceDegrees"


def test_profiles_give_the_cameras_image_size_before_any_calibration(onvif_factory):
    dev = onvif_factory()        # a camera, no calibration
    assert dev.control.head_info(dev.head).calibration is None
    size = (dev.sim.rig.camera.width, dev.sim.rig.camera.height)

    async def body():
        async with services(dev) as (cam, _, media, _):
            (p,) = await media.GetProfiles()
            res = p.VideoEncoderConfiguration.Resolution
            assert (res.Width, res.Height) == size
            b = p.VideoSourceConfiguration.Bounds
            assert (b.width, b.height) == size
            (src,) = await media.GetVideoSources()
            assert (src.Resolution.Width, src.Resolution.Height) == size
    arun(body)
    assert dev.control.head_info(dev.head).image_size == size     # kept: head_info no longer waits for it


def test_a_speed_sets_the_units_position_move_speed(onvif_factory):
    dev = onvif_factory(camera=False)
    h = dev.head
    axes = dev.sim.sim.engine.axes
    top = dev.control.head_info(h).max_speed_deg_s
    deg_per_step = dev.control.head_info(h).pan_deg_per_step

    async def body():
        async with services(dev) as (cam, _, _, ptz):
            await ptz.AbsoluteMove({"ProfileToken": h, "Position": {"PanTilt": {"x": 5.0, "y": -2.0, "space": DEG_POS}},
                                    "Speed": {"PanTilt": {"x": 0.25, "y": 0.5}}})
            assert (axes["pan"].desired_speed, axes["tilt"].desired_speed) == \
                (round(0.25 * top / deg_per_step), round(0.5 * top / deg_per_step))
            await idle(ptz, h)
            assert dev.true_steps() == pytest.approx((round(5.0 / deg_per_step), round(-2.0 / deg_per_step)), abs=0.5)
            before = dev.true_steps()
            with pytest.raises(Fault) as e:     # GenericSpeedSpace is 0..1
                await ptz.RelativeMove({"ProfileToken": h, "Translation": {"PanTilt": {"x": 0.1, "y": 0}},
                                        "Speed": {"PanTilt": {"x": 1.5, "y": 0.5}}})
            assert subcodes(e.value) == ["InvalidArgVal", "InvalidSpeed"]
            time.sleep(0.2)
            assert dev.true_steps() == before and axes["pan"].desired_speed == round(0.25 * top / deg_per_step)
    arun(body)


def test_a_pelco_head_moves_at_its_own_speed_and_the_response_says_so(onvif_factory):
    dev = onvif_factory("pelco-d", camera=False)
    status, root = dev.soap(f'<tptz:AbsoluteMove><tptz:ProfileToken>{dev.head}</tptz:ProfileToken><tptz:Position>'
                            f'<tt:PanTilt x="3.0" y="1.0" space="{DEG_POS}"/></tptz:Position>'
                            '<tptz:Speed><tt:PanTilt x="0.5" y="0.5"/></tptz:Speed></tptz:AbsoluteMove>')
    assert status == 200, fault_codes(root)
    sp = root.find("s:Header/pt:Speed", NS)
    assert sp is not None and sp.get("applied") == "false" and "Pelco-D" in sp.text
    dev.live.wait_idle(dev.head)
    assert dev.true_steps() == pytest.approx((300, 100), abs=0.5)
