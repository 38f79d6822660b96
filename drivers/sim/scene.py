"""The simulated camera's surroundings: a seeded, procedurally drawn texture on a sphere about the head.

Enabled by the rig's ``[scene] texture = true`` (:class:`drivers.sim.rig.SceneRig`). The texture is
equirectangular: column = azimuth about the base's z axis (the pan axis), row = elevation above the
base's x-y plane, so it turns with the base like a room or a landscape does. Its content (random
polygons, discs and strokes of random grey over a smooth background, at scales from a few pixels to
a few hundred) gives feature detectors (ORB, AKAZE) plenty of corners anywhere the camera looks, and
no two places look alike.

The sphere has radius ``distance`` about the base's origin. The camera's centre sits a few
centimetres off the pan and tilt axes, so two views of a sphere at distance D differ from a pure
rotation by about (lever arm) / D of the rotation; at ``distance = inf`` they are a pure rotation.
Looking straight up or down (the texture's poles) is not modelled faithfully.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

#: grey levels the texture spans (a lit scene is neither black nor white)
DARK, LIGHT = 20, 235
#: the texture's width stays within these (texels); about one texel per pixel at the camera's focal length
MIN_WIDTH, MAX_WIDTH = 1024, 8192

_TEXTURES: dict = {}


def texture_width(fx: float) -> int:
    """Equirectangular width (texels, a multiple of 128 so the background's coarsest grids tile it exactly)
    giving about one texel per pixel at focal length ``fx``."""
    w = int(math.ceil(2 * math.pi * float(fx) / 128.0)) * 128
    return int(np.clip(w, MIN_WIDTH, MAX_WIDTH))


def environment_texture(seed: int, width: int) -> np.ndarray:
    """The surroundings, uint8 (width // 2, width), equirectangular, seamless across azimuth +-pi.

    Deterministic in (seed, width); cached (read-only), since rendering several cameras of one rig,
    or the same rig again, must not draw it twice.
    """
    key = (int(seed), int(width))
    if key in _TEXTURES:
        return _TEXTURES[key]
    rng = np.random.default_rng(int(seed))
    w, h = int(width), int(width) // 2
    # smooth background: a few octaves of random grey, upsampled (each seamless: the coarse grid wraps)
    tex = np.zeros((h, w), np.float32)
    for cells, amp in ((8, 45.0), (32, 25.0), (128, 12.0)):
        gh = max(2, cells // 2)
        coarse = rng.normal(0.0, amp, (gh, cells)).astype(np.float32)
        ext = np.concatenate([coarse[:, -2:], coarse, coarse[:, :2]], axis=1)
        big = cv2.resize(ext, ((cells + 4) * w // cells, h), interpolation=cv2.INTER_CUBIC)
        off = 2 * w // cells
        tex += big[:, off:off + w]
    tex += 128.0
    canvas = np.clip(tex, 0, 255).round().astype(np.uint8)   # cv2 anti-aliases only on 8-bit images
    # shapes, log-uniform sizes; the area they cover is about 1.5x the texture's, so they overlap
    n = int(1.5 * w * h / 3000.0)
    sizes = np.exp(rng.uniform(np.log(3.0), np.log(160.0), n))
    kinds = rng.integers(0, 3, n)
    greys = rng.uniform(0, 255, n)
    xs, ys = rng.uniform(0, w, n), rng.uniform(0, h, n)
    angles = rng.uniform(0, 2 * np.pi, n)
    aspects = rng.uniform(0.3, 1.0, n)
    for k in range(n):
        shape = _shape(int(kinds[k]), float(sizes[k]), float(aspects[k]), float(angles[k]), rng)
        s = float(sizes[k])
        for dx in (0.0, -w, w):   # drawn again one turn over where it crosses the seam
            x = xs[k] + dx
            if x + 2 * s < 0 or x - 2 * s > w:
                continue
            _draw(canvas, shape, x, float(ys[k]), float(greys[k]))
    pad = 8   # blur across the seam as anywhere else: wrap the columns around first
    wrapped = np.concatenate([canvas[:, -pad:], canvas, canvas[:, :pad]], axis=1)
    canvas = cv2.GaussianBlur(wrapped, (0, 0), 0.6)[:, pad:-pad]   # no sharper than a lens gives: no aliasing
    out = np.clip(DARK + canvas.astype(np.float32) * ((LIGHT - DARK) / 255.0), 0, 255).round().astype(np.uint8)
    out.flags.writeable = False
    if len(_TEXTURES) >= 4:
        _TEXTURES.pop(next(iter(_TEXTURES)))
    _TEXTURES[key] = out
    return out


_SHIFT = 4   # fixed-point bits for cv2's drawing (sub-texel positions)


def _pt(x, y):
    return int(round(x * (1 << _SHIFT))), int(round(y * (1 << _SHIFT)))


def _shape(kind, s, aspect, angle, rng):
    """A shape about the origin: ("poly", vertices (m, 2)), ("ellipse", axes, angle) or ("line", half vector, width)."""
    if kind == 0:      # a rotated, irregular 3-6-gon
        m = int(rng.integers(3, 7))
        a = angle + np.sort(rng.uniform(0, 2 * np.pi, m))
        r = s * rng.uniform(0.5, 1.0, m)
        return "poly", np.stack([r * np.cos(a), aspect * r * np.sin(a)], axis=1)
    if kind == 1:
        return "ellipse", (s, s * aspect), math.degrees(angle)
    return "line", s * np.array([np.cos(angle), np.sin(angle)]), max(1, int(round(s * aspect * 0.15)))


def _draw(img, shape, x, y, grey):
    if shape[0] == "poly":
        pts = np.array([_pt(x + px, y + py) for px, py in shape[1]], np.int32)
        cv2.fillPoly(img, [pts], grey, cv2.LINE_AA, _SHIFT)
    elif shape[0] == "ellipse":
        cv2.ellipse(img, _pt(x, y), _pt(*shape[1]), shape[2], 0, 360, grey, -1, cv2.LINE_AA, _SHIFT)
    else:
        d = shape[1]
        cv2.line(img, _pt(x - d[0], y - d[1]), _pt(x + d[0], y + d[1]), grey, shape[2], cv2.LINE_AA, _SHIFT)


def directions_base(xy: np.ndarray, T_base_cam: np.ndarray, distance: float) -> np.ndarray:
    """Unit directions (..., 3), from the base's origin, of where the rays through ``xy`` meet the sphere.

    ``xy`` (..., 2) are undistorted normalised camera coordinates; ``T_base_cam`` is the camera's pose
    in the base frame; the sphere has radius ``distance`` (inf: the rays' own directions).
    """
    R, c = T_base_cam[:3, :3], T_base_cam[:3, 3]
    rays = xy[..., 0:1] * R[:, 0] + xy[..., 1:2] * R[:, 1] + R[:, 2]
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    if not math.isfinite(distance):
        return d
    b = d @ c
    s = -b + np.sqrt(np.maximum(b * b - float(c @ c) + distance * distance, 0.0))
    p = c + s[..., None] * d
    return p / np.linalg.norm(p, axis=-1, keepdims=True)


def texture_coords(directions: np.ndarray, width: int) -> np.ndarray:
    """Equirectangular texture coordinates (..., 2) float32 (remap convention) of unit ``directions``.

    The column is unwrapped around the middle element's, so it changes smoothly across the seam at
    azimuth +-pi and can be interpolated; sample with ``BORDER_WRAP``.
    """
    h = width // 2
    az = np.arctan2(directions[..., 1], directions[..., 0])
    el = np.arcsin(np.clip(directions[..., 2], -1.0, 1.0))
    u = (az + np.pi) * (width / (2 * np.pi)) - 0.5
    v = (np.pi / 2 - el) * (h / np.pi) - 0.5
    mid = tuple(n // 2 for n in u.shape)
    uc = u[mid]
    u = uc + np.mod(u - uc + width / 2, width) - width / 2
    return np.stack([u, v], axis=-1).astype(np.float32)
