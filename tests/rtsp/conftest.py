"""RTSP test helpers: a simulated FLIR head whose rendered camera is small (320 x 240), so encoding,
decoding and rendering cost little and frames come at the camera's full rate."""

from __future__ import annotations

import copy
import time
import tomllib

import numpy as np

from tests.service.conftest import RIG_FILES, Sim


def small_sim() -> Sim:
    from drivers.sim.rig import rig_from_mapping
    from drivers.sim.simulator import Simulator
    table = copy.deepcopy(tomllib.loads(RIG_FILES["flir-ptu"].read_text()))
    table["camera"].update(width=320, height=240, K=[[275.0, 0, 161.0], [0, 275.0, 119.5], [0, 0, 1]])
    rig = rig_from_mapping(table)
    sim = Simulator(rig)
    h, p = sim.start_tcp("127.0.0.1", 0)
    ch, cp = sim.start_camera("127.0.0.1", 0)
    return Sim(sim, f"socket://{h}:{p}", f"http://{ch}:{cp}/snapshot.png", rig)


BITS, BLOCK = 32, 16
STAMP_ROWS = 2 * BLOCK     # the rows the stamp covers (at 320 pixels a row holds 20 blocks)


def stamp(img: np.ndarray, t: float) -> np.ndarray:
    """``img`` with ``t`` (seconds, to the millisecond, 32 bits) as black and white blocks along the top."""
    code = int(t * 1000) & 0xFFFFFFFF
    img = np.array(img, copy=True)
    per_row = img.shape[1] // BLOCK
    for i in range(BITS):
        r, c = divmod(i, per_row)
        img[r * BLOCK:(r + 1) * BLOCK, c * BLOCK:(c + 1) * BLOCK] = 255 if (code >> i) & 1 else 0
    return img


def read_stamp(img: np.ndarray) -> float:
    """The time :func:`stamp` put in a (decoded) image, on this process's monotonic clock."""
    per_row = img.shape[1] // BLOCK
    code = 0
    for i in range(BITS):
        r, c = divmod(i, per_row)
        y, x = r * BLOCK + BLOCK // 2, c * BLOCK + BLOCK // 2
        if img[y - 3:y + 4, x - 3:x + 4].mean() > 127:
            code |= 1 << i
    now_ms = int(time.monotonic() * 1000)
    ms = (now_ms & ~0xFFFFFFFF) | code     # the code is the clock's low 32 bits: put the high ones back
    if ms > now_ms + 1000:
        ms -= 1 << 32
    return ms / 1000.0


class StampedCamera:
    """A ``camera_factory``: the configured camera, each image stamped with the time its exposure began
    (just before the simulator renders it)."""

    renders: list[float] = []   # exposure began -> image in hand

    def __init__(self, source):
        from drivers.camera import open_camera
        self.inner = open_camera(source)

    def snapshot(self):
        t = time.monotonic()
        img = self.inner.snapshot()
        StampedCamera.renders.append(time.monotonic() - t)
        return stamp(img, t)

    def close(self):
        close = getattr(self.inner, "close", None)
        if close:
            close()
