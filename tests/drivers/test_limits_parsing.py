"""Configured limits are read by one parser for every protocol (Pelco-D's and VISCA's ``limits``, the
FLIR's ``user_limits``): the same refusal, naming the same key, whichever driver gets them."""

from __future__ import annotations

import pytest

from drivers.errors import ConfigError
from drivers.flir_ptu.unit import FlirPtuUnit
from drivers.pelco_d.unit import PelcoDUnit
from drivers.transport import Transport
from drivers.unit import Limits
from drivers.visca.unit import ViscaUnit

UNITS = {
    "pelco-d": (lambda t, lim: PelcoDUnit(t, limits=lim), "limits"),
    "visca": (lambda t, lim: ViscaUnit(t, limits=lim), "limits"),
    "flir-ptu": (lambda t, lim: FlirPtuUnit(t, user_limits=lim), "user_limits"),
}


@pytest.fixture(scope="module")
def port():
    return Transport("socket://127.0.0.1:9", timeout=0.1)     # never opened: only the options are read


@pytest.mark.parametrize("protocol", sorted(UNITS))
@pytest.mark.parametrize("pan, refusal", [
    ([5, 1], "{key}.pan is inverted or empty: 5 is not below 1"),
    ([0.5, 10], "{key}.pan must be whole step counts [min, max], not [0.5, 10]"),
    ([True, 10], "{key}.pan must be whole step counts [min, max], not [True, 10]"),
    ([1, 2, 3], "{key}.pan must be [min, max] in steps, not [1, 2, 3]"),
])
def test_bad_limits_get_one_refusal_on_every_protocol(port, protocol, pan, refusal):
    build, key = UNITS[protocol]
    with pytest.raises(ConfigError) as e:
        build(port, {"pan": pan, "tilt": [-100, 100]})
    assert str(e.value) == refusal.format(key=key) and e.value.key == f"{key}.pan"


@pytest.mark.parametrize("protocol", ["pelco-d", "visca"])
def test_a_misspelt_axis_is_refused_and_good_limits_are_taken(port, protocol):
    build, _ = UNITS[protocol]
    with pytest.raises(ConfigError, match=r"unknown key 'limits\.pna'"):
        build(port, {"pna": [-100, 100]})
    unit = build(port, {"pan": [-100, 100], "tilt": [-50, 60]})
    assert unit.limits() == Limits(pan=(-100, 100), tilt=(-50, 60))
