"""Following a moving target (issue 21, spec section 12) on the real app, over real sockets, against the simulator.

One service for the module with two simulated FLIR heads (the half-size rig: 640x480): ``ptu1``
calibrated with its true model, ``ptu2`` without a calibration. The error is measured in the images the
camera renders (the service's own snapshots) by OpenCV's ArUco detector with its default settings, not
by the tracker's code; external detections are made from the simulator's truth.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from drivers.sim.simulator import Simulator
from pantilt_service.app import create_app
from pantilt_service.config import Config, HeadConfig, ServerConfig, SoftLimits
from pantilt_service.core.errors import Superseded
from tests.service.conftest import Live, truth_result
from tests.service.track_checks import image_error, wait_track
from tests.small_rigs import small_rig

PAN_LIMITS = {"ptu1": 800, "ptu2": 400}   # steps (41 and 20.5 degrees): soft limits a target can leave
DISTANCE = 1.5             # metres from the camera to the plane the targets cross in


class Rig:
    def __init__(self, sim, rig):
        self.sim, self.rig, self.model = sim, rig, rig.model()
        T = np.linalg.inv(self.model.T_cam_world(0.0, 0.0))
        self.centre, self.forward = T[:3, 3], T[:3, 2]     # the camera at pan 0, tilt 0

    def point_at(self, pan_deg: float) -> list[float]:
        """A world point DISTANCE ahead, ``pan_deg`` to the side along world x (the plane z = const)."""
        c = self.centre
        return [float(c[0] + DISTANCE * math.tan(math.radians(pan_deg))), float(c[1]), float(c[2] + DISTANCE)]

    def crossing(self, rate_deg_s: float, start_deg: float, end_deg: float, **extra) -> dict:
        a, b = self.point_at(start_deg), self.point_at(end_deg)
        # the speed that gives about this angular rate where the path is nearest the camera
        return {"id": 7, "path": [a, b], "speed_m_s": DISTANCE * math.radians(rate_deg_s), "loop": False,
                "start_s": 1.0, **extra}

    def true_pixel(self, world, t=None) -> np.ndarray:
        t = time.monotonic() if t is None else t
        return self.model.project_steps(np.asarray(world, float)[None], *self.sim.head.steps(t))[0]


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    rigs, heads = [], []
    for hid in ("ptu1", "ptu2"):
        rig = small_rig()
        sim = Simulator(rig)
        h, p = sim.start_tcp()
        ch, cp = sim.start_camera()
        rigs.append(Rig(sim, rig))
        heads.append(HeadConfig(id=hid, protocol="flir-ptu", port=f"socket://{h}:{p}", baudrate=rig.head.baudrate,
                                camera=f"http://{ch}:{cp}/snapshot.png", board=rig.board, timeout=0.5,
                                limits=SoftLimits(pan_steps=(-PAN_LIMITS[hid], PAN_LIMITS[hid]))))
    app = create_app(Config(server=ServerConfig(), heads=heads, tokens=[]),
                     store_path=tmp_path_factory.mktemp("track") / "pantilt.db")
    lv = Live(app)
    for hid in ("ptu1", "ptu2"):
        lv.wait_connected(hid)
    assert lv.client.put("/heads/ptu1/calibration", json=truth_result(rigs[0].sim, "ptu1")).status_code == 200
    lv.rigs = {"ptu1": rigs[0], "ptu2": rigs[1]}
    lv.track_events = []
    lv.service.bus.listen(lambda e: lv.track_events.append(e) if e.get("type") == "track" else None)
    yield lv
    lv.stop()
    for r in rigs:
        r.sim.close()


def _at_home(live, head):
    """The head at rest at 0, 0 steps with no target, before and after each test."""
    rig = live.rigs[head]

    def home():
        live.client.delete(f"/heads/{head}/track")
        rig.sim.set_targets([])
        assert live.client.post(f"/heads/{head}/move", json={"pan_steps": 0, "tilt_steps": 0}).status_code == 202
        live.wait_idle(head)
    home()
    yield rig
    home()


@pytest.fixture
def ptu1(live):
    yield from _at_home(live, "ptu1")


@pytest.fixture
def ptu2(live):
    yield from _at_home(live, "ptu2")


def _crossing_errors(live, rig, rate: float, start: float = -1 / 3, seconds: float = 3.0,
                     learnt_s: float = 1.2) -> tuple[list, float]:
    """Track marker 7 crossing ``seconds`` of ``rate`` deg/s from ``start`` spans to the side on ptu1: its distances
    from the hold pixel in the service's own images (OpenCV's detector; None: not in view) while it moves,
    from ``learnt_s`` after it set off (its start seen and its rate learnt), and how far the head turned (degrees)."""
    c = live.client
    t_move = time.monotonic() + 1.0                      # the target starts 1 s after it was set
    span = seconds * rate
    target = rig.crossing(rate, start * span, (1 + start) * span)
    # sampled while it moves: a target that stops is overshot by what the latency predicted of it
    crossing_s = np.linalg.norm(np.subtract(*target["path"])) / target["speed_m_s"] - 0.3
    rig.sim.set_targets([target])
    r = c.post("/heads/ptu1/track", json={"target": {"marker": 7}})
    # acquiring, or already tracking when its first frame came before the answer
    assert r.status_code == 202 and r.json()["state"] in ("acquiring", "tracking") and r.json()["id"].startswith("t-")
    s = wait_track(c, "ptu1", ("tracking",))
    assert s["state"] == "tracking" and s["model"] == "calibration" and s["note"] is None and s["confidence"] is None
    hold = np.array(s["hold_pixel"])
    assert np.allclose(hold, rig.model.principal_point)
    errors, pan0 = [], rig.sim.head.steps()[0]
    while time.monotonic() < t_move + crossing_s:
        if time.monotonic() > t_move + learnt_s:
            errors.append(image_error(c, "ptu1", hold))
        time.sleep(0.05)
    return errors, math.degrees(abs(rig.sim.head.steps()[0] - pan0) * rig.rig.head.pan_scale)


def _rms(errors) -> float:
    return math.sqrt(np.mean(np.square(errors)))


def _held(live, errors, turned, span):
    assert live.client.get("/heads/ptu1/track").json()["state"] == "tracking"
    assert turned > span / 2, f"the head turned only {turned:.1f} degrees after a target that crossed {span:g}"
    assert None not in errors, f"the marker left the image: {errors}"


def test_a_marker_crossing_the_view_is_held_near_the_hold_pixel(live, ptu1):
    errors, turned = _crossing_errors(live, ptu1, 6.0)
    _held(live, errors, turned, 18.0)
    w = ptu1.rig.camera.width
    # the same target unfollowed is 2/3 of the span (12 degrees, ~115 px, 18 % of the width) out; followed,
    # a few pixels on a quiet machine (3-6 frames a second rendered here), some 20 px when 2 cores run 50 loads
    assert _rms(errors) < 0.05 * w and max(errors) < 0.10 * w, [round(e, 1) for e in errors]


def test_a_cameras_latency_is_taken_out_with_its_frames_exposure_times(live, ptu1):
    """The camera hands out each frame 150 ms after its exposure (and the render's time on top), stamped
    with its exposure (``X-Exposure-Time``): a target crossing at 10 deg/s is held near the hold pixel. The
    same camera without stamps (its frames taken as exposed when their read began) follows measurably worse:
    the filter sees the target where it was 150 ms earlier, 1.5 degrees behind."""
    w = ptu1.rig.camera.width
    try:
        ptu1.sim.set_camera(latency_s=0.15)
        # 150 ms more from exposure to detection: at 2-4 frames a second the rate is learnt later
        stamped, turned = _crossing_errors(live, ptu1, 10.0, start=0.0, learnt_s=1.6)
        _held(live, stamped, turned, 30.0)
        live.client.delete("/heads/ptu1/track")
        ptu1.sim.set_targets([])
        assert live.client.post("/heads/ptu1/move", json={"pan_steps": 0, "tilt_steps": 0}).status_code == 202
        live.wait_idle("ptu1")
        ptu1.sim.set_camera(stamps=False)
        unstamped, _ = _crossing_errors(live, ptu1, 10.0, start=0.0, seconds=2.2)
    finally:
        ptu1.sim.set_camera(latency_s=0.0, stamps=True)
    # unfollowed it ends 20 degrees (~190 px, 30 % of the width) out; a few pixels on a quiet machine
    assert _rms(stamped) < 0.06 * w and max(stamped) < 0.12 * w, [round(e, 1) for e in stamped]
    # taken as exposed 150 ms late, the head's own motion is not taken out: it lags, or loses the target
    seen = [e for e in unstamped if e is not None]
    assert len(seen) < len(unstamped) or _rms(seen) > 1.5 * _rms(stamped), (stamped, unstamped)


def test_a_marker_leaving_the_limits_is_lost_searched_for_and_ends_with_the_head_at_rest(live, ptu2):
    """On ptu2 (uncalibrated: the nominal lens), whose pan is limited to 20.5 degrees either way: the
    marker goes on past the limit, so the search along its path waits at the limit, and ends."""
    c = live.client
    ptu2.sim.set_targets([ptu2.crossing(25.0, 0.0, 75.0, start_s=0.5)])
    assert c.post("/heads/ptu2/track", json={"target": {"marker": 7}, "lost_after_s": 1.0}).status_code == 202
    s = wait_track(c, "ptu2", ("tracking",))
    assert s["state"] == "tracking" and s["model"] == "nominal"
    s = wait_track(c, "ptu2", ("stopped",), timeout=12.0)
    assert s["state"] == "stopped" and s["reason"].startswith("lost: no detection"), s["reason"]
    assert s["rate_deg_s"] == {"pan": 0.0, "tilt": 0.0}
    # at rest soon after: the track's halt stops 60 deg/s in 0.2 s; should the halt not reach the unit (a link
    # that times out on a loaded machine: seen once in a suite run), its velocity's dead-man ends it in 0.5 s
    assert ptu2.sim.head.wait_idle(timeout=1.5), "the head did not come to rest after the track stopped"
    pan = ptu2.sim.head.steps()[0]
    assert PAN_LIMITS["ptu2"] - 40 <= abs(pan) <= PAN_LIMITS["ptu2"], f"the head gave up at {pan} steps, not at its limit"
    time.sleep(0.3)
    assert not ptu2.sim.head.moving() and ptu2.sim.head.steps()[0] == pan, "the head moved again after the track ended"
    states = [(e["state"], e["lost_phase"]) for e in live.track_events if e["track"] == s["id"]]
    assert states[:2] == [("acquiring", None), ("tracking", None)], states
    assert states[-3:] == [("lost", "hold"), ("lost", "search"), ("stopped", "search")], states


def _pursuing(live, rig):
    c = live.client
    rig.sim.set_targets([rig.crossing(10.0, -10.0, 18.0, start_s=0.3)])
    assert c.post("/heads/ptu1/track", json={"target": {"marker": 7}}).status_code == 202
    assert wait_track(c, "ptu1", ("tracking",))["state"] == "tracking"
    end = time.monotonic() + 5
    while not rig.sim.head.moving() and time.monotonic() < end:
        time.sleep(0.02)
    assert rig.sim.head.moving(), "the head never started to follow"


def _still_for(rig, seconds: float) -> bool:
    p0 = rig.sim.head.steps()
    time.sleep(seconds)
    return not rig.sim.head.moving() and np.allclose(rig.sim.head.steps(), p0)


def test_a_halt_ends_the_track_mid_pursuit(live, ptu1):
    _pursuing(live, ptu1)
    assert live.client.post("/heads/ptu1/halt").status_code in (200, 202)
    s = wait_track(live.client, "ptu1", ("stopped",), timeout=1.0)
    assert s["state"] == "stopped" and s["reason"] == "halt", s
    time.sleep(0.2)                       # the head decelerates
    assert _still_for(ptu1, 0.8), "the head moved again after the halt"


def test_a_newer_move_from_another_door_ends_the_track(live, ptu1):
    _pursuing(live, ptu1)
    r = live.client.post("/heads/ptu1/move", json={"pan_steps": -200, "tilt_steps": 0})
    assert r.status_code == 202
    s = wait_track(live.client, "ptu1", ("stopped",), timeout=1.0)
    assert s["state"] == "stopped" and s["reason"].startswith("superseded"), s
    live.wait_idle("ptu1")
    assert np.allclose(ptu1.sim.head.steps(), (-200, 0), atol=1), "the track moved the head after the newer move"
    assert _still_for(ptu1, 0.5)


def _follow_external(live, rig, latency_s: float, stamp_exposure: bool, seconds: float, *, rate: float = 10.0,
                     unseen=None, measure_from: float = 1.5) -> list[tuple[float, float]]:
    """Post the target's true pixel at 10 Hz, ``latency_s`` after each exposure, stamped with the exposure
    (or, ``stamp_exposure`` False, with the time it is posted), except while ``unseen`` (seconds from the
    start, (from, to)): the detector doesn't see it; returns (seconds, true error from the hold pixel)."""
    c = live.client
    target = rig.crossing(rate, -12.0, 16.0, start_s=0.5)
    rig.sim.set_targets([target])
    assert c.post("/heads/ptu1/track", json={"target": "external"}).status_code == 202
    hold = np.asarray(rig.model.principal_point)
    stop = threading.Event()
    pending: list = []
    t0 = time.monotonic()

    def detector():
        import httpx
        with httpx.Client(base_url=c.base_url, timeout=5) as post:
            nxt = time.monotonic()
            while not stop.is_set():
                now = time.monotonic()
                if now >= nxt:
                    if unseen is None or not unseen[0] <= now - t0 < unseen[1]:
                        world = rig.sim.targets.positions(now)[0]["world"]
                        pending.append((now, rig.true_pixel(world, now)))
                    nxt += 0.1
                while pending and pending[0][0] + latency_s <= time.monotonic():
                    t_exp, px = pending.pop(0)
                    stamp = time.time() - (time.monotonic() - t_exp) if stamp_exposure else time.time()
                    post.post("/heads/ptu1/track/detections", json={"time": stamp, "pixel": [float(v) for v in px]})
                time.sleep(0.01)
    th = threading.Thread(target=detector, daemon=True)
    th.start()
    errors = []
    try:
        while time.monotonic() - t0 < seconds:
            if time.monotonic() - t0 > measure_from:
                now = time.monotonic()
                errors.append((now - t0, float(np.linalg.norm(
                    rig.true_pixel(rig.sim.targets.positions(now)[0]["world"], now) - hold))))
            time.sleep(0.05)
    finally:
        stop.set()
        th.join(2)
    assert c.get("/heads/ptu1/track").json()["state"] == "tracking"
    c.delete("/heads/ptu1/track")
    return errors


def test_external_detections_with_a_known_latency_are_compensated(live, ptu1):
    compensated = [e for _, e in _follow_external(live, ptu1, 0.25, True, 3.3)]
    live.client.post("/heads/ptu1/move", json={"pan_deg": 0, "tilt_deg": 0})
    live.wait_idle("ptu1")
    naive = [e for _, e in _follow_external(live, ptu1, 0.25, False, 3.3)]
    rms = [math.sqrt(np.mean(np.square(e))) for e in (compensated, naive)]
    # at 10 deg/s a quarter second is 2.5 degrees (~24 px): stamped with the exposure it is taken out
    assert rms[0] < 8.0 and rms[1] > 1.5 * rms[0], rms


def test_a_target_the_detector_loses_is_held_searched_for_along_its_path_and_reacquired(live, ptu1):
    """Unseen for 1.3 s mid-crossing (behind something, to the detector): the track is lost, holds, then
    pursues the predicted path (the head turns the target's way while it is unseen), and follows again
    as soon as detections come back, near the hold pixel at once."""
    w = live.service.worker("ptu1")
    pans = []
    stop = threading.Event()

    def watch():
        while not stop.wait(0.05):
            pans.append((time.monotonic(), ptu1.sim.head.steps()[0]))
    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    t0 = time.monotonic()
    try:
        errors = _follow_external(live, ptu1, 0.0, True, 3.6, rate=8.0, unseen=(1.4, 2.7), measure_from=0.8)
    finally:
        stop.set()
        watcher.join(2)
    track = live.client.get("/heads/ptu1/track").json()["id"]
    phases = [(e["state"], e["lost_phase"]) for e in live.track_events if e["track"] == track]
    i = phases.index(("lost", "hold"))
    assert phases[i:i + 3] == [("lost", "hold"), ("lost", "search"), ("tracking", None)], phases
    # while searching (1.4 + 0.4 + 0.3 s on, until it is seen again) the head went on the target's way
    seen = [p for t, p in pans if 0.8 <= t - t0 <= 1.4]
    searching = [p for t, p in pans if 2.2 <= t - t0 <= 2.7]
    way = math.copysign(1.0, seen[-1] - seen[0])
    assert way * (searching[-1] - searching[0]) > 0.8 / math.degrees(w.resolution.pan), (seen, searching)
    before = [e for t, e in errors if t < 1.4]
    again = [e for t, e in errors if t > 3.2]
    assert again and max(again) < max(15.0, 2 * max(before)), (before, again)


def test_without_a_calibration_the_nominal_lens_is_used_and_said(live, ptu2):
    """ptu2 has no calibration: a still target right of centre is brought to the centre through the
    nominal lens (60 degrees across), and the state says where its bearings come from."""
    c, rig = live.client, ptu2
    world = rig.point_at(-9.0)
    r = c.post("/heads/ptu2/track", json={"target": "external"})
    assert r.status_code == 202
    try:
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            now = time.monotonic()
            px = rig.true_pixel(world, now)
            c.post("/heads/ptu2/track/detections", json={"time": time.time(), "pixel": [float(v) for v in px]})
            time.sleep(0.1)
        s = c.get("/heads/ptu2/track").json()
        assert s["state"] == "tracking" and s["model"] == "nominal" and "calibrat" in s["note"], (s["reason"], s["model"])
        hold = np.array(s["hold_pixel"])
        assert np.allclose(hold, [319.5, 239.5])
        assert np.linalg.norm(rig.true_pixel(world) - hold) < 15.0
    finally:
        c.delete("/heads/ptu2/track")


def test_bad_track_bodies_are_refused_by_name(live):
    c = live.client
    for body, where in (({"target": {"marker": -1}}, "marker"), ({"target": "everything"}, "target"),
                        ({"target": {"marker": 7}, "lost_after_s": 0}, "lost_after_s"),
                        ({"target": {"marker": 7}, "hold_pixel": [1]}, "hold_pixel")):
        r = c.post("/heads/ptu1/track", json=body)
        assert r.status_code == 422 and where in r.text, (body, r.text)
    for target, where in (({"pixel": [5000, 100]}, "pixel"), ({"pixel": [100, 100], "size_px": 0}, "size_px")):
        r = c.post("/heads/ptu1/track", json={"target": target})   # a clicked region outside the image, of no size
        assert r.status_code == 422 and where in r.text, (target, r.text)
    assert c.post("/heads/ptu1/track/detections", json={"time": time.time()}).status_code == 422
    # a detection for a marker track is refused, naming why
    assert c.post("/heads/ptu2/track", json={"target": {"marker": 7}}).status_code == 202
    r = c.post("/heads/ptu2/track/detections", json={"time": time.time(), "pixel": [10, 10]})
    assert r.status_code == 422 and "external" in r.json()["detail"], r.text
    assert c.delete("/heads/ptu2/track").json()["state"] == "stopped"
    assert c.get("/heads/nope/track").status_code == 404


def test_a_followers_move_never_replaces_one_taken_off_the_queue_before_it(live, ptu1):
    """The race a newer move could lose: another door's move taken off the queue (held at the port) when a
    track's velocity is queued behind it. The velocity is refused when its turn comes; the move stands."""
    w = live.service.worker("ptu1")
    with w.unit.exchange():                       # the port is busy: the worker stalls inside the next move
        seq = w.moves_sent
        other = w.submit("move_to", 150, 0)
        time.sleep(0.3)                           # the worker has taken it and waits for the port
        mine = w.submit_unless_moved(seq, "velocity", 300.0, 0.0, 0.5)
    other.result(5)
    with pytest.raises(Superseded):
        mine.result(5)
    live.wait_idle("ptu1")
    assert np.allclose(ptu1.sim.head.steps(), (150, 0), atol=1)
    with pytest.raises(Superseded):               # and once a newer move went out, at once
        w.submit_unless_moved(seq, "velocity", 300.0, 0.0, 0.5)


# -- a clicked region, followed by its appearance ({"target": {"pixel": [u, v], "size_px": n}}) -------------------
# The region is given by its pixel only (where the marker is in the current frame, from the simulator's truth),
# never by the marker's id; whether it is held is measured as above, by OpenCV's ArUco detector, which the
# region source does not use.

REGION_PX = 48             # inside the marker (its side is ~73 px at 1.5 m): the region is all target


def test_a_clicked_region_on_a_moving_marker_is_followed_and_held_near_the_hold_pixel(live, ptu1):
    c = live.client
    target = ptu1.crossing(10.0, -6.0, 14.0, start_s=1.0)       # it waits 1 s where it starts, then moves
    ptu1.sim.set_targets([target])
    t_move = time.monotonic() + 1.0
    crossing_s = np.linalg.norm(np.subtract(*target["path"])) / target["speed_m_s"] - 0.3
    clicked = ptu1.true_pixel(target["path"][0])                # where it is in the current frame
    r = c.post("/heads/ptu1/track", json={"target": {"pixel": [float(x) for x in clicked], "size_px": REGION_PX}})
    assert r.status_code == 202, r.text
    assert r.json()["state"] in ("acquiring", "tracking") and r.json()["source"] == "pixel" and r.json()["marker"] is None
    s = wait_track(c, "ptu1", ("tracking", "lost", "stopped"))
    assert s["state"] == "tracking" and s["model"] == "calibration", s
    hold = np.array(s["hold_pixel"])
    errors, pan0 = [], ptu1.sim.head.steps()[0]
    while time.monotonic() < t_move + crossing_s:
        if time.monotonic() > t_move + 0.8:                     # its start seen and its rate learnt
            errors.append(image_error(c, "ptu1", hold))
        time.sleep(0.05)
    s = c.get("/heads/ptu1/track").json()
    assert s["state"] == "tracking" and 0.5 < s["confidence"] <= 1.0, s
    turned = math.degrees(abs(ptu1.sim.head.steps()[0] - pan0) * ptu1.rig.head.pan_scale)
    assert turned > 10.0, f"the head turned only {turned:.1f} degrees after a target that crossed 20"
    assert errors and None not in errors, "the marker left the image"
    w = ptu1.rig.camera.width
    rms = math.sqrt(np.mean(np.square(errors)))
    # unfollowed, the target ends 14 degrees (~140 px) out; held to the marker tracks' bounds above
    assert rms < 0.05 * w and max(errors) < 0.10 * w, [round(e, 1) for e in errors]


def test_a_region_the_current_frame_cannot_give_is_refused_naming_the_field(live):
    c = live.client
    # (a size the image can't hold is the follower's check as well: tests/calibration/test_appearance.py)
    for target, field, words in (({"pixel": [700.0, 100.0]}, "pixel", "outside the 640x480 image"),
                                 ({"pixel": [20.0, 20.0], "size_px": 24}, "pixel", "blank")):   # the wall above the board
        r = c.post("/heads/ptu2/track", json={"target": target})
        assert r.status_code == 422 and words in r.json()["detail"] and field in r.text, r.text
    assert not live.rigs["ptu2"].sim.head.moving()


def test_a_move_sent_while_the_clicked_regions_frame_is_read_is_not_overridden(live, ptu1):
    """Taking the region waits for a frame; a move from another door that goes out meanwhile is newer than the
    track, so the track never moves the head after it (refused, or ended at once) and the head stays there."""
    c = live.client
    board = [420.0, 300.0]                     # the board, right of and below the hold pixel: a track would turn
    out = {}
    t = threading.Thread(target=lambda: out.update(r=c.post("/heads/ptu1/track",
                                                            json={"target": {"pixel": board, "size_px": 40}})))
    t.start()
    time.sleep(0.01)                           # the track is waiting for its frame (a render takes longer)
    assert c.post("/heads/ptu1/move", json={"pan_steps": -60, "tilt_steps": 0}).status_code == 202
    t.join(10)
    r = out["r"]
    assert r.status_code in (202, 409), r.text
    live.wait_idle("ptu1")
    time.sleep(0.5)                            # a track still running would have moved the head by now
    s = c.get("/heads/ptu1/track").json()
    assert r.status_code == 409 or s["state"] == "stopped", s
    assert np.allclose(ptu1.sim.head.steps(), (-60, 0), atol=1) and not ptu1.sim.head.moving()


def test_two_tracks_started_at_once_on_one_head_leave_one_tracker(live, ptu2):
    """Two doors start a track on the same head at the same moment: one replaces the other, so exactly one
    tracker follows (two would fight over the head, and one could never be stopped)."""
    from pantilt_service.core import commands as C
    trackers, w = live.control.trackers, live.service.worker("ptu2")
    cmd = C.Track(source="external", lost_after_s=5.0)
    for attempt in range(4):
        go = threading.Barrier(2)
        started = []

        def start():
            go.wait()
            started.append(trackers.start(w, cmd, None, "test", w.halt_count))
        pair = [threading.Thread(target=start) for _ in range(2)]
        for t in pair:
            t.start()
        for t in pair:
            t.join(10)
        alive = [t for t in started if t.alive]
        trackers.stop("ptu2", "stopped")
        assert len(alive) == 1, f"attempt {attempt}: {[t.view()['state'] for t in started]}"
        assert not any(t.alive for t in started), "a tracker outlived the head's stop"


def test_the_unit_says_its_speed_range_which_the_tracker_keeps_to(live):
    """A FLIR's slowest speed (PL, the simulator's D46: 31 steps/s) comes from the unit, not from a refusal."""
    from drivers.sim.flir_engine import HW_MIN_SPEED
    rng = live.service.worker("ptu1").speed_range
    assert rng is not None and rng["pan"][0] == rng["tilt"][0] == HW_MIN_SPEED and rng["pan"][1] > 1000, rng
