"""The result file of spec section 4: exact fields, validation naming the field, atomic files."""

import copy
import json
import os

import numpy as np
import pytest

from calibration.errors import ConfigError
from calibration.result import (FORMAT, model_from_result, read_result, result_from_model, validate_result,
                                write_result)
from drivers.sim.rig import load_rig
from tests.conftest import RIGS

SPEC_FIELDS = ["format", "head", "created", "image_size", "K", "dist", "pan", "tilt", "T_tilt_cam",
               "T_base_world", "rms_px", "stations", "method"]


@pytest.fixture()
def result():
    m = load_rig(RIGS / "ptu-d46.toml").model().copy(tilt_axis_offset=0.004, tilt_axis_skew=-0.001)
    return result_from_model(m, head="ptu1", rms_px=0.21, stations=23, axis_model="extended",
                             model_check={"ok": True, "rms_px": 0.21, "expected_px": 0.2, "message": "fine"})


def test_spec_shape_exactly(result):
    for key in SPEC_FIELDS:
        assert key in result
    assert result["format"] == FORMAT == "pantilt-calibration/1"
    assert result["head"] == "ptu1" and result["method"] == "joint" and result["stations"] == 23
    assert result["created"].endswith("Z") and len(result["created"]) == len("2026-12-13T10:00:00Z")
    assert result["image_size"] == [1280, 960]
    assert np.array(result["K"]).shape == (3, 3) and len(result["dist"]) == 5
    assert set(result["pan"]) == {"scale", "offset"} and set(result["tilt"]) == {"scale", "offset"}
    for key in ("T_tilt_cam", "T_base_world"):
        T = result[key]
        assert isinstance(T, list) and len(T) == 4 and all(len(r) == 4 for r in T) and T[3] == [0, 0, 0, 1]
    json.dumps(result, allow_nan=False)   # plain JSON types only


def test_model_round_trip(result):
    m = model_from_result(result)
    truth = load_rig(RIGS / "ptu-d46.toml").model()
    assert np.allclose(m.K, truth.K) and np.allclose(m.T_tilt_cam, truth.T_tilt_cam)
    assert m.pan_scale == truth.pan_scale and m.tilt_axis_offset == 0.004 and m.tilt_axis_skew == -0.001
    # A result without the extras is still a model (the paper's axes).
    bare = {k: result[k] for k in SPEC_FIELDS}
    assert model_from_result(bare).tilt_axis_offset == 0.0


@pytest.mark.parametrize("change, key", [
    (lambda r: r.update(format="pantilt-calibration/2"), "format"),
    (lambda r: r.pop("T_base_world"), "T_base_world"),
    (lambda r: r["K"][0].__setitem__(0, -1100.0), "K"),
    (lambda r: r.update(K=[[1, 0], [0, 1]]), "K"),
    (lambda r: r["T_tilt_cam"][0].__setitem__(0, 2.0), "T_tilt_cam"),
    (lambda r: r.update(T_base_world=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]), "T_base_world"),
    (lambda r: r.update(T_tilt_cam=np.eye(4)[:3].tolist()), "T_tilt_cam"),
    (lambda r: r["pan"].update(scale="fast"), "pan.scale"),
    (lambda r: r["tilt"].update(scale=0.0), "tilt.scale"),
    (lambda r: r.update(dist=[0.1, 0.2]), "dist"),
    (lambda r: r.update(image_size=[1280]), "image_size"),
    (lambda r: r.update(created="yesterday"), "created"),
    (lambda r: r.update(rms_px=-1.0), "rms_px"),
    (lambda r: r.update(stations=2.5), "stations"),
    (lambda r: r.update(axis_model="fancy"), "axis_model"),
])
def test_validation_names_the_field(result, change, key):
    bad = copy.deepcopy(result)
    change(bad)
    with pytest.raises(ConfigError) as e:
        validate_result(bad)
    assert e.value.key == key
    assert key.split(".")[0] in str(e.value)


def test_write_is_atomic_and_read_validates(tmp_path, result):
    path = tmp_path / "cal.json"
    write_result(path, result)
    assert read_result(path) == result
    assert [p.name for p in tmp_path.iterdir()] == ["cal.json"]     # no temp file left behind
    # A refused result leaves the old file untouched.
    bad = dict(result, format="nope")
    with pytest.raises(ConfigError):
        write_result(path, bad)
    assert read_result(path) == result
    # An unserialisable value fails before replacing the file, and cleans up (NaN is written as null:
    # see the next test).
    with pytest.raises(TypeError):
        write_result(path, dict(result, extra=object()))
    assert read_result(path) == result and len(os.listdir(tmp_path)) == 1
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        read_result(tmp_path / "broken.json")
    with pytest.raises(ConfigError, match="does not exist"):
        read_result(tmp_path / "missing.json")


def test_an_undetermined_uncertainty_is_written_as_null_not_lost(tmp_path, result):
    # after a whole run, a NaN standard deviation must not make the write fail
    r = copy.deepcopy(result)
    r["uncertainty"] = {"pan_scale": float("nan"), "tilt_scale": np.float64(1e-7), "fx": np.array([np.inf])}
    path = tmp_path / "cal.json"
    write_result(path, r)
    back = json.loads(path.read_text())
    assert back["uncertainty"] == {"pan_scale": None, "tilt_scale": 1e-7, "fx": [None]}
    assert read_result(path)["K"] == result["K"]
