"""Calibration board geometry (ChArUco or chessboard).

The board is the world frame (MODEL.md): origin at its outer top-left corner,
x along the columns, y along the rows, z = 0 on the board.
Detection (image in, ids/object points/pixels out) is added below the spec.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ConfigError, reject_unknown_keys

BOARD_KEYS = frozenset({"type", "squares", "square_length", "marker_length", "dictionary"})


@dataclass(frozen=True)
class BoardSpec:
    """What a board is: the rig's and the config's ``[board]`` table."""

    type: str = "charuco"
    squares: tuple[int, int] = (14, 10)   # (columns, rows) of squares
    square_length: float = 0.10           # metres
    marker_length: float = 0.075          # metres, charuco only
    dictionary: str = "DICT_5X5_250"

    @property
    def size(self) -> tuple[float, float]:
        """(width, height) of the squared area in metres."""
        return self.squares[0] * self.square_length, self.squares[1] * self.square_length

    @property
    def corner_grid(self) -> tuple[int, int]:
        """(columns, rows) of inner corners."""
        return self.squares[0] - 1, self.squares[1] - 1

    def corners_world(self) -> np.ndarray:
        """Inner corners (N, 3) in the world frame, row-major, id = row * (cols - 1) + col.

        This is the order and id scheme of OpenCV's ChArUco corners and of
        ``findChessboardCorners`` pattern ``corner_grid``.
        """
        nc, nr = self.corner_grid
        c, r = np.meshgrid(np.arange(1, nc + 1), np.arange(1, nr + 1))
        pts = np.stack([c.ravel(), r.ravel(), np.zeros(c.size)], axis=1) * self.square_length
        return pts

    def cv_board(self):
        """The OpenCV ``CharucoBoard`` (charuco only)."""
        if self.type != "charuco":
            raise ConfigError("cv_board() is for charuco boards", "board.type")
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(tuple(self.squares), self.square_length, self.marker_length, d)


def board_spec_from_mapping(table: dict, where: str = "board") -> BoardSpec:
    """Validate a ``[board]`` table; errors name the offending key."""
    if not isinstance(table, dict):
        raise ConfigError(f"[{where}] must be a table", where)
    reject_unknown_keys(table, BOARD_KEYS, where)
    kind = table.get("type", "charuco")
    if kind not in ("charuco", "chessboard"):
        raise ConfigError(f"{where}.type must be 'charuco' or 'chessboard', not {kind!r}", f"{where}.type")
    squares = table.get("squares", [14, 10])
    if (not isinstance(squares, (list, tuple)) or len(squares) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) for s in squares)
            or min(squares) < 3):
        raise ConfigError(f"{where}.squares must be two integers >= 3 (columns, rows), not {squares!r}",
                          f"{where}.squares")
    sq = _positive(table.get("square_length", 0.10), f"{where}.square_length")
    marker = table.get("marker_length", 0.75 * sq)
    dictionary = table.get("dictionary", "DICT_5X5_250")
    if kind == "charuco":
        marker = _positive(marker, f"{where}.marker_length")
        if marker >= sq:
            raise ConfigError(f"{where}.marker_length ({marker}) must be smaller than square_length ({sq})",
                              f"{where}.marker_length")
        if not isinstance(dictionary, str) or not dictionary.startswith("DICT_") or not hasattr(cv2.aruco, dictionary):
            raise ConfigError(f"{where}.dictionary {dictionary!r} is not an OpenCV aruco dictionary",
                              f"{where}.dictionary")
        n_markers = (squares[0] * squares[1]) // 2
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
        if d.bytesList.shape[0] < n_markers:
            raise ConfigError(f"{where}.dictionary {dictionary} has {d.bytesList.shape[0]} markers; "
                              f"the board needs {n_markers}", f"{where}.dictionary")
    return BoardSpec(kind, (squares[0], squares[1]), float(sq), float(marker), dictionary)


def _positive(value, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
        raise ConfigError(f"{key} must be a positive number of metres, not {value!r}", key)
    return float(value)


# -- detection ----------------------------------------------------------------------------

@dataclass
class Detection:
    """Board corners found in one image.

    ``ids`` (N,) index :meth:`BoardSpec.corners_world`; ``object_points`` (N, 3)
    are those corners in the world (board) frame; ``pixels`` (N, 2) where they
    were found (OpenCV convention: pixel centres at integers). ``markers`` is
    the number of ArUco markers seen (0 for a chessboard).
    """

    ids: np.ndarray
    object_points: np.ndarray
    pixels: np.ndarray
    markers: int = 0

    def __post_init__(self):
        self.ids = np.asarray(self.ids, dtype=int).reshape(-1)
        self.object_points = np.asarray(self.object_points, dtype=float).reshape(-1, 3)
        self.pixels = np.asarray(self.pixels, dtype=float).reshape(-1, 2)

    def __len__(self) -> int:
        return int(self.ids.size)

    @classmethod
    def empty(cls, markers: int = 0) -> "Detection":
        return cls(np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 2)), markers)


def _grey(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.ndim != 2:
        raise ValueError(f"detect() needs a grey (H, W) or colour (H, W, 3) image, not shape {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


_DETECTORS = threading.local()


def _charuco_detector(spec: BoardSpec):
    # building the board and detector costs more than a detection: keep one per board spec, and per
    # thread, since OpenCV doesn't promise that one detector may serve two threads at once
    cache = getattr(_DETECTORS, "by_spec", None)
    if cache is None:
        cache = _DETECTORS.by_spec = {}
    det = cache.get(spec)
    if det is None:
        det = cache[spec] = cv2.aruco.CharucoDetector(spec.cv_board())
    return det


_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)


def _refine(grey: np.ndarray, pixels: np.ndarray, spacing_px: float, clean_fraction: float) -> np.ndarray:
    """``cornerSubPix`` on a lightly smoothed image, with a window inside the clean area of each corner.

    ``clean_fraction`` is the radius, in squares, around a corner that holds
    only the two squares meeting there (ChArUco: the white ring around the
    markers; chessboard: about half a square). Smoothing an X-junction with a
    Gaussian keeps its point symmetry, so it doesn't move the corner, but it
    tames the gradient aliasing of sharp edges that biases ``cornerSubPix``
    (0.07 px median -> 0.03 px on unblurred renders).
    """
    clean_px = clean_fraction * spacing_px
    # measured on renders: sigma 1 with the window's edge near the ring's is best (30-55 px squares)
    sigma = 1.0 if clean_px >= 2.5 else (0.6 if clean_px >= 1.5 else 0.0)
    win = int(np.clip(np.floor(clean_px - 0.5), 2, 8))
    img = cv2.GaussianBlur(grey, (0, 0), sigma) if sigma else grey
    pts = pixels.reshape(-1, 1, 2).astype(np.float32).copy()
    return cv2.cornerSubPix(img, pts, (win, win), (-1, -1), _SUBPIX_CRITERIA).reshape(-1, 2).astype(float)


def _corner_spacing(pixels: np.ndarray, ids: np.ndarray, cols: int) -> float:
    """Median image distance (px) between detected corners that are grid neighbours."""
    pos = {int(i): k for k, i in enumerate(ids)}
    d = [np.linalg.norm(pixels[k] - pixels[pos[n]]) for i, k in pos.items()
         for n in (i + 1 if (i + 1) % cols else -1, i + cols) if n in pos]
    return float(np.median(d)) if d else 0.0


def detect(image: np.ndarray, spec: BoardSpec) -> Detection:
    """Find the board's inner corners in ``image`` (grey or BGR uint8).

    ChArUco: every corner OpenCV can interpolate from the markers seen
    (partial views count). Chessboard: the whole grid or nothing; the grid's
    orientation is fixed by the colour of its squares (square (0, 0) is black)
    and by the board being seen from the front. Returns an empty
    :class:`Detection` when the board isn't seen; never raises for that.
    """
    grey = _grey(image)
    if spec.type not in ("charuco", "chessboard"):
        raise ConfigError(f"board.type must be 'charuco' or 'chessboard', not {spec.type!r}", "board.type")
    if min(grey.shape) < 16:   # OpenCV's finders assert on images smaller than their filters
        return Detection.empty()
    try:
        return _detect_charuco(grey, spec) if spec.type == "charuco" else _detect_chessboard(grey, spec)
    except cv2.error:
        # OpenCV asserts on some degenerate inputs (e.g. a flat image); that is "board not seen"
        return Detection.empty()


def _detect_charuco(grey: np.ndarray, spec: BoardSpec) -> Detection:
    det = _charuco_detector(spec)
    corners, ids, _marker_corners, marker_ids = det.detectBoard(grey)
    n_markers = 0 if marker_ids is None else int(np.asarray(marker_ids).size)
    if ids is None or corners is None or np.asarray(ids).size == 0:
        return Detection.empty(n_markers)
    ids = np.asarray(ids).reshape(-1).astype(int)
    px = np.asarray(corners, dtype=float).reshape(-1, 2)
    n_corners = spec.corner_grid[0] * spec.corner_grid[1]
    keep = (ids >= 0) & (ids < n_corners) & np.isfinite(px).all(axis=1)
    ids, px = ids[keep], px[keep]
    if ids.size == 0:
        return Detection.empty(n_markers)
    spacing = _corner_spacing(px, ids, spec.corner_grid[0])
    if spacing > 0:
        # the white ring around each marker is (square - marker) / 2 wide
        clean = 0.5 * (spec.square_length - spec.marker_length) / spec.square_length
        px = _refine(grey, px, spacing, clean)
    order = np.argsort(ids)
    ids, px = ids[order], px[order]
    return Detection(ids, spec.corners_world()[ids], px, n_markers)


def _detect_chessboard(grey: np.ndarray, spec: BoardSpec) -> Detection:
    nc, nr = spec.corner_grid
    found, corners = cv2.findChessboardCornersSB(grey, (nc, nr), flags=cv2.CALIB_CB_ACCURACY)
    if not found or corners is None:
        found, corners = cv2.findChessboardCorners(
            grey, (nc, nr), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found or corners is None:
            return Detection.empty()
        px = np.asarray(corners, dtype=float).reshape(-1, 2)
        spacing = float(np.median(np.linalg.norm(np.diff(px.reshape(nr, nc, 2), axis=1), axis=-1)))
        px = _refine(grey, px, spacing, 0.4)
    else:
        px = np.asarray(corners, dtype=float).reshape(-1, 2)
    if px.shape[0] != nc * nr:
        return Detection.empty()
    px = _orient_chessboard(grey, px.reshape(nr, nc, 2), nc, nr)
    if px is None:
        return Detection.empty()
    ids = np.arange(nc * nr)
    return Detection(ids, spec.corners_world(), px.reshape(-1, 2), 0)


def _orient_chessboard(grey: np.ndarray, grid: np.ndarray, nc: int, nr: int):
    """Reorder an (nr, nc, 2) corner grid so that index [r, c] is corner id r * nc + c.

    OpenCV may start the grid at any corner. Of the orderings that keep rows
    of ``nc`` corners, keep those seen from the board's front (image x-right,
    y-down handedness, as the board's x and y), then pick by square colour:
    square (c, r) is black when c + r is even. A board whose colours are
    symmetric (both square counts even) can't tell its 180 degree turn; then
    the ordering whose first corner is nearest the image's top-left wins.
    """
    cands = [grid, grid[::-1, ::-1], grid[:, ::-1], grid[::-1, :]]
    if nc == nr:
        g = grid.transpose(1, 0, 2)
        cands += [g, g[::-1, ::-1], g[:, ::-1], g[::-1, :]]
    scored = []
    for g in cands:
        ex = g[0, -1] - g[0, 0]          # along the board's x
        ey = g[-1, 0] - g[0, 0]          # along the board's y
        if ex[0] * ey[1] - ex[1] * ey[0] <= 0:
            continue
        scored.append((_colour_score(grey, g), -float(g[0, 0].sum()), g))
    if not scored:
        return None
    scored.sort(key=lambda s: (round(s[0], 3), s[1]), reverse=True)
    best = scored[0]
    return best[2] if best[0] > 0 else None


def _colour_score(grey: np.ndarray, g: np.ndarray) -> float:
    """Correlation of the grid's interior square centres with the expected colours (-1..1)."""
    # centre of square (c + 1, r + 1), between corners [r, c] and [r + 1, c + 1]
    centres = 0.25 * (g[:-1, :-1] + g[1:, 1:] + g[:-1, 1:] + g[1:, :-1])
    h, w = grey.shape
    x = np.clip(np.rint(centres[..., 0]).astype(int), 0, w - 1)
    y = np.clip(np.rint(centres[..., 1]).astype(int), 0, h - 1)
    vals = grey[y, x].astype(float).ravel()
    r, c = np.indices(centres.shape[:2])
    expect = np.where((r + 1 + c + 1) % 2 == 0, -1.0, 1.0).ravel()   # black (dark) is -1
    vals = vals - vals.mean()
    denom = np.linalg.norm(vals) * np.linalg.norm(expect)
    return float(vals @ expect / denom) if denom > 0 else 0.0


def draw_detection(image: np.ndarray, detection: Detection) -> np.ndarray:
    """A BGR copy of ``image`` with the detected corners and their ids drawn (dashboard thumbnails)."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img[..., :3].copy()
    if len(detection) == 0:
        cv2.putText(out, "board not found", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (0, 0, 255), 2, cv2.LINE_AA)
        return out
    scale = max(1, int(round(max(out.shape[:2]) / 800)))
    cv2.aruco.drawDetectedCornersCharuco(out, detection.pixels.reshape(-1, 1, 2).astype(np.float32),
                                         detection.ids.reshape(-1, 1).astype(np.int32), (0, 255, 0))
    for p in detection.pixels:
        cv2.circle(out, (int(round(p[0])), int(round(p[1]))), 3 * scale, (0, 0, 255), scale, cv2.LINE_AA)
    cv2.putText(out, f"{len(detection)} corners", (10, 30 * scale), cv2.FONT_HERSHEY_SIMPLEX, 0.9 * scale,
                (0, 255, 0), 2 * scale, cv2.LINE_AA)
    return out
