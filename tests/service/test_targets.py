"""POST /targets/triangulate and /targets/look on the real app, two simulated heads over TCP in one world.

The heads: drivers/sim/rigs/ptu-d46.toml (FLIR) and pelco-d-side.toml (Pelco-D, 40 deg round the same
board). Each rig's truth is uploaded as its head's active calibration; pixels are the truth's
projections at the steps the simulators really stand at.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from calibration import synthetic_heads as sh
from calibration import triangulation as tr
from calibration.result import result_from_model
from drivers.sim.rig import load_rig
from tests.conftest import RIGS
from tests.harness import Sim

TOKENS = {"adm-tok": "admin", "op-tok": "operator", "view-tok": "viewer"}
ADMIN = {"Authorization": "Bearer adm-tok"}
OPERATOR = {"Authorization": "Bearer op-tok"}
VIEWER = {"Authorization": "Bearer view-tok"}
X = [0.55, 0.45, -0.7]        # between the heads and the board, off it


@pytest.fixture(scope="module")
def rigs():
    return {"ptu": load_rig(RIGS / "ptu-d46.toml"), "side": load_rig(RIGS / "pelco-d-side.toml")}


@pytest.fixture(scope="module")
def two(rigs, module_harness):
    """One service for the module: every test reads where the heads really are, none relies on another's."""
    sims = [module_harness.sim(rig=RIGS / name, camera=False) for name in ("ptu-d46.toml", "pelco-d-side.toml")]
    # two more heads configured on a port nothing answers: their positions are never known; "bare" is
    # not calibrated either
    lost = Sim(None, "socket://127.0.0.1:9", None, rigs["side"])
    stack = module_harness.stack(sims=sims + [lost, lost], tokens=TOKENS, ids=["ptu", "side", "lost", "bare"],
                                 wait=False)
    live = stack.live
    live.sims = dict(zip(("ptu", "side"), sims))
    live.rigs = rigs
    for hid in ("ptu", "side"):
        live.wait_connected(hid)
    # ptu's calibration with its covariance, side's without: both kinds of uncertainty
    cov = sh.calibration_covariance(rigs["ptu"].model(), rigs["ptu"].board)
    for hid, extra in (("ptu", {"covariance": sh.covariance_field(cov)}), ("side", {}), ("lost", {})):
        res = result_from_model(live.rigs["side" if hid == "lost" else hid].model(), head=hid, rms_px=0.2,
                                stations=20, **extra)
        r = live.client.put(f"/heads/{hid}/calibration", content=json.dumps(res, default=_np),
                            headers={**ADMIN, "Content-Type": "application/json"})
        assert r.status_code == 200, r.text
    return live


def _np(x):
    return x.tolist() if isinstance(x, np.ndarray) else x.item()


def _true_steps(live, hid):
    return np.array(live.sims[hid].sim.head.steps(time.monotonic()), float)


def _truth_pixel(live, hid, world, steps=None):
    st = _true_steps(live, hid) if steps is None else np.asarray(steps, float)
    return tr.pixels_at_steps(live.rigs[hid].model(), np.asarray(world, float)[None], st)[0]


def _floor_px(rig):
    """Half a step on each axis seen through the lens: the best whole steps can centre a point."""
    f = rig.camera.K[0, 0]
    return float(np.hypot(0.5 * rig.head.pan_scale * f, 0.5 * rig.head.tilt_scale * f))


def test_look_brings_the_point_to_every_principal_point_and_triangulate_finds_it(two):
    c = two.client
    r = c.post("/targets/look", json={"world": X, "heads": ["ptu", "side"]}, headers=OPERATOR)
    assert r.status_code == 202, r.text
    body = r.json()
    assert body["world"] == X and [h["head"] for h in body["heads"]] == ["ptu", "side"]
    assert all(h["accepted"] and h["error"] is None for h in body["heads"])
    for hid in ("ptu", "side"):
        two.wait_idle(hid)
    for h in body["heads"]:
        steps = _true_steps(two, h["head"])
        assert (steps == [h["pan"]["steps"], h["tilt"]["steps"]]).all()
        rig = two.rigs[h["head"]]
        miss = np.linalg.norm(_truth_pixel(two, h["head"], X) - rig.camera.K[:2, 2])
        assert miss <= _floor_px(rig) + 1e-6, (h["head"], miss, _floor_px(rig))

    # the pixels each head's image shows the point at (off centre after a nudge), at their current steps
    c.post("/heads/ptu/move", json={"pan_steps": 40, "tilt_steps": 20, "relative": True}, headers=OPERATOR)
    two.wait_idle("ptu")
    obs = [{"head": hid, "pixel": _truth_pixel(two, hid, X).tolist()} for hid in ("ptu", "side")]
    r = c.post("/targets/triangulate", json={"observations": obs}, headers=VIEWER)
    assert r.status_code == 200, r.text
    t = r.json()
    assert np.linalg.norm(np.array(t["world"]) - X) < 1e-6
    assert list(t)[:4] == ["world", "covariance", "residuals_px", "method"]
    assert max(t["residuals_px"]) < 1e-4 and t["heads"] == ["ptu", "side"]
    assert t["calibration_uncertainty"] == ["covariance", "none"]
    assert t["sigma_px"] == [1.0, 1.0]   # a detection's noise, not the calibration's 0.14 px
    assert [o["sigma_from"] for o in t["observations"]] == ["detection", "detection"]
    assert [o["steps_from"] for o in t["observations"]] == ["current", "current"]
    assert [o["pan_steps"] for o in t["observations"]] == [int(_true_steps(two, h)[0]) for h in ("ptu", "side")]
    C = np.array(t["covariance"])
    assert np.all(np.linalg.eigvalsh(C) > 0) and 1e-5 < np.sqrt(np.trace(C)) < 0.01
    assert np.trace(np.array(t["covariance_calibration"])) > 0

    # an image taken elsewhere: its steps given, the head need not be there
    elsewhere = [-150, 60]
    px = _truth_pixel(two, "ptu", X, elsewhere)
    obs[0] = {"head": "ptu", "pixel": px.tolist(), "pan_steps": elsewhere[0], "tilt_steps": elsewhere[1]}
    t = c.post("/targets/triangulate", json={"observations": obs, "sigma_px": 1.5}, headers=VIEWER).json()
    assert np.linalg.norm(np.array(t["world"]) - X) < 1e-6
    assert t["observations"][0]["steps_from"] == "given" and t["sigma_px"] == [1.5, 1.5]
    assert [o["sigma_from"] for o in t["observations"]] == ["given", "given"]
    obs[1] = {**obs[1], "pixel_source": "click"}
    t = c.post("/targets/triangulate", json={"observations": obs}, headers=VIEWER).json()
    assert t["sigma_px"] == [1.0, 3.0] and [o["sigma_from"] for o in t["observations"]] == ["detection", "click"]


def test_pixels_with_a_good_detectors_noise_are_triangulated_not_refused(two):
    """Issue 24: without sigma_px the service assumed the calibration's corner noise (0.14 px here), so
    pixels with 0.5 px of noise were refused as rays that miss 70 % of the time; a detection's default
    takes them, and the estimate still lands within its reported uncertainty."""
    c = two.client
    target = [0.7, 0.5, -0.5]
    clean = {h: _truth_pixel(two, h, target) for h in ("ptu", "side")}
    rng = np.random.default_rng(24)
    refused, inside = 0, 0
    n = 40
    for _ in range(n):
        obs = [{"head": h, "pixel": (clean[h] + rng.normal(0.0, 0.5, 2)).tolist()} for h in ("ptu", "side")]
        r = c.post("/targets/triangulate", json={"observations": obs}, headers=VIEWER)
        if r.status_code == 422 and r.json()["error"] == "pointing":
            refused += 1
            continue
        assert r.status_code == 200, r.text
        t = r.json()
        e = np.array(t["world"]) - target
        inside += float(e @ np.linalg.solve(np.array(t["covariance"]), e)) < 14.2   # chi-square 3 dof, 99.7 %
    assert refused <= 1, f"{refused} of {n} refused"
    assert inside >= n - refused - 1


def test_triangulate_refusals_name_the_head(two):
    c = two.client
    good = [{"head": h, "pixel": _truth_pixel(two, h, [0.7, 0.5, -0.5]).tolist()} for h in ("ptu", "side")]
    assert all(np.isfinite(o["pixel"]).all() for o in good)

    def post(obs, **kw):
        return c.post("/targets/triangulate", json={"observations": obs, **kw}, headers=VIEWER)
    r = post([good[0], {"head": "nobody", "pixel": [1, 2]}])
    assert r.status_code == 404 and "nobody" in r.json()["detail"]
    r = post([good[0], {"head": "lost", "pixel": [600, 400]}])
    assert r.status_code == 503 and r.json()["error"] == "unavailable" and "head lost" in r.json()["detail"]
    r = post([good[0], {"head": "side", "pixel": good[1]["pixel"], "pan_steps": 3}])
    assert r.status_code == 422 and r.json()["key"] == "pan_steps" and "side" in r.json()["detail"]
    assert post(good[:1]).status_code == 422
    assert post(good, sigma_px=-1).status_code == 422
    nan = json.dumps({"observations": [{**good[0], "pixel": [float("nan"), 1.0]}, good[1]]})
    r = c.post("/targets/triangulate", content=nan, headers={**VIEWER, "Content-Type": "application/json"})
    assert r.status_code == 422
    r = post([good[0], {"head": "bare", "pixel": [600, 400]}])
    assert r.status_code == 409 and r.json()["error"] == "no_calibration" and "head bare" in r.json()["detail"]
    assert post(good, pixel_source="tap").status_code == 422
    # 8 px off the epipolar line at a detection's 1 px: the rays miss each other
    off = [good[0], {"head": "side", "pixel": (np.array(good[1]["pixel"]) + [0.0, 8.0]).tolist()}]
    r = post(off)
    assert r.status_code == 422 and r.json()["error"] == "pointing"
    assert "ptu and side miss each other" in r.json()["detail"]
    assert post(off, sigma_px=5.0).status_code == 200
    assert post(off, pixel_source="click").status_code == 200       # within a click's noise
    # a pixel outside the image
    r = post([good[0], {"head": "side", "pixel": [5000, 10]}])
    assert r.status_code == 422 and "head side" in r.json()["detail"]
    # the same head twice: one camera centre, no depth
    other = _true_steps(two, "ptu") + [30, 0]
    again = {"head": "ptu", "pixel": _truth_pixel(two, "ptu", [0.7, 0.5, -0.5], other).tolist(),
             "pan_steps": int(other[0]), "tilt_steps": int(other[1])}
    r = post([good[0], again])
    assert r.status_code == 422 and "rays of head ptu are nearly parallel" in r.json()["detail"]


def test_roles_and_a_look_that_names_an_unknown_head_moves_nobody(two):
    c = two.client
    before = {h: _true_steps(two, h) for h in ("ptu", "side")}
    obs = [{"head": h, "pixel": _truth_pixel(two, h, [0.7, 0.5, -0.5]).tolist()} for h in ("ptu", "side")]
    assert c.post("/targets/triangulate", json={"observations": obs}).status_code == 401
    assert c.post("/targets/look", json={"world": X, "heads": ["ptu"]}, headers=VIEWER).status_code == 403
    r = c.post("/targets/look", json={"world": X, "heads": ["ptu", "nobody"]}, headers=OPERATOR)
    assert r.status_code == 404 and "nobody" in r.json()["detail"]
    assert c.post("/targets/look", json={"world": X, "heads": ["ptu", "ptu"]}, headers=OPERATOR).status_code == 422
    assert c.post("/targets/look", json={"world": X, "heads": []}, headers=OPERATOR).status_code == 422
    assert c.post("/targets/look", json={"world": [0, 0], "heads": ["ptu"]}, headers=OPERATOR).status_code == 422
    time.sleep(0.3)
    for h in ("ptu", "side"):
        assert (_true_steps(two, h) == before[h]).all()


def test_look_answers_per_head_when_one_cannot(two):
    c = two.client
    # behind the FLIR head: beyond its pan limits (+-159 deg) on both branches; the Pelco head turns to it
    P = [0.8, 0.35, -3.2]
    before = _true_steps(two, "ptu")
    r = c.post("/targets/look", json={"world": P, "heads": ["ptu", "side", "lost"]}, headers=OPERATOR)
    assert r.status_code == 202, r.text
    by = {h["head"]: h for h in r.json()["heads"]}
    assert by["side"]["accepted"] and by["side"]["error"] is None
    assert not by["ptu"]["accepted"] and by["ptu"]["error"] in ("pointing", "limit")
    assert "limits" in by["ptu"]["detail"]
    # the head that is not connected refuses in its own way, and the others still answer
    assert not by["lost"]["accepted"] and by["lost"]["error"] in ("unavailable", "timeout"), by["lost"]
    two.wait_idle("side")
    assert (_true_steps(two, "ptu") == before).all()
    rig = two.rigs["side"]
    assert np.linalg.norm(_truth_pixel(two, "side", P) - rig.camera.K[:2, 2]) <= _floor_px(rig) + 1e-6
    # move false: the answer without a move
    r = c.post("/targets/look", json={"world": X, "heads": ["side"], "move": False}, headers=OPERATOR)
    assert r.status_code == 202 and r.json()["heads"][0]["accepted"]
    time.sleep(0.3)
    assert np.linalg.norm(_truth_pixel(two, "side", P) - rig.camera.K[:2, 2]) <= _floor_px(rig) + 1e-6


def test_a_late_or_repeated_look_moves_nobody(two):
    from pantilt_service.auth import Principal
    from pantilt_service.core.commands import Look, Meta, Observation, Triangulate
    from pantilt_service.core.errors import Expired, Forbidden
    control = two.app.state.control
    op, viewer = Principal("operator", "op-test"), Principal("viewer", "v-test")
    before = {h: _true_steps(two, h) for h in ("ptu", "side")}
    target = (0.9, 0.3, -0.6)
    with pytest.raises(Expired):
        control.execute_sync(None, Look(target, ("ptu", "side")), op, Meta(expires_at=time.time() - 1))
    with pytest.raises(Forbidden):
        control.execute_sync(None, Look(target, ("ptu", "side")), viewer)
    from calibration.reposition import solve
    seen = {h: solve(two.rigs[h].model(), np.array(target)) for h in ("ptu", "side")}
    obs = tuple(Observation(h, tuple(_truth_pixel(two, h, target, [s.pan_steps, s.tilt_steps])), s.pan_steps,
                            s.tilt_steps) for h, s in seen.items())
    got = control.execute_sync(None, Triangulate(obs), viewer).result["world"]
    assert np.linalg.norm(np.array(got) - target) < 1e-6
    time.sleep(0.3)
    for h in ("ptu", "side"):
        assert (_true_steps(two, h) == before[h]).all()
    # a request id is each head's: the first look moves both, the same id again moves neither
    first = control.execute_sync(None, Look(target, ("ptu", "side")), op, Meta(request_id="look-1"))
    assert all(h.outcome is not None and h.outcome.accepted for h in first.heads)
    for h in ("ptu", "side"):
        two.wait_idle(h)
    there = {h: _true_steps(two, h) for h in ("ptu", "side")}
    again = control.execute_sync(None, Look((0.2, 0.2, -0.5), ("ptu", "side")), op, Meta(request_id="look-1"))
    assert [h.error for h in again.heads] == ["duplicate", "duplicate"]
    time.sleep(0.3)
    for h in ("ptu", "side"):
        assert (_true_steps(two, h) == there[h]).all()


def test_ray_shows_one_heads_pixel_in_the_other_and_where_to_look(two):
    from calibration.reposition import solve
    c = two.client
    target = np.array([0.6, 0.55, -0.4])
    sa = solve(two.rigs["ptu"].model(), target, np.array([500.0, 400.0]))
    st_a = [sa.pan_steps, sa.tilt_steps]
    pa = _truth_pixel(two, "ptu", target, st_a)
    body = {"head": "ptu", "pixel": pa.tolist(), "pan_steps": st_a[0], "tilt_steps": st_a[1], "heads": ["side", "bare"],
            "near": 0.3, "far": 6.0, "samples": 200}
    r = c.post("/targets/ray", json=body, headers=VIEWER)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["pan_steps"] == st_a[0] and len(out["heads"]) == 2
    side, bare = out["heads"]
    assert bare["error"] == "no_calibration" and "bare" in bare["detail"]
    # the ray passes the target, and in side's image the curve passes the target's pixel there
    o, d = np.array(out["origin"]), np.array(out["direction"])
    assert np.linalg.norm(np.cross(target - o, d)) < 1e-6
    pts = np.array([p for p in side["curve"] if p is not None])
    pb = _truth_pixel(two, "side", target, [side["pan_steps"], side["tilt_steps"]])
    seg_a, seg_b = pts[:-1], pts[1:]
    t = np.clip(np.einsum("ni,ni->n", pb - seg_a, seg_b - seg_a) / np.einsum("ni,ni->n", seg_b - seg_a, seg_b - seg_a),
                0, 1)
    assert np.min(np.linalg.norm(seg_a + t[:, None] * (seg_b - seg_a) - pb, axis=1)) < 0.5
    assert side["camera_world"] == pytest.approx(sh.camera_centre_world(two.rigs["side"].model(), side["pan_steps"],
                                                                        side["tilt_steps"]).tolist())
    aim = np.array(side["aim"])
    assert np.linalg.norm(np.cross(aim - o, d)) < 1e-6 and 0.3 <= np.dot(aim - o, d) <= 6.0
    assert c.post("/targets/ray", json={**body, "near": 7.0}, headers=VIEWER).status_code == 422
    assert c.post("/targets/ray", json={**body, "heads": ["nobody"]}, headers=VIEWER).status_code == 404
