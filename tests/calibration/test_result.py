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


def _set_t(key, t):
    return lambda r: [r[key][i].__setitem__(3, v) for i, v in enumerate(t)]


# Plausibility: each refusal names the field and the offending value.
@pytest.mark.parametrize("change, key, value", [
    (lambda r: r["K"][0].__setitem__(0, 1e308), "K", "1e+308"),
    (lambda r: r["K"][1].__setitem__(1, 0.0), "K", "fy=0.0"),
    (lambda r: r["K"][0].__setitem__(2, float("inf")), "K", "inf"),
    (lambda r: r["K"][0].__setitem__(2, 10 ** 400), "K", "too large"),
    (lambda r: r["K"][0].__setitem__(2, 5000.0), "K", "cx=5000.0"),
    (lambda r: r["K"][1].__setitem__(2, -400.0), "K", "cy=-400.0"),
    (lambda r: r["K"][0].__setitem__(1, 1e6), "K", "1000000.0"),
    (lambda r: r.update(image_size=[1280, 0]), "image_size", "[1280, 0]"),
    (lambda r: r.update(image_size=[1280.0, 960]), "image_size", "1280.0"),
    (lambda r: r.update(image_size=[10 ** 400, 960]), "image_size", "image_size"),
    (lambda r: r["dist"].__setitem__(0, 1e308), "dist[0]", "1e+308"),
    (lambda r: r["dist"].__setitem__(4, -250.0), "dist[4]", "-250.0"),
    (lambda r: r["dist"].__setitem__(2, 3.0), "dist[2]", "3.0"),
    (lambda r: r["dist"].__setitem__(1, float("nan")), "dist[1]", "nan"),
    (lambda r: r["pan"].update(scale=1e308), "pan.scale", "1e+308"),
    (lambda r: r["pan"].update(scale=-0.5), "pan.scale", "-0.5"),
    (lambda r: r["tilt"].update(scale=1e-9), "tilt.scale", "1e-09"),
    (lambda r: r["tilt"].update(scale=float("inf")), "tilt.scale", "inf"),
    (lambda r: r["pan"].update(offset=float("nan")), "pan.offset", "nan"),
    (lambda r: r["tilt"].update(offset=1e308), "tilt.offset", "1e+308"),
    (_set_t("T_base_world", [1e308, 0.0, 0.0]), "T_base_world", "1e+308"),
    (_set_t("T_base_world", [1500.0, 0.0, 0.0]), "T_base_world", "1500.0"),
    (_set_t("T_tilt_cam", [0.0, 0.0, 1.5]), "T_tilt_cam", "1.5"),
    (lambda r: r["T_tilt_cam"][1].__setitem__(3, float("inf")), "T_tilt_cam", "inf"),
    (lambda r: r["T_tilt_cam"][0].__setitem__(0, r["T_tilt_cam"][0][0] + 1e-4), "T_tilt_cam", "R R^T"),
    (lambda r: r.update(T_base_world=np.diag([-1.0, -1.0, -1.0, 1.0]).tolist()), "T_base_world", "det = -1"),
    (lambda r: r["T_base_world"][3].__setitem__(3, 2.0), "T_base_world", "[0.0, 0.0, 0.0, 2.0]"),
    (lambda r: r.update(tilt_axis_offset=1e308), "tilt_axis_offset", "1e+308"),
    (lambda r: r.update(tilt_axis_skew=float("-inf")), "tilt_axis_skew", "-inf"),
])
def test_implausible_values_are_refused_naming_field_and_value(result, change, key, value, tmp_path):
    bad = copy.deepcopy(result)
    change(bad)
    with pytest.raises(ConfigError) as e:
        validate_result(bad)
    assert e.value.key == key
    assert f"'{key}'" in str(e.value) and value in str(e.value), str(e.value)
    # model_from_result (the service's pointing, `pantilt point`) refuses it through the same check
    with pytest.raises(ConfigError) as e2:
        model_from_result(bad)
    assert e2.value.key == key
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(bad))   # NaN/Infinity as Python's json writes them
    with pytest.raises(ConfigError) as e3:
        read_result(path)
    assert e3.value.key == key


@pytest.mark.parametrize("change", [
    lambda r: r.update(dist=[-0.42, 0.23, 0.001, -0.0005, -0.07]),                  # wide angle, 5 terms
    lambda r: r.update(dist=[15.2, -8.1, 0.0, 0.0, 3.3, 15.6, -6.9, 4.2]),         # OpenCV rational model
    lambda r: r.update(dist=[-0.08, 0.03, 0.0, 0.0]),
    lambda r: r["pan"].update(scale=-8.976e-4),                                    # a reversed axis
    lambda r: r["tilt"].update(scale=2.0e-6, offset=-3.5),
    lambda r: r["K"][0].__setitem__(2, -100.0),                                    # off-centre: within the margin
    lambda r: r["K"][0].__setitem__(0, 60000.0),                                   # telephoto
    _set_t("T_base_world", [-350.0, 820.0, 12.0]),
    _set_t("T_tilt_cam", [0.3, -0.2, 0.5]),
])
def test_plausible_but_unusual_values_pass(result, change):
    r = copy.deepcopy(result)
    change(r)
    validate_result(r)
    model_from_result(r)
