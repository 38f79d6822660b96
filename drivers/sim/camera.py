"""The simulated camera: renders the rig's board (and its surroundings) as seen at given TRUE joint angles.

Sub-pixel fidelity is the point (a calibration that succeeds here must
succeed on real hardware), so the image is made by inverse mapping, not by
warping a texture forward:

1. once per camera, every pixel centre of a 1-pixel-padded grid is undistorted
   exactly (OpenCV's ``undistortPoints`` then Newton steps on
   :func:`calibration.model.project_cam`, so it inverts the very projection the
   model uses) into normalised camera coordinates;
2. per pose, the board plane z = 0 is a homography of those coordinates
   (``[x, y, 1] ~ [r1 r2 t] [X, Y, 1]``), composed with the board-to-texture
   scale: one ``perspectiveTransform`` at 1x;
3. that smooth map is upsampled bilinearly to ``S x S`` subsamples per pixel
   (the distortion and the homography are so smooth that the interpolation
   error is ~1e-5 px), the board texture is looked up with bilinear filtering
   at every subsample, and the subsamples are box-averaged to pixels
   (``INTER_AREA``), i.e. the pixel's footprint is integrated as a sensor does;
4. optical blur (Gaussian, ``camera.blur`` px) and grey-level noise
   (``camera.noise``).

Behind the board is a uniform grey wall, or with the rig's ``[scene] texture``
a textured surrounding (:mod:`drivers.sim.scene`), mapped the same way (its
equirectangular coordinates on the 1x grid, upsampled) and composited with the
board per subsample. Without a scene the image is exactly what it was before
scenes existed.

Steps 3-4 run in horizontal strips so memory stays small and cache-friendly.
Conventions: OpenCV's pixel centres are integers (the model's K uses them),
and ``cv2.remap`` samples texel ``i`` at coordinate ``i``, so texel edges lie
at half-integers.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from calibration.board import BoardSpec
from calibration.model import project_cam

from . import scene

#: grey levels of a printed board under even light, and of the wall behind it
BLACK, WHITE, BACKGROUND = 25, 230, 128

#: residual vibration after a move: amplitude (rad) at the end of the move and its frequency (Hz)
JITTER_RAD = math.radians(0.03)
JITTER_HZ = 23.0
#: exposure time (s) of a rig that doesn't say (``camera.exposure_s``): the motion blur while the head moves
EXPOSURE_S = 0.01

_FAR = -1.0e4   # texture coordinate that is certainly outside the texture (remap's border value)


def board_texture(spec: BoardSpec, texels_per_square: int, margin_squares: float = 0.5) -> np.ndarray:
    """The printed board, uint8 (rows, cols), with a white margin of ``margin_squares`` squares.

    The squared area starts ``round(margin_squares * texels_per_square)`` texels
    from the top-left; its outer top-left corner is the world origin.
    """
    cols, rows = spec.squares
    m = int(round(margin_squares * texels_per_square))
    w, h = cols * texels_per_square, rows * texels_per_square
    if spec.type == "charuco":
        # OpenCV draws black/white; the first square (0, 0) is black, as on our chessboard
        area = spec.cv_board().generateImage((w, h), marginSize=0, borderBits=1)
    else:
        r, c = np.indices((rows, cols))
        squares = np.where((r + c) % 2 == 0, 0, 255).astype(np.uint8)
        area = cv2.resize(squares, (w, h), interpolation=cv2.INTER_NEAREST)
    tex = np.full((h + 2 * m, w + 2 * m), 255, np.uint8)
    tex[m:m + h, m:m + w] = area
    # print contrast: black ink is not 0 and paper is not 255
    return (BLACK + tex.astype(np.float32) * ((WHITE - BLACK) / 255.0)).round().astype(np.uint8)


def undistort_grid(K: np.ndarray, dist: np.ndarray, width: int, height: int, pad: int = 1):
    """Normalised coordinates of every pixel centre of a padded grid, inverting ``project_cam``.

    Returns
    -------
    xy : (height + 2 pad, width + 2 pad, 2) float64
        Undistorted normalised coordinates (x/z, y/z) of pixel (u, v) at ``xy[v + pad, u + pad]``.
    ok : (height + 2 pad, width + 2 pad) bool
        Where the inversion converged (False beyond the distortion's fold).
    """
    K = np.asarray(K, dtype=float)
    d = np.zeros(5)
    dd = np.asarray(dist, dtype=float).ravel()[:5]   # project_cam's model: k1 k2 p1 p2 k3
    d[: len(dd)] = dd
    k1, k2, p1, p2, k3 = d
    u, v = np.meshgrid(np.arange(-pad, width + pad, dtype=float), np.arange(-pad, height + pad, dtype=float))
    px = np.stack([u, v], axis=-1).reshape(-1, 2)
    xy = cv2.undistortPoints(px.reshape(-1, 1, 2), K, d,
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)).reshape(-1, 2)
    x, y = xy[:, 0].astype(float), xy[:, 1].astype(float)
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    for it in range(3):   # Newton on project_cam's equations, written out to share terms
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        ru = px[:, 0] - (fx * xd + s * yd + cx)
        rv = px[:, 1] - (fy * yd + cy)
        if it == 2:
            break
        dR = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        a = radial + 2.0 * x * x * dR + 2.0 * p1 * y + 6.0 * p2 * x      # d xd / dx
        b = 2.0 * x * y * dR + 2.0 * p1 * x + 2.0 * p2 * y               # d xd / dy = d yd / dx
        c = radial + 2.0 * y * y * dR + 6.0 * p1 * y + 2.0 * p2 * x      # d yd / dy
        j00, j01, j10, j11 = fx * a + s * b, fx * b + s * c, fy * b, fy * c
        det = j00 * j11 - j01 * j10
        det = np.where(np.abs(det) < 1e-9, np.nan, det)
        x = x + (j11 * ru - j01 * rv) / det
        y = y + (-j10 * ru + j00 * rv) / det
    xy = np.stack([x, y], axis=-1)
    err = np.hypot(ru, rv)
    ok = np.isfinite(err) & (err < 1e-4)
    xy[~ok] = 0.0
    shape = (height + 2 * pad, width + 2 * pad)
    return xy.reshape(shape + (2,)), ok.reshape(shape)


_GRIDS: dict = {}


def _cached_grid(K, dist, width, height):
    """:func:`undistort_grid` (float32, pad 1), shared by renderers of the same camera."""
    key = (np.asarray(K, float).tobytes(), np.asarray(dist, float).tobytes(), int(width), int(height))
    if key not in _GRIDS:
        if len(_GRIDS) >= 4:
            _GRIDS.pop(next(iter(_GRIDS)))
        xy, ok = undistort_grid(K, dist, width, height, pad=1)
        xy = xy.astype(np.float32)
        xy.flags.writeable = False
        ok.flags.writeable = False
        _GRIDS[key] = (xy, ok)
    return _GRIDS[key]


class Renderer:
    """Renders ``rig.board`` (and ``rig.scene``) through ``rig.model()`` (the truth) at true joint angles.

    ``model`` may be replaced by another truth of the same camera (same K, dist), as
    :meth:`drivers.sim.simulator.Simulator.disturb` does.

    Parameters
    ----------
    rig : drivers.sim.rig.Rig
    supersample : int
        Subsamples per pixel along each axis (S x S per pixel).
    seed : int or None
        Seed of the noise generator used when :meth:`render` gets no ``rng``.
    """

    def __init__(self, rig, supersample: int = 4, seed: int | None = None, strip_rows: int = 48):
        self.rig = rig
        self.model = rig.model()
        self.spec: BoardSpec = rig.board
        self.width, self.height = rig.camera.width, rig.camera.height
        self.noise, self.blur = float(rig.camera.noise), float(rig.camera.blur)
        self.exposure_s = float(getattr(rig.camera, "exposure_s", EXPOSURE_S))
        self.settle_s = float(getattr(rig.head, "settle_s", 0.0))
        self.S = int(supersample)
        self.targets = None     # drivers.sim.targets.SceneTargets: moving markers, drawn at each frame's pose
        self.strip_rows = int(strip_rows)
        self._rng = np.random.default_rng(seed)

        # texture resolution: about 4 texels per subsample of the nearest plausible view, capped
        cols, rows = self.spec.squares
        self.margin = 0.5 * self.spec.square_length
        tps = int(np.clip(4096 // (cols + 1), 64, 320))
        self.texture = board_texture(self.spec, tps, margin_squares=0.5)
        tpm = tps / self.spec.square_length          # texels per metre
        m_tex = round(0.5 * tps)
        # texture coordinate (remap convention) of world (X, Y): (X * tpm + m_tex - 0.5, ...)
        self.A_tex_world = np.array([[tpm, 0.0, m_tex - 0.5], [0.0, tpm, m_tex - 0.5], [0.0, 0.0, 1.0]])

        # (H + 2, W + 2, 2) normalised coordinates of the padded pixel grid: pose-independent
        self._xy, self._xy_ok = _cached_grid(self.model.K, self.model.dist, self.width, self.height)

        # the surroundings (rig [scene]); None: the board in front of a uniform wall
        scene_rig = getattr(rig, "scene", None)
        self.scene = scene_rig if scene_rig is not None and scene_rig.texture else None
        if self.scene is not None:
            self.env_texture = scene.environment_texture(self.scene.seed, scene.texture_width(self.model.K[0, 0]))
            self._alpha = np.full(self.texture.shape, 255, np.uint8)   # where the board (with its margin) is

    # -- the exact render at true angles -------------------------------------------------
    def render(self, pan: float, tilt: float, rng: np.random.Generator | None = None) -> np.ndarray:
        """Grey image uint8 (height, width) at TRUE joint angles (pan, tilt) radians, with blur and noise."""
        img = self.render_clean(pan, tilt)
        return self._finish(img, rng)

    def render_clean(self, pan: float, tilt: float) -> np.ndarray:
        """As :meth:`render` without optical blur and noise, float32 (height, width) grey levels."""
        model = self.model   # one truth per frame: Simulator.disturb may swap it meanwhile
        T_cam_world = model.T_cam_world(pan, tilt)
        if self.scene is not None:
            return self._render_scene(T_cam_world, model.T_base_cam(pan, tilt))
        return self._render_T(T_cam_world)

    def _board_coords(self, T_cam_world: np.ndarray):
        """Board texture coordinates of the padded pixel grid at a pose, or None when no ray meets the board.

        Returns
        -------
        tex : (H + 2, W + 2, 2) float32 (``_FAR`` where the ray misses the plane in front)
        valid : (H + 2, W + 2) bool, row_hit : (H + 2,) bool, row_invalid : (H + 2,) bool
        """
        H_cam_board = T_cam_world[:3][:, [0, 1, 3]]   # normalised camera coords ~ H @ (X, Y, 1)
        try:
            M = self.A_tex_world @ np.linalg.inv(H_cam_board)
        except np.linalg.LinAlgError:                # camera centre on the board plane: board seen edge-on
            return None
        x, y = self._xy[..., 0], self._xy[..., 1]
        # w = 1 / z_cam of the board point: positive only where the ray hits the plane in front
        w = M[2, 0] * x + M[2, 1] * y + M[2, 2]
        valid = self._xy_ok & (w > 1e-9)
        if not valid.any():
            return None
        ws = np.where(valid, w, 1.0)
        tex = np.empty(x.shape + (2,), np.float32)
        tex[..., 0] = (M[0, 0] * x + M[0, 1] * y + M[0, 2]) / ws
        tex[..., 1] = (M[1, 0] * x + M[1, 1] * y + M[1, 2]) / ws
        th, tw = self.texture.shape
        lim = 1.0e4   # keeps remap's fixed-point conversion from wrapping; far outside any texture
        np.clip(tex, -lim, lim, out=tex)
        tex[~valid] = _FAR

        # quick reject: strips whose texture coordinates (and neighbours') miss the texture entirely
        inside = (tex[..., 0] > -2) & (tex[..., 0] < tw + 1) & (tex[..., 1] > -2) & (tex[..., 1] < th + 1)
        return tex, valid, inside.any(axis=1), (~valid).any(axis=1)

    def _render_T(self, T_cam_world: np.ndarray) -> np.ndarray:
        board = self._board_coords(T_cam_world)
        if board is None:
            return np.full((self.height, self.width), float(BACKGROUND), np.float32)
        tex, valid, row_hit, row_invalid = board

        S, Hh, W = self.S, self.height, self.width
        out = np.full((Hh, W), float(BACKGROUND), np.float32)
        for r0 in range(0, Hh, self.strip_rows):
            r1 = min(Hh, r0 + self.strip_rows)
            # padded rows r0-1 .. r1 are xy rows r0 .. r1+1
            if not row_hit[r0:r1 + 2].any():
                continue
            strip = tex[r0:r1 + 2]
            n = r1 - r0
            up = cv2.resize(strip, ((W + 2) * S, (n + 2) * S), interpolation=cv2.INTER_LINEAR)
            up = up[S:-S, S:-S]
            if row_invalid[r0:r1 + 2].any():
                # near the horizon or the distortion's fold: mask at subsample resolution
                vs = cv2.resize(valid[r0:r1 + 2].astype(np.float32), ((W + 2) * S, (n + 2) * S),
                                interpolation=cv2.INTER_LINEAR)[S:-S, S:-S]
                up[vs < 0.999] = _FAR
            sub = cv2.remap(self.texture, up, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=BACKGROUND)
            out[r0:r1] = cv2.resize(sub.astype(np.float32), (W, n), interpolation=cv2.INTER_AREA)
        return out

    def _render_scene(self, T_cam_world: np.ndarray, T_base_cam: np.ndarray) -> np.ndarray:
        """As :meth:`_render_T`, with the rig's textured surroundings behind the board.

        Board and surroundings are composited per subsample (the board texture's coverage, remapped
        like the texture, says how much of each subsample is board), then box-averaged to pixels.
        """
        env_tw = self.env_texture.shape[1]
        dirs = scene.directions_base(self._xy.astype(np.float64), T_base_cam, self.scene.distance)
        env = scene.texture_coords(dirs, env_tw)
        board = self._board_coords(T_cam_world)
        S, Hh, W = self.S, self.height, self.width
        out = np.empty((Hh, W), np.float32)
        for r0 in range(0, Hh, self.strip_rows):
            r1 = min(Hh, r0 + self.strip_rows)
            n = r1 - r0
            size = ((W + 2) * S, (n + 2) * S)
            up = cv2.resize(env[r0:r1 + 2], size, interpolation=cv2.INTER_LINEAR)[S:-S, S:-S]
            sub = cv2.remap(self.env_texture, up, None, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_WRAP).astype(np.float32)
            if board is not None and board[2][r0:r1 + 2].any():
                tex, valid, _, row_invalid = board
                bup = cv2.resize(tex[r0:r1 + 2], size, interpolation=cv2.INTER_LINEAR)[S:-S, S:-S]
                if row_invalid[r0:r1 + 2].any():
                    vs = cv2.resize(valid[r0:r1 + 2].astype(np.float32), size,
                                    interpolation=cv2.INTER_LINEAR)[S:-S, S:-S]
                    bup[vs < 0.999] = _FAR
                ink = cv2.remap(self.texture, bup, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=0).astype(np.float32)
                alpha = cv2.remap(self._alpha, bup, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                  borderValue=0).astype(np.float32) * (1.0 / 255.0)
                sub = ink + (1.0 - alpha) * sub
            out[r0:r1] = cv2.resize(sub, (W, n), interpolation=cv2.INTER_AREA)
        out[~self._xy_ok[1:-1, 1:-1]] = float(BACKGROUND)   # past the distortion's fold the lens shows nothing
        return out

    def _finish(self, img: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        if self.blur > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur)
        if self.noise > 0:
            rng = self._rng if rng is None else rng
            img = img + rng.normal(0.0, self.noise, img.shape).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    # -- what the camera of a live simulated head sees -----------------------------------
    def jitter(self, idle_s: float) -> tuple[float, float]:
        """Residual vibration (d_pan, d_tilt) radians ``idle_s`` seconds after a move ended.

        A damped ringing that is exactly zero from ``settle_s`` on, so an image
        taken after the head settled is the exact render.
        """
        s = self.settle_s
        if s <= 0 or idle_s >= s or idle_s < 0:
            return 0.0, 0.0
        frac = idle_s / s
        amp = JITTER_RAD * math.exp(-4.0 * frac) * (1.0 - frac)
        ph = 2 * math.pi * JITTER_HZ * idle_s
        return amp * math.cos(ph), 0.6 * amp * math.sin(ph + 0.7)

    def render_head(self, head, t: float | None = None, rng: np.random.Generator | None = None) -> np.ndarray:
        """The image a live :class:`~drivers.sim.motion.SimHead` gives of an exposure whose middle is at
        time ``t`` (now by default; a past moment too: the head remembers its recent motion).

        Moving: the exact render at that instant, smeared along the image motion
        over the exposure (``exposure_s``). Stopped for less than ``settle_s``: rendered with
        the residual vibration. Settled: the exact render.
        """
        t = head.clock() if t is None else t
        pan, tilt = head.angles(t)
        if head.moving(t):
            img = self._with_targets(self.render_clean(pan, tilt), pan, tilt, t)
            half = self.exposure_s / 2
            img = self._motion_blur(img, head.angles(t - half), head.angles(t + half))
            return self._finish(img, rng)
        idle = head.idle_for(t) if hasattr(head, "idle_for") else float("inf")
        dp, dt = self.jitter(idle)
        if self.targets is None:
            return self.render(pan + dp, tilt + dt, rng)
        img = self._with_targets(self.render_clean(pan + dp, tilt + dt), pan + dp, tilt + dt, t)
        return self._finish(img, rng)

    def _with_targets(self, img: np.ndarray, pan: float, tilt: float, t: float) -> np.ndarray:
        """``img`` with the scene's moving targets where they are at ``t``, seen at these true angles."""
        if self.targets is not None:
            model = self.model
            self.targets.draw(img, model.T_cam_world(pan, tilt), model.K, model.dist, t)
        return img

    def _motion_blur(self, img: np.ndarray, angles_a, angles_b) -> np.ndarray:
        """Smear ``img`` along the image displacement of the view centre between two poses."""
        ray = self.model.ray_cam(self.model.principal_point)            # (3,)
        T_a = self.model.T_cam_world(*angles_a)
        T_b = self.model.T_cam_world(*angles_b)
        # a point 2 m along the centre ray at pose a, seen again at pose b (rotation dominates)
        P_world = np.linalg.inv(T_a) @ np.append(2.0 * ray, 1.0)
        P_b = (T_b @ P_world)[:3]
        if P_b[2] <= 0:
            return img
        d = project_cam(P_b, self.model.K, self.model.dist) - self.model.principal_point
        length = float(np.hypot(*d))
        if length < 0.5:
            return img
        n = int(math.ceil(length)) | 1
        k = np.zeros((n, n), np.float32)
        c = n // 2
        cv2.line(k, (int(round(c - d[0] / 2)), int(round(c - d[1] / 2))),
                 (int(round(c + d[0] / 2)), int(round(c + d[1] / 2))), 1.0, 1, cv2.LINE_AA)
        s = k.sum()
        if s <= 0:
            return img
        return cv2.filter2D(img, -1, k / s, borderType=cv2.BORDER_REPLICATE)
