"""Moving targets in the simulated scene (spec section 12 ``[[scene.targets]]``): ArUco markers on paths.

Each target is an ArUco marker on a white square 1.4x its side, moving along world (board-frame)
waypoints at a constant speed, ping-pong (``loop = true``) or stopping at the last waypoint. It is
drawn facing the camera (its square parallel to the image plane, centred on its world point) at the
head's true pose at the frame's exposure, composited before the motion blur and the noise, so a
frame taken while the head moves shows it where the camera really was.

Its clock starts when the simulator is built (or the targets are replaced: ``Simulator.set_targets``),
``start_s`` later for each; before that it waits at its first waypoint.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np

from calibration.errors import ConfigError, reject_unknown_keys
from calibration.model import project_cam
from drivers.tomlfile import number_at

#: grey levels of the printed marker and its white square (the board's: camera.BLACK, camera.WHITE)
INK, PAPER = 25, 230
MARGIN = 1.4             # the white square's side over the marker's
SUBSAMPLES = 4           # per pixel along each axis, box-averaged (as the board is rendered)
_KEYS = {"kind", "dictionary", "id", "size_m", "path", "speed_m_s", "loop", "start_s"}


@dataclass(frozen=True)
class Target:
    """One ``[[scene.targets]]`` table, validated."""
    id: int
    path: tuple[tuple[float, float, float], ...]
    speed_m_s: float
    size_m: float = 0.2
    dictionary: str = "DICT_4X4_50"
    loop: bool = True
    start_s: float = 0.0
    kind: str = "marker"

    @property
    def length(self) -> float:
        p = np.asarray(self.path, float)
        return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))

    def position(self, elapsed_s: float) -> np.ndarray:
        """World position (3,) metres ``elapsed_s`` after the targets' clock started."""
        p = np.asarray(self.path, float)
        length = self.length
        s = max(0.0, elapsed_s - self.start_s) * self.speed_m_s
        if len(p) == 1 or length <= 0:
            return p[0].copy()
        if self.loop:
            s = s % (2 * length)
            if s > length:
                s = 2 * length - s
        else:
            s = min(s, length)
        for a, b in zip(p[:-1], p[1:]):
            seg = float(np.linalg.norm(b - a))
            if s <= seg:
                return a + (b - a) * (s / seg if seg > 0 else 0.0)
            s -= seg
        return p[-1].copy()

    def moving(self, elapsed_s: float) -> bool:
        if self.speed_m_s == 0 or self.length == 0 or elapsed_s < self.start_s:
            return False
        return self.loop or (elapsed_s - self.start_s) * self.speed_m_s < self.length


def _dictionary(name: str, where: str):
    value = getattr(cv2.aruco, name, None) if isinstance(name, str) and name.startswith("DICT_") else None
    if not isinstance(value, int):
        raise ConfigError(f"{where}.dictionary must be an OpenCV ArUco dictionary such as DICT_4X4_50, not {name!r}",
                          f"{where}.dictionary")
    return cv2.aruco.getPredefinedDictionary(value)


def parse_targets(items, where: str = "scene.targets") -> tuple[Target, ...]:
    """Validate a list of target tables; every error names its key (``scene.targets[1].speed_m_s``)."""
    if not isinstance(items, list):
        raise ConfigError(f"{where} must be a list of tables ([[scene.targets]])", where)
    out = []
    for i, t in enumerate(items):
        w = f"{where}[{i}]"
        if not isinstance(t, dict):
            raise ConfigError(f"{w} must be a table", w)
        reject_unknown_keys(t, _KEYS, w)
        kind = t.get("kind", "marker")
        if kind != "marker":
            raise ConfigError(f"{w}.kind must be \"marker\" (an ArUco marker), not {kind!r}", f"{w}.kind")
        dictionary = t.get("dictionary", "DICT_4X4_50")
        aruco = _dictionary(dictionary, w)
        mid = t.get("id")
        if isinstance(mid, bool) or not isinstance(mid, int):
            raise ConfigError(f"{w}.id must be a whole marker id, not {mid!r}", f"{w}.id")
        n = aruco.bytesList.shape[0]
        if not 0 <= mid < n:
            raise ConfigError(f"{w}.id {mid} is not in {dictionary} (0..{n - 1})", f"{w}.id")
        path = t.get("path")
        if not (isinstance(path, list) and path and all(
                isinstance(p, list) and len(p) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                            and math.isfinite(x) for x in p) for p in path)):
            raise ConfigError(f"{w}.path must be a list of one or more [x, y, z] world points, metres", f"{w}.path")
        loop = t.get("loop", True)
        if not isinstance(loop, bool):
            raise ConfigError(f"{w}.loop must be true or false, not {loop!r}", f"{w}.loop")
        out.append(Target(id=int(mid), path=tuple(tuple(float(x) for x in p) for p in path),
                          speed_m_s=number_at(t, "speed_m_s", w, 0.0, nonneg=True),
                          size_m=number_at(t, "size_m", w, 0.2, positive=True), dictionary=dictionary, loop=loop,
                          start_s=number_at(t, "start_s", w, 0.0, nonneg=True)))
    ids = [(x.dictionary, x.id) for x in out]
    for k in ids:
        if ids.count(k) > 1:
            raise ConfigError(f"{where}: marker {k[1]} of {k[0]} is there twice; a detector could not tell them "
                              "apart", where)
    return tuple(out)


class SceneTargets:
    """The moving targets of one simulator, on one clock (monotonic, as the head's)."""

    def __init__(self, targets=(), clock=time.monotonic):
        self.clock = clock
        self._lock = threading.Lock()
        self._textures: dict = {}
        self.replace(targets)

    def replace(self, targets) -> None:
        """New targets; their clock starts now."""
        with self._lock:
            self.targets, self.t0 = tuple(targets), self.clock()

    def positions(self, t: float | None = None) -> list[dict]:
        t = self.clock() if t is None else t
        with self._lock:
            targets, t0 = self.targets, self.t0
        return [{"kind": x.kind, "dictionary": x.dictionary, "id": x.id, "size_m": x.size_m,
                 "world": [float(v) for v in x.position(t - t0)], "moving": x.moving(t - t0)} for x in targets]

    def draw(self, img: np.ndarray, T_cam_world: np.ndarray, K: np.ndarray, dist: np.ndarray, t: float) -> None:
        """Composite every target in view into ``img`` (float32 grey, in place) at time ``t``."""
        with self._lock:
            targets, t0 = self.targets, self.t0
        for x in targets:
            self._draw_one(img, x, x.position(t - t0), T_cam_world, K, dist)

    def _texture(self, x: Target, side_px: int) -> np.ndarray:
        """The marker on its white square, float32, about ``side_px`` texels across (the marker's 6 modules
        whole texels, cached per power-of-two size)."""
        modules = 6                                  # 4x4 bits and the one-bit black border
        cells = max(1, int(2 ** math.ceil(math.log2(max(1.0, side_px / (MARGIN * modules))))))
        cells = min(cells, 64)
        key = (x.dictionary, x.id, cells)
        tex = self._textures.get(key)
        if tex is None:
            aruco = _dictionary(x.dictionary, "scene.targets")
            side = modules * cells
            marker = cv2.aruco.generateImageMarker(aruco, x.id, side, borderBits=1)
            pad = int(round((MARGIN - 1) / 2 * side))
            full = np.full((side + 2 * pad, side + 2 * pad), 255, np.uint8)
            full[pad:pad + side, pad:pad + side] = marker
            tex = (INK + full.astype(np.float32) * ((PAPER - INK) / 255.0)).astype(np.float32)
            if len(self._textures) > 32:
                self._textures.clear()
            self._textures[key] = tex
        return tex

    def _draw_one(self, img, x: Target, world, T_cam_world, K, dist) -> None:
        c = T_cam_world[:3, :3] @ world + T_cam_world[:3, 3]
        if c[2] <= 0.05:
            return
        h = MARGIN * x.size_m / 2
        # the square parallel to the image plane about its centre: facing the camera
        corners = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]]) + c
        px = np.array([project_cam(p, K, dist) for p in corners], float)
        if not np.all(np.isfinite(px)):
            return
        H, W = img.shape
        x0, y0 = np.floor(px.min(axis=0)).astype(int) - 1
        x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 2
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
        if x1 <= x0 or y1 <= y0:
            return
        side_px = float(np.max(np.linalg.norm(px - np.roll(px, 1, axis=0), axis=1)))
        tex = self._texture(x, SUBSAMPLES * side_px)
        n = tex.shape[0]
        src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], np.float32)
        S = SUBSAMPLES
        # image pixel (u, v) -> subsample S (u - x0 + 0.5) - 0.5 of the region's upsampled grid
        dst = (S * (px - [x0, y0] + 0.5) - 0.5).astype(np.float32)
        Hm = cv2.getPerspectiveTransform(src, dst)
        size = ((x1 - x0) * S, (y1 - y0) * S)
        ink = cv2.warpPerspective(tex, Hm, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                  borderValue=0)
        cover = cv2.warpPerspective(np.ones_like(tex), Hm, size, flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        ink = cv2.resize(ink, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        cover = cv2.resize(cover, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        roi = img[y0:y1, x0:x1]
        roi[:] = ink + (1.0 - cover) * roi
