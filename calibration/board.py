"""Calibration board geometry (ChArUco or chessboard).

The board is the world frame (MODEL.md): origin at its outer top-left corner,
x along the columns, y along the rows, z = 0 on the board.
Detection (image in, ids/object points/pixels out) is added below the spec.
"""

from __future__ import annotations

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
